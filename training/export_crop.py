"""The fixed image crop of a dataset: the robot's reachable workspace seen through the calibration.

The crop must not depend on where the robot happens to be in a frame (that would leak the label
into the image geometry) nor on the labels; it is computed once per calibration. A backbone point
at arc length s lies within s <= length of the base centre, and on a constant-curvature arc bent
by at most theta its chord leans at most theta / 2 from the z axis: the robot stays inside the
spherical sector of radius `length` and half-angle max_bend / 2 (the upper half-ball for the
default 180 degrees, which also holds any loaded shape that does not dip below the base plane),
grown by the disk/marker radius. That region is projected through the extrinsics and intrinsics
(with distortion), its pixel bounding box widened by a margin and to the output aspect ratio and
slid inside the image where it fits. Parts of the box outside the image are padded black.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from tdcr.camera import CameraModelError, Intrinsics
from tdcr.transforms import transform


class CropError(ValueError):
    """The workspace cannot be projected into a sensible crop (camera inside it, behind it...)."""


@dataclass(frozen=True)
class CameraModel:
    """The recording's camera (tdcr.camera.Intrinsics) and where it looks from."""

    width: int
    height: int
    K: np.ndarray                 # 3x3
    D: np.ndarray                 # OpenCV distortion (k1 k2 p1 p2 k3), may be empty
    camera_T_base: np.ndarray     # 4x4: robot_base points -> camera_color

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_K(self.width, self.height, self.K, self.D)


@dataclass(frozen=True)
class Workspace:
    length_m: float                # backbone length (or any radius about the base centre)
    clearance_m: float = 0.0       # how far the robot's surface reaches beyond the backbone
    max_bend_deg: float = 180.0    # largest bending angle of the backbone


def workspace_points(ws: Workspace, n: int = 24) -> np.ndarray:
    """Points whose pixel bounding box is that of the workspace region [M, 3], robot_base.

    The sector is convex, so its extreme points lie on its cap and its cone; a perspective
    projection keeps extreme points extreme. The clearance is added as the corners of a cube of
    half-side clearance around every point (a cube holds the ball of that radius).
    """
    if not ws.length_m > 0:
        raise CropError(f"workspace radius must be > 0 m, got {ws.length_m}")
    if not 0 < ws.max_bend_deg <= 180:
        raise CropError(f"max bend must be in (0, 180] degrees, got {ws.max_bend_deg}")
    half = math.radians(ws.max_bend_deg) / 2.0
    az = np.linspace(0.0, 2 * np.pi, 4 * n, endpoint=False)
    pol = np.linspace(0.0, half, n)
    P, A = np.meshgrid(pol, az, indexing="ij")
    cap = ws.length_m * np.stack([np.sin(P) * np.cos(A), np.sin(P) * np.sin(A), np.cos(P)], -1).reshape(-1, 3)
    r = np.linspace(0.0, ws.length_m, n)[:, None]
    edge = np.stack([r * math.sin(half) * np.cos(az), r * math.sin(half) * np.sin(az),
                     np.broadcast_to(r * math.cos(half), (n, len(az)))], -1).reshape(-1, 3)
    pts = np.concatenate([cap, edge], 0)
    if ws.clearance_m > 0:
        corners = ws.clearance_m * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        pts = (pts[:, None, :] + corners[None]).reshape(-1, 3)
    return pts


def project(cam: CameraModel, points_base: np.ndarray) -> np.ndarray:
    """robot_base points -> pixels [M, 2]; refuses points at or behind the camera."""
    pc = transform(cam.camera_T_base, points_base)
    if np.any(pc[:, 2] <= 1e-3):
        raise CropError(f"part of the robot workspace is behind or at the camera (min z = {pc[:, 2].min():.4f} m); "
                        f"check /tf (camera_color -> robot_base) or give --crop")
    try:
        return cam.intrinsics.project(pc)
    except CameraModelError as exc:
        raise CropError(str(exc)) from None


def _slide(lo: float, hi: float, size: int, limit: int) -> int:
    """Box start: centred on [lo, hi], slid inside [0, limit) where it still holds [lo, hi]."""
    start = int(round((lo + hi) / 2.0 - size / 2.0))
    first, last = int(math.ceil(hi)) - size, int(math.floor(lo))    # starts that keep [lo, hi]
    inside_lo, inside_hi = 0, limit - size                           # starts that keep the box inside
    a, b = max(first, inside_lo), min(last, inside_hi)
    if a <= b:
        return min(max(start, a), b)
    return start


def workspace_crop(cam: CameraModel, ws: Workspace, out_size: tuple[int, int],
                   margin: float = 0.05) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) in source pixels: the projected workspace, widened to out_size's aspect."""
    uv = project(cam, workspace_points(ws))
    lo, hi = uv.min(0), uv.max(0)
    size = (hi - lo) * (1.0 + 2.0 * margin)
    aspect = out_size[0] / out_size[1]           # w / h of the output
    w, h = float(size[0]), float(size[1])
    if w / h < aspect:
        w = h * aspect
    else:
        h = w / aspect
    w_i, h_i = max(1, int(round(w))), max(1, int(round(h)))
    if w_i > 4 * cam.width or h_i > 4 * cam.height:
        raise CropError(f"projected workspace is {w_i}x{h_i} px for a {cam.width}x{cam.height} image; "
                        f"the calibration or the workspace ({ws}) looks wrong, or give --crop")
    x0 = _slide(lo[0], hi[0], w_i, cam.width)
    y0 = _slide(lo[1], hi[1], h_i, cam.height)
    if x0 + w_i <= 0 or y0 + h_i <= 0 or x0 >= cam.width or y0 >= cam.height:
        raise CropError(f"projected workspace box {(x0, y0, w_i, h_i)} lies outside the "
                        f"{cam.width}x{cam.height} image; check the calibration or give --crop")
    return x0, y0, w_i, h_i


def crop_resize(image: np.ndarray, box: tuple[int, int, int, int], out_size: tuple[int, int]) -> np.ndarray:
    """Cut `box` (x0, y0, w, h) out of an HxWx3 image (black outside it) and resize to out_size (w, h)."""
    x0, y0, w, h = box
    H, W = image.shape[:2]
    ax0, ay0, ax1, ay1 = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
    if ax0 == x0 and ay0 == y0 and ax1 == x0 + w and ay1 == y0 + h:
        region = image[y0:y0 + h, x0:x0 + w]
    else:
        region = np.zeros((h, w, 3), dtype=np.uint8)
        if ax1 > ax0 and ay1 > ay0:
            region[ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] = image[ay0:ay1, ax0:ax1]
    region = np.ascontiguousarray(region)
    out_w, out_h = (int(v) for v in out_size)
    if (w, h) == (out_w, out_h):
        return region
    # Area averaging is the right filter for shrinking but slow at fractional ratios: scale
    # linearly to an integer multiple of the output first, then area-average by that integer.
    k = int(np.ceil(max(w / out_w, h / out_h) - 1e-9))
    if k <= 1:
        return cv2.resize(region, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
    if (w, h) != (k * out_w, k * out_h):
        region = cv2.resize(region, (k * out_w, k * out_h), interpolation=cv2.INTER_LINEAR)
    return cv2.resize(region, (out_w, out_h), interpolation=cv2.INTER_AREA)
