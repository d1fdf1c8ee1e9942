"""Synthetic photographs of a planar board through a distorting pinhole camera.

Used by the tests and the benchmark where no photographs exist offline, and as a fallback
renderer when the simulated rig's renderer is not available. Each pixel's ray (through the lens
distortion, tdcr.camera's back-projection) is intersected with the board plane and the texture is
sampled there with supersampling, then the image gets a realistic photograph's defects:
lighting gradient, vignetting, defocus blur, sensor noise and 8-bit quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.boards import BoardSpec
from tdcr.camera import Intrinsics


@dataclass(frozen=True)
class PhotoStyle:
    blur_sigma_px: float = 0.7
    noise_sigma: float = 2.0          # grey levels (of 255)
    gain: float = 0.85                # paper white level
    black: float = 0.08               # ink black level
    gradient: float = 0.25            # lighting falls off by this fraction across the image
    vignetting: float = 0.2
    background: int = 90              # grey level of the scene behind the board
    supersample: int = 3


def pixel_rays(K: np.ndarray, dist: np.ndarray, width: int, height: int, ss: int = 1) -> np.ndarray:
    """[H*ss, W*ss, 3] normalised rays (x, y, 1) of (sub)pixel centres, through the distortion."""
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(width)[:, None] + offs[None, :]).ravel()
    v = (np.arange(height)[:, None] + offs[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    x, y = Intrinsics.from_K(width, height, K, dist).undistort(uu, vv)
    return np.stack([x, y, np.ones_like(x)], axis=2)


def render_board(spec: BoardSpec, K: np.ndarray, dist: np.ndarray, size: tuple[int, int],
                 camera_T_board: np.ndarray, style: PhotoStyle = PhotoStyle(),
                 rng: np.random.Generator | None = None, texture_px_per_square: int = 60,
                 rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A grey uint8 photograph [H, W] and the true depth along z [H, W] (m, NaN off the board)."""
    width, height = size
    ss = style.supersample
    if rays is None:
        rays = pixel_rays(K, dist, width, height, ss)
    R, t = camera_T_board[:3, :3], camera_T_board[:3, 3]
    n = R[:, 2]                         # board normal in the camera frame
    denom = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (n @ t) / denom           # ray parameter: point = lam * ray, z = lam
    P = rays * lam[..., None]
    local = (P - t) @ R                 # board-frame coordinates
    tex = spec.texture(texture_px_per_square).astype(np.float32) / 255.0
    s = spec.square_m / texture_px_per_square
    map_x = (local[..., 0] / s - 0.5).astype(np.float32)
    map_y = (local[..., 1] / s - 0.5).astype(np.float32)
    w_m, h_m = spec.size_m
    on = (lam > 0) & (local[..., 0] >= 0) & (local[..., 0] <= w_m) & (local[..., 1] >= 0) \
        & (local[..., 1] <= h_m)
    # the printed sheet has a white margin of one square around the pattern
    margin = spec.square_m
    sheet = (lam > 0) & (local[..., 0] >= -margin) & (local[..., 0] <= w_m + margin) \
        & (local[..., 1] >= -margin) & (local[..., 1] <= h_m + margin)
    refl = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=1.0)
    refl = np.where(on, refl, np.where(sheet, 1.0, np.nan))
    level = style.black + (style.gain - style.black) * refl
    level = np.where(np.isnan(level), style.background / 255.0, level)
    level = level.reshape(height, ss, width, ss).mean(axis=(1, 3))
    depth = np.where(sheet, lam, np.nan)[ss // 2::ss, ss // 2::ss]

    rng = np.random.default_rng() if rng is None else rng
    yy, xx = np.mgrid[0:height, 0:width]
    ang = rng.uniform(0, 2 * np.pi)
    ramp = ((xx - width / 2) * np.cos(ang) + (yy - height / 2) * np.sin(ang)) / max(width, height)
    r2 = ((xx - K[0, 2]) ** 2 + (yy - K[1, 2]) ** 2) / (0.5 * np.hypot(width, height)) ** 2
    light = (1 - style.gradient * (ramp + 0.5)) * (1 - style.vignetting * r2)
    img = level * light * 255.0
    if style.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), style.blur_sigma_px)
    img = img + rng.normal(0.0, style.noise_sigma, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), depth


def look_at_pose(spec: BoardSpec, distance_m: float, tilt_x_deg: float, tilt_y_deg: float,
                 roll_deg: float = 0.0, offset_m: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """camera_T_board: the board centre `distance_m` ahead, tilted about its own x and y axes."""
    from scipy.spatial.transform import Rotation

    w, h = spec.size_m
    R = Rotation.from_euler("zxy", [roll_deg, tilt_x_deg, tilt_y_deg], degrees=True).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    centre_cam = np.array([offset_m[0], offset_m[1], distance_m])
    T[:3, 3] = centre_cam - R @ np.array([w / 2, h / 2, 0.0])
    return T


def random_views(spec: BoardSpec, n: int, rng: np.random.Generator, distance_m=(0.3, 0.55),
                 max_tilt_deg: float = 35.0, spread: tuple[float, float] = (0.3, 0.22)) -> list[np.ndarray]:
    """A calibration session's worth of varied board poses: tilts in both axes, some roll, and
    the board centre spread over the image (spread: max lateral offset / distance, x and y), so
    the views reach the image corners where distortion is largest."""
    poses = []
    for _ in range(n):
        d = rng.uniform(*distance_m)
        off = (d * rng.uniform(-spread[0], spread[0]), d * rng.uniform(-spread[1], spread[1]))
        poses.append(look_at_pose(
            spec, d, rng.uniform(-max_tilt_deg, max_tilt_deg),
            rng.uniform(-max_tilt_deg, max_tilt_deg), rng.uniform(-20, 20), off))
    return poses
