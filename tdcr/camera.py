"""The colour camera model: pinhole intrinsics with Brown-Conrady distortion.

One model for every package: the camera drivers report it, the calibration file stores it, the
simulator renders through it, the labeller casts rays through it and the exporter crops with it.
Distortion coefficients are in OpenCV order (k1 k2 p1 p2 k3); missing ones are 0 (none: no
distortion); OpenCV's rational and prism terms are refused.
Projection and back-projection are plain numpy over arrays of points (any leading shape).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UNDISTORT_ITERATIONS = 30      # fixed-point steps of the inverse; converges for lens-like coefficients


class CameraModelError(ValueError):
    """Intrinsics this model cannot use (bad size, focal length or distortion set)."""


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "brown_conrady"          # librealsense distortion model name
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1 k2 p1 p2 k3 (OpenCV order)

    @classmethod
    def from_K(cls, width: int, height: int, K: np.ndarray, coeffs=(), model: str = "brown_conrady"
               ) -> "Intrinsics":
        K = np.asarray(K, dtype=float).reshape(3, 3)
        return cls(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                   float(K[1, 2]), model, tuple(float(c) for c in np.asarray(coeffs, float).ravel()))

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=float)

    def dist(self) -> np.ndarray:
        return np.asarray(self.coeffs, dtype=float)

    def validate(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CameraModelError(f"camera model: size must be positive, got {self.width}x{self.height}")
        if not (float(self.fx) > 0 and float(self.fy) > 0):
            raise CameraModelError(f"camera model: fx, fy must be > 0, got {self.fx}, {self.fy}")
        self._brown_conrady()

    def has_distortion(self) -> bool:
        return any(float(c) != 0.0 for c in self.coeffs)

    def _brown_conrady(self) -> tuple[float, float, float, float, float]:
        c = [float(v) for v in self.coeffs]
        if len(c) > 5 and not any(c[5:]):
            c = c[:5]
        if len(c) <= 5:
            c += [0.0] * (5 - len(c))
            return c[0], c[1], c[2], c[3], c[4]
        raise CameraModelError(f"camera model: distortion needs 4 or 5 coefficients (k1 k2 p1 p2 [k3]), "
                               f"got {len(c)} with rational/prism terms set")

    # --- projection ------------------------------------------------------------------------------
    def distort(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted (x/z, y/z) -> normalised distorted coordinates."""
        k1, k2, p1, p2, k3 = self._brown_conrady()
        r2 = xn * xn + yn * yn
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        return xd, yd

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N,3) camera_color points -> (N,2) pixel coordinates (u, v), distortion applied."""
        P = np.asarray(points_cam, float).reshape(-1, 3)
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xd, yd = self.distort(P[:, 0] / z, P[:, 1] / z)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1)

    # --- back-projection -------------------------------------------------------------------------
    def undistort(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (distorted) -> normalised undistorted (x/z, y/z), same shapes."""
        xd = (np.asarray(u, dtype=float) - self.cx) / self.fx
        yd = (np.asarray(v, dtype=float) - self.cy) / self.fy
        if not self.has_distortion():
            return xd, yd
        # fixed-point inversion of the Brown-Conrady model
        k1, k2, p1, p2, k3 = self._brown_conrady()
        x, y = xd.copy(), yd.copy()
        for _ in range(UNDISTORT_ITERATIONS):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x = (xd - dx) / radial
            y = (yd - dy) / radial
        return x, y

    def pixel_to_xy(self, uv: np.ndarray) -> np.ndarray:
        """(N,2) sub-pixel distorted pixels -> (N,2) normalised undistorted (x/z, y/z)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        x, y = self.undistort(uv[:, 0], uv[:, 1])
        return np.stack([x, y], axis=1)

    def ray_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates (xn, yn) of every pixel centre, float64 (H, W)."""
        u, v = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        return self.undistort(u, v)
