"""Camera-to-robot-base extrinsics (`base_T_camera`).

Two ways, both reporting their residual:
- a ChArUco/ArUco board mounted at a known pose `base_T_board`: the board's pose in the camera
  by PnP (IPPE, which for a plane returns the two mirror-ambiguous solutions; the second one's
  error says how well the view decides between them), refined by Levenberg-Marquardt; several
  frames of the static scene are pooled into one fit;
- markers at known positions on the straight robot, seen in 3D by the camera (depth): a rigid
  fit (Kabsch, via scipy's Rotation.align_vectors) of the camera points onto the base points.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calibration.boards import Detection
from tdcr.calibration_file import CalibrationError, ExtrinsicsCal, IntrinsicsCal
from tdcr.transforms import invert

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PoseEstimate:
    camera_T_board: np.ndarray
    rms_px: float                 # reprojection RMS of the chosen solution
    alt_rms_px: float             # the other IPPE solution's reprojection RMS
    n_points: int
    cov_rt: np.ndarray | None = None   # 6x6 covariance of (rvec, tvec) from the fit's Jacobian

    def point_depth_std(self, board_point: np.ndarray, n_samples: int = 400) -> float:
        """1-sigma of the camera-frame depth of a board point, propagated from cov_rt."""
        if self.cov_rt is None:
            return float("nan")
        rv = cv2.Rodrigues(self.camera_T_board[:3, :3])[0].ravel()
        x0 = np.concatenate([rv, self.camera_T_board[:3, 3]])
        rng = np.random.default_rng(0)
        xs = rng.multivariate_normal(x0, self.cov_rt, n_samples, method="eigh")
        z = [(cv2.Rodrigues(x[:3])[0] @ board_point + x[3:])[2] for x in xs]
        return float(np.std(z))

    @property
    def ambiguity_ratio(self) -> float:
        return self.alt_rms_px / max(self.rms_px, 1e-9)


@dataclass(frozen=True)
class ExtrinsicsConfig:
    max_rms_px: float = 1.0          # refuse a board pose fitting worse than this
    min_ambiguity_ratio: float = 3.0  # the other IPPE solution must be at least this much worse
    min_points: int = 8


def to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return T


def _rms(obj, img, rvec, tvec, K, dist) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))


def board_pose(detections: Detection | Sequence[Detection], intr: IntrinsicsCal,
               config: ExtrinsicsConfig = ExtrinsicsConfig()) -> PoseEstimate:
    """Pose of a static board in the camera from one or more frames' detections."""
    dets = [detections] if isinstance(detections, Detection) else list(detections)
    if not dets:
        raise CalibrationError("board pose: no detections")
    obj = np.concatenate([d.object_points for d in dets]).astype(np.float64)
    img = np.concatenate([d.image_points for d in dets]).astype(np.float64)
    if len(obj) < config.min_points:
        raise CalibrationError(f"board pose: only {len(obj)} corners, need {config.min_points}")
    K, dist = intr.K(), intr.dist()
    n, rvecs, tvecs, _errs = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if n == 0:
        raise CalibrationError("board pose: IPPE found no solution")
    sols = []
    for rv, tv in zip(rvecs, tvecs):
        raw = _rms(obj, img, rv, tv, K, dist)
        rv, tv = cv2.solvePnPRefineLM(obj, img, K, dist, rv.copy(), tv.copy())
        if float(tv.reshape(3)[2]) <= 0:     # board behind the camera: not physical
            continue
        sols.append((_rms(obj, img, rv, tv, K, dist), rv, tv, raw))
    if not sols:
        raise CalibrationError("board pose: no solution puts the board in front of the camera")
    sols.sort(key=lambda s: s[0])
    rms, rv, tv, raw_best = sols[0]
    alt = float("inf")
    if len(sols) > 1:
        dt, dr = pose_difference(to_T(rv, tv), to_T(sols[1][1], sols[1][2]))
        # the mirror solution refined into the same minimum: the view decides; its unrefined
        # error says by how much. Otherwise two distinct minima compete.
        if dt < 1e-4 and dr < 0.01:
            raws = sorted((sols[0][3], sols[1][3]))
            alt = rms * raws[1] / max(raws[0], 1e-9)
        else:
            alt = sols[1][0]
    # independent check: a non-planar-specific solver must agree with the chosen solution
    ok, rv2, tv2 = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if ok:
        rv2, tv2 = cv2.solvePnPRefineLM(obj, img, K, dist, rv2, tv2)
        dt = float(np.linalg.norm(tv2.ravel() - tv.ravel()))
        if dt > 1e-3 and _rms(obj, img, rv2, tv2, K, dist) < rms - 1e-3:
            log.warning("SQPnP found a better pose than IPPE (%.2f mm apart); using it", dt * 1e3)
            alt, rms, rv, tv = rms, _rms(obj, img, rv2, tv2, K, dist), rv2, tv2
    _, jac = cv2.projectPoints(obj, rv, tv, K, dist)
    J = jac[:, :6]
    try:
        cov = rms ** 2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = None
    return PoseEstimate(to_T(rv, tv), rms, alt, len(obj), cov)


def extrinsics_from_board(detections: Detection | Sequence[Detection], intr: IntrinsicsCal,
                          base_T_board: np.ndarray,
                          config: ExtrinsicsConfig = ExtrinsicsConfig()) -> ExtrinsicsCal:
    """base_T_camera from a board at a known pose in the base frame."""
    pose = board_pose(detections, intr, config)
    if pose.rms_px > config.max_rms_px:
        raise CalibrationError(
            f"extrinsics refused: board reprojection RMS {pose.rms_px:.3f} px > {config.max_rms_px} px")
    if pose.ambiguity_ratio < config.min_ambiguity_ratio:
        raise CalibrationError(
            f"extrinsics refused: the board pose is ambiguous (the mirror solution fits only "
            f"{pose.ambiguity_ratio:.2f}x worse, need {config.min_ambiguity_ratio}x); tilt the board "
            "relative to the camera or move the camera closer")
    base_T_camera = np.asarray(base_T_board, dtype=float) @ invert(pose.camera_T_board)
    n_views = 1 if isinstance(detections, Detection) else len(detections)
    return ExtrinsicsCal.from_matrix(
        base_T_camera, method="board_pnp", residual_px=pose.rms_px, n_views=n_views,
        ambiguity_ratio=min(pose.ambiguity_ratio, 1e6))


def kabsch(points_from: np.ndarray, points_to: np.ndarray,
           weights: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Rigid to_T_from minimising weighted squared distances; returns (4x4, RMS residual m)."""
    a = np.asarray(points_from, dtype=float).reshape(-1, 3)
    b = np.asarray(points_to, dtype=float).reshape(-1, 3)
    if a.shape != b.shape:
        raise CalibrationError(f"kabsch: {len(a)} points vs {len(b)} points")
    if len(a) < 3:
        raise CalibrationError(f"kabsch: need at least 3 points, got {len(a)}")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=float)
    ca = (w[:, None] * a).sum(0) / w.sum()
    cb = (w[:, None] * b).sum(0) / w.sum()
    centred = a - ca
    if np.linalg.svd(centred, compute_uv=False)[1] < 1e-9:
        raise CalibrationError("kabsch: points are collinear; rotation about their line is undetermined")
    rot, _ = Rotation.align_vectors(b - cb, centred, weights=w)
    T = np.eye(4)
    T[:3, :3] = rot.as_matrix()
    T[:3, 3] = cb - T[:3, :3] @ ca
    res = (a @ T[:3, :3].T + T[:3, 3]) - b
    return T, float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))


def extrinsics_from_markers(points_camera: np.ndarray, points_base: np.ndarray,
                            max_residual_m: float = 0.003) -> ExtrinsicsCal:
    """base_T_camera from 3D marker positions seen by the camera and known on the robot.

    On the straight robot the markers lie on one line, which leaves the roll about the backbone
    undetermined: add points off the axis (several bent poses, or base-disk features).
    """
    T, res = kabsch(points_camera, points_base)
    if res > max_residual_m:
        raise CalibrationError(
            f"extrinsics refused: marker fit residual {res * 1e3:.2f} mm > {max_residual_m * 1e3:.2f} mm")
    return ExtrinsicsCal.from_matrix(T, method="markers_kabsch", residual_m=res,
                                     n_views=1)


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation distance m, rotation angle deg) between two poses."""
    d = invert(T_a) @ T_b
    ang = Rotation.from_matrix(d[:3, :3]).magnitude()
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), float(np.degrees(ang))
