"""The colour camera as the labeller needs it: per-pixel viewing rays and projection.

Rays of every integer pixel are computed once per recording (undistorted with the recording's
camera model, tdcr.camera.Intrinsics), so per-frame work is a table look-up: contour pixels ->
unit rays, depth pixels -> 3D points, with no per-frame undistortion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from labeling.errors import LabelError
from tdcr.camera import CameraModelError, Intrinsics


@dataclass
class CameraModel:
    width: int
    height: int
    K: np.ndarray                       # 3x3
    dist: np.ndarray                    # OpenCV order (k1 k2 p1 p2 k3)
    intrinsics: Intrinsics = field(init=False, repr=False)
    rays_xy: np.ndarray = field(init=False, repr=False)   # HxWx2 float32 normalised (x/z, y/z)
    rays_unit: np.ndarray = field(init=False, repr=False)  # HxWx3 float32 unit rays

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).ravel()
        self.intrinsics = Intrinsics.from_K(self.width, self.height, self.K, self.dist)
        try:
            self.intrinsics.validate()
        except CameraModelError as exc:
            raise LabelError(f"{exc} (K={self.K.tolist()})") from None
        xn, yn = self.intrinsics.ray_grid()
        xy = np.stack([xn, yn], axis=-1)
        self.rays_xy = xy.astype(np.float32)
        r = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], axis=-1)
        r /= np.linalg.norm(r, axis=-1, keepdims=True)
        self.rays_unit = r.astype(np.float32)

    @property
    def f(self) -> float:
        return 0.5 * (self.K[0, 0] + self.K[1, 1])

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Nx3 camera-frame points -> Nx2 distorted pixel coordinates."""
        return self.intrinsics.project(points_cam)

    def pixel_to_xy(self, uv: np.ndarray) -> np.ndarray:
        """Sub-pixel distorted pixels -> normalised undistorted (x/z, y/z)."""
        return self.intrinsics.pixel_to_xy(uv)
