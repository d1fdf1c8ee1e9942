"""Board frames from a live camera (the D435 through the RealSense driver, or the fake one).

For intrinsics the operator moves the board: a frame is kept each time the board is seen in a
new place (its corners moved by `min_motion_px` on average since the last kept view). For the
static steps (board on its fixture, straight robot) `static=True` keeps every n-th frame.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from tdcr.progress import bar as progress_bar

from calibration.boards import BoardSpec, Detection
from calibration.model import CalibrationError

log = logging.getLogger(__name__)


def open_camera(kind: str, serial: str | None = None, clock=None) -> Any:
    """A capture.cameras Camera: 'realsense' (a D435 on USB)."""
    if kind != "realsense":
        raise CalibrationError(f"camera kind must be 'realsense', got {kind!r}")
    from capture.cameras.base import CameraConfig
    from capture.cameras.realsense import RealSenseCamera

    return RealSenseCamera(CameraConfig(serial=serial), clock)


def collect_frames(camera: Any, n: int, spec: BoardSpec | None = None, static: bool = False,
                   min_motion_px: float = 25.0, timeout_s: float = 120.0, every: int = 3,
                   after_ns: int | None = None, progress: bool = True) -> list[tuple[Any, Detection | None]]:
    """(RGBDFrame, detection) pairs from an opened camera. With a board spec only frames that show
    it are kept; after_ns: ignore frames exposed before this host time (scene just changed)."""
    clock = getattr(camera, "clock", None)
    if clock is None:
        from tdcr.clock import HostClock

        clock = HostClock()
    detector = spec.detector() if spec is not None else None
    kept: list[tuple[Any, Detection | None]] = []
    last: Detection | None = None
    seen = 0
    t_end = clock.now_ns() + int(timeout_s * 1e9)
    bar = progress_bar(total=n, desc="frames", unit="view", enabled=progress)
    try:
        while len(kept) < n:
            if clock.now_ns() > t_end:
                raise CalibrationError(f"camera: only {len(kept)} of {n} usable frames in {timeout_s:g} s")
            frame = camera.read(timeout_s=min(2.0, timeout_s))
            if frame is None:
                continue
            if after_ns is not None and frame.timestamp_ns < after_ns:
                continue
            seen += 1
            det = detector.detect(frame.color) if detector is not None else None
            if detector is not None and det is None:
                continue
            if static:
                if seen % every:
                    continue
            elif last is not None and not _moved(last, det, min_motion_px):
                continue
            kept.append((frame, det))
            last = det
            bar.update(1)
    finally:
        bar.close()
    return kept


def _moved(a: Detection, b: Detection, min_px: float) -> bool:
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < 4:
        return True
    return float(np.mean(np.linalg.norm(a.image_points[ia] - b.image_points[ib], axis=1))) >= min_px
