"""The colour camera as the labeller needs it: per-pixel viewing rays and projection.

Rays of every integer pixel are computed once per recording (undistorted with the recording's
distortion model), so per-frame work is a table look-up: contour pixels -> unit rays, depth pixels
-> 3D points, with no per-frame undistortion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from labeling.errors import LabelError


@dataclass
class CameraModel:
    width: int
    height: int
    K: np.ndarray                       # 3x3
    dist: np.ndarray                    # OpenCV order (k1 k2 p1 p2 k3 ...)
    rays_xy: np.ndarray = field(init=False, repr=False)   # HxWx2 float32 normalised (x/z, y/z)
    rays_unit: np.ndarray = field(init=False, repr=False)  # HxWx3 float32 unit rays

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if self.width <= 0 or self.height <= 0 or not self.K[0, 0] > 0 or not self.K[1, 1] > 0:
            raise LabelError(f"camera model: bad intrinsics {self.width}x{self.height} K={self.K.tolist()}")
        uu, vv = np.meshgrid(np.arange(self.width, dtype=np.float64),
                             np.arange(self.height, dtype=np.float64))
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        if np.any(self.dist != 0):
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
            xy = cv2.undistortPoints(pts, self.K, self.dist, None, None, None, crit).reshape(-1, 2)
        else:
            xy = np.empty((pts.shape[0], 2))
            xy[:, 0] = (pts[:, 0, 0] - self.K[0, 2]) / self.K[0, 0]
            xy[:, 1] = (pts[:, 0, 1] - self.K[1, 2]) / self.K[1, 1]
        self.rays_xy = xy.reshape(self.height, self.width, 2).astype(np.float32)
        r = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        self.rays_unit = r.reshape(self.height, self.width, 3).astype(np.float32)

    @property
    def f(self) -> float:
        return 0.5 * (self.K[0, 0] + self.K[1, 1])

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Nx3 camera-frame points -> Nx2 distorted pixel coordinates."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def pixel_to_xy(self, uv: np.ndarray) -> np.ndarray:
        """Sub-pixel distorted pixels -> normalised undistorted (x/z, y/z)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if np.any(self.dist != 0):
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
            return cv2.undistortPoints(uv, self.K, self.dist, None, None, None, crit).reshape(-1, 2)
        out = np.empty((uv.shape[0], 2))
        out[:, 0] = (uv[:, 0, 0] - self.K[0, 2]) / self.K[0, 0]
        out[:, 1] = (uv[:, 0, 1] - self.K[1, 2]) / self.K[1, 1]
        return out


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 A_T_B to Nx3 points in B."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]
