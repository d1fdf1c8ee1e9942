"""The simulated D435 colour camera: the truth that calibration has to recover.

Intrinsics, distortion, pose, depth unit and depth bias are plain fields, so the calibration
engineer can perturb them (`perturbed`) and check that calibration finds them again. Depth is
rendered aligned to colour, so one pinhole model serves both streams.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from sim.depth_noise import DepthNoiseConfig
from tdcr.camera import Intrinsics
from tdcr.transforms import invert, look_at, rotvec_to_matrix


class CameraConfigError(ValueError):
    """Bad simulated-camera configuration; the message names the field."""


# ~0.33 m from the robot's mid-height on the +y side (no load preset pulls towards it), 10 deg
# above it: the whole +-60 degree workspace (tip within +-48 mm sideways, 83..100 mm up) and the
# fe1 pulley stay inside 640x480, and the spacer disks hide little of the markers between them.
DEFAULT_EYE = (0.0, 0.325, 0.108)
DEFAULT_TARGET = (0.0, 0.0, 0.050)


def default_pose() -> np.ndarray:
    return look_at(DEFAULT_EYE, DEFAULT_TARGET)


@dataclass(eq=False)          # numpy fields: compare by identity
class SimCamera:
    width: int = 640
    height: int = 480
    fx: float = 612.0
    fy: float = 611.0
    cx: float = 314.0
    cy: float = 238.0
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)   # k1 k2 p1 p2 k3 (OpenCV order)
    world_T_camera: np.ndarray = field(default_factory=default_pose)
    depth_unit_m: float = 1e-4       # 0.1 mm; 1e-3 is the D435 default
    depth_bias_m: float = 0.0        # added to every true depth before noise
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    color_noise_std: float = 2.0     # sensor noise, 8-bit digital numbers
    exposure: float = 1.0            # scales scene radiance before the sRGB curve

    def __post_init__(self) -> None:
        self.world_T_camera = np.asarray(self.world_T_camera, dtype=float).reshape(4, 4)
        self.dist = tuple(float(c) for c in self.dist)
        self.validate()

    def validate(self) -> None:
        for name in ("width", "height"):
            if int(getattr(self, name)) <= 0:
                raise CameraConfigError(f"camera.{name} must be > 0, got {getattr(self, name)}")
        for name in ("fx", "fy"):
            if not float(getattr(self, name)) > 0:
                raise CameraConfigError(f"camera.{name} must be > 0, got {getattr(self, name)}")
        if len(self.dist) != 5:
            raise CameraConfigError(f"camera.dist needs 5 coefficients (k1 k2 p1 p2 k3), got {len(self.dist)}")
        if not 0 < self.depth_unit_m <= 1e-2:
            raise CameraConfigError(f"camera.depth_unit_m must be in (0, 0.01], got {self.depth_unit_m}")
        R = self.world_T_camera[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CameraConfigError("camera.world_T_camera rotation is not a proper rotation matrix")
        if self.color_noise_std < 0:
            raise CameraConfigError(f"camera.color_noise_std must be >= 0, got {self.color_noise_std}")

    # --- the truth calibration must find -------------------------------------------------------
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy,
                          "brown_conrady", tuple(self.dist))

    def K(self) -> np.ndarray:
        return self.intrinsics().K()

    def camera_T_world(self) -> np.ndarray:
        return invert(self.world_T_camera)

    def base_T_camera(self, world_T_base: np.ndarray | None = None) -> np.ndarray:
        """camera_color -> robot_base, the transform the calibration stores."""
        wTb = np.eye(4) if world_T_base is None else np.asarray(world_T_base, float)
        return invert(wTb) @ self.world_T_camera

    def truth(self, world_T_base: np.ndarray | None = None) -> dict:
        return {
            "intrinsics": dataclasses.asdict(self.intrinsics()),
            "base_T_camera": self.base_T_camera(world_T_base).tolist(),
            "depth_scale_m": self.depth_unit_m,
            "depth_bias_m": self.depth_bias_m,
        }

    # --- projection (the camera model's) -------------------------------------------------------
    def distort(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.intrinsics().distort(xn, yn)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N,3) camera_color points -> (N,2) pixel coordinates (u, v), distortion applied."""
        return self.intrinsics().project(points_cam)

    def ray_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates (xn, yn) of every pixel centre, float64 (H, W)."""
        return self.intrinsics().ray_grid()

    def perturbed(self, rng: np.random.Generator, *, focal_rel: float = 0.01, principal_px: float = 3.0,
                  rot_rad: float = 0.01, trans_m: float = 0.005, depth_bias_m: float = 0.002,
                  dist_sigma: float = 0.0) -> "SimCamera":
        """A copy with intrinsics, extrinsics and depth bias drawn around this one."""
        T = self.world_T_camera.copy()
        dR = rotvec_to_matrix(rng.normal(0, rot_rad, 3))
        T[:3, :3] = T[:3, :3] @ dR
        T[:3, 3] = T[:3, 3] + rng.normal(0, trans_m, 3)
        dist = tuple(np.asarray(self.dist) + rng.normal(0, dist_sigma, 5) * np.array([1, 1, 0.01, 0.01, 0.1]))
        return dataclasses.replace(
            self,
            fx=self.fx * (1 + rng.normal(0, focal_rel)),
            fy=self.fy * (1 + rng.normal(0, focal_rel)),
            cx=self.cx + rng.normal(0, principal_px),
            cy=self.cy + rng.normal(0, principal_px),
            dist=dist,
            world_T_camera=T,
            depth_bias_m=self.depth_bias_m + rng.normal(0, depth_bias_m),
        )
