"""Colour-camera intrinsics: the device's factory values, or a chessboard/ChArUco calibration.

A calibration is only as good as its worst views, so views are fitted, scored (per-view RMS
reprojection error), outliers dropped and the rest refitted until stable; a result whose RMS
is still above `max_rms_px`, or that rests on too few views, is refused with the per-view list.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np
from tdcr.progress import bar as progress_bar

from calibration.boards import BoardSpec, Detection
from calibration.model import CalibrationError, IntrinsicsCal

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class IntrinsicsConfig:
    max_rms_px: float = 1.0          # refuse a result above this RMS reprojection error
    min_views: int = 6               # ... or with fewer accepted views
    outlier_factor: float = 3.0      # a view is an outlier above factor * median view RMS
    outlier_floor_px: float = 0.3    # ... and above this (views this good are never dropped)
    fix_k3: bool = False             # True for narrow lenses / few views (k3 poorly determined)
    zero_tangential: bool = False


@dataclass
class View:
    name: str
    detection: Detection


def detect_views(images: Iterable[tuple[str, np.ndarray]], spec: BoardSpec,
                 progress: bool = True) -> tuple[list[View], tuple[int, int], list[str]]:
    """Detect the board in each (name, image); returns views, image size (w, h), names missed."""
    detector = spec.detector()
    views: list[View] = []
    missed: list[str] = []
    size: tuple[int, int] | None = None
    first_name = None
    for name, img in progress_bar(images, desc="detecting board", unit="img", enabled=progress):
        h, w = img.shape[:2]
        if size is None:
            size, first_name = (w, h), name
        elif (w, h) != size:
            raise CalibrationError(f"{name}: image is {w}x{h} but {first_name} is {size[0]}x{size[1]}")
        det = detector.detect(img)
        if det is None:
            missed.append(name)
            log.debug("%s: board not found", name)
        else:
            views.append(View(name, det))
    if size is None:
        raise CalibrationError("no images given")
    return views, size, missed


def calibrate_views(views: Sequence[View], image_size: tuple[int, int], source: str,
                    config: IntrinsicsConfig = IntrinsicsConfig()) -> IntrinsicsCal:
    """Fit, drop outlier views, refit; refuse a bad result."""
    active = list(views)
    rejected: list[str] = []
    if len(active) < config.min_views:
        raise CalibrationError(
            f"only {len(active)} usable board views, need at least {config.min_views}")
    flags = 0
    if config.fix_k3:
        flags |= cv2.CALIB_FIX_K3
    if config.zero_tangential:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    while True:
        rms, K, dist, std, per_view = _fit(active, image_size, flags)
        limit = max(config.outlier_floor_px, config.outlier_factor * float(np.median(per_view)))
        bad = [i for i, e in enumerate(per_view) if e > limit]
        if not bad or len(active) - len(bad) < config.min_views:
            break
        for i in sorted(bad, reverse=True):
            log.info("rejecting view %s: RMS %.3f px > %.3f px", active[i].name, per_view[i], limit)
            rejected.append(active[i].name)
            del active[i]
    table = ", ".join(f"{v.name}={e:.3f}" for v, e in zip(active, per_view))
    if len(active) < config.min_views:
        raise CalibrationError(
            f"only {len(active)} views left after outlier rejection, need {config.min_views}")
    if rms > config.max_rms_px:
        raise CalibrationError(
            f"intrinsics refused: RMS reprojection error {rms:.3f} px > limit {config.max_rms_px} px "
            f"(per view: {table})")
    w, h = image_size
    return IntrinsicsCal(
        width=w, height=h, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], model="brown_conrady",
        coeffs=tuple(dist.ravel()[:5]), source=source, rms_px=rms,
        per_view_rms_px=tuple(per_view), n_views=len(active), rejected_views=tuple(rejected),
        std_fx_fy_cx_cy=tuple(std[:4]))


def _fit(views: Sequence[View], image_size, flags):
    obj = [v.detection.object_points.astype(np.float32) for v in views]
    img = [v.detection.image_points.astype(np.float32) for v in views]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.calibrateCameraExtended(obj, img, image_size, None, None, flags=flags, criteria=crit)
    rms, K, dist, _rvecs, _tvecs, std_intr, _std_extr, per_view = out
    per_view = np.asarray(per_view, dtype=float).ravel()
    return float(rms), K, dist, np.asarray(std_intr, dtype=float).ravel(), per_view.tolist()


# -------------------------------------------------------------------------------------------
# sources


def read_folder(folder: str | Path) -> list[tuple[str, np.ndarray]]:
    """All images of a folder (sorted by name), as grey uint8."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: not a folder")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise CalibrationError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationError(f"{p}: cannot read image (corrupt or unsupported format)")
        out.append((p.name, img))
    return out


def intrinsics_from_folder(folder: str | Path, spec: BoardSpec,
                           config: IntrinsicsConfig = IntrinsicsConfig(),
                           progress: bool = True) -> IntrinsicsCal:
    views, size, missed = detect_views(read_folder(folder), spec, progress)
    if missed:
        log.info("board not found in %d image(s): %s", len(missed), ", ".join(missed))
    return calibrate_views(views, size, spec.kind, config)


def intrinsics_from_frames(frames: Iterable[np.ndarray], spec: BoardSpec,
                           config: IntrinsicsConfig = IntrinsicsConfig(),
                           progress: bool = True) -> IntrinsicsCal:
    """Live or recorded colour frames (RGB uint8); frame i is named `frame<i>`."""
    named = ((f"frame{i}", f) for i, f in enumerate(frames))
    views, size, _ = detect_views(named, spec, progress)
    return calibrate_views(views, size, spec.kind, config)


def factory_intrinsics(camera) -> IntrinsicsCal:
    """The device's own colour intrinsics (a capture.cameras Camera, opened)."""
    return IntrinsicsCal.from_intrinsics(camera.intrinsics(), source="factory")


def reprojection_rms(intr: IntrinsicsCal, det: Detection, camera_T_board: np.ndarray) -> float:
    rvec, _ = cv2.Rodrigues(camera_T_board[:3, :3])
    proj, _ = cv2.projectPoints(det.object_points, rvec, camera_T_board[:3, 3], intr.K(), intr.dist())
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - det.image_points) ** 2, axis=1))))
