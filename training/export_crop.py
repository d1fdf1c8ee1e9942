"""The fixed image crop of a dataset: the robot's reachable workspace seen through the calibration.

The crop must not depend on where the robot happens to be in a frame (that would leak the label
into the image geometry) nor on the labels; it is computed once per calibration: every backbone
point lies within `length` of the base centre and (bending at most 180 degrees) above the base
plane, so the upper half-ball of radius length + disk radius bounds the robot. That half-ball is
projected through the extrinsics and intrinsics (with distortion), its pixel bounding box widened
by a margin and to the output aspect ratio. Parts of the box outside the image are padded black.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


class CropError(ValueError):
    """The workspace cannot be projected into a sensible crop (camera inside it, behind it...)."""


@dataclass(frozen=True)
class CameraModel:
    width: int
    height: int
    K: np.ndarray                 # 3x3
    D: np.ndarray                 # OpenCV distortion (k1 k2 p1 p2 k3), may be empty
    camera_T_base: np.ndarray     # 4x4: robot_base points -> camera_color


def workspace_points(radius_m: float, n: int = 24) -> np.ndarray:
    """Points on the dome of the upper half-ball of `radius_m` about the base centre [M, 3].

    The dome (its rim included) holds the extreme points of the half-ball, and a perspective
    projection keeps extreme points extreme, so its pixel bounding box is the half-ball's.
    """
    el = np.linspace(0.0, np.pi / 2, n)
    az = np.linspace(0.0, 2 * np.pi, 4 * n, endpoint=False)
    E, A = np.meshgrid(el, az, indexing="ij")
    return radius_m * np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)


def project(cam: CameraModel, points_base: np.ndarray) -> np.ndarray:
    """robot_base points -> pixels [M, 2]; refuses points at or behind the camera."""
    p = np.asarray(points_base, dtype=np.float64)
    pc = p @ cam.camera_T_base[:3, :3].T + cam.camera_T_base[:3, 3]
    if np.any(pc[:, 2] <= 1e-3):
        raise CropError(f"part of the robot workspace is behind or at the camera (min z = {pc[:, 2].min():.4f} m); "
                        f"check /tf (camera_color -> robot_base) or give --crop")
    D = np.asarray(cam.D, dtype=np.float64).ravel()
    uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                              np.asarray(cam.K, dtype=np.float64), D if D.size else None)
    return uv.reshape(-1, 2)


def workspace_crop(cam: CameraModel, radius_m: float, out_size: tuple[int, int],
                   margin: float = 0.05) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) in source pixels: the projected workspace, widened to out_size's aspect."""
    if not radius_m > 0:
        raise CropError(f"workspace radius must be > 0 m, got {radius_m}")
    uv = project(cam, workspace_points(radius_m))
    lo, hi = uv.min(0), uv.max(0)
    size = (hi - lo) * (1.0 + 2.0 * margin)
    centre = (lo + hi) / 2.0
    aspect = out_size[0] / out_size[1]           # w / h of the output
    w, h = float(size[0]), float(size[1])
    if w / h < aspect:
        w = h * aspect
    else:
        h = w / aspect
    w_i, h_i = max(1, int(round(w))), max(1, int(round(h)))
    x0 = int(round(centre[0] - w_i / 2.0))
    y0 = int(round(centre[1] - h_i / 2.0))
    if w_i > 4 * cam.width or h_i > 4 * cam.height:
        raise CropError(f"projected workspace is {w_i}x{h_i} px for a {cam.width}x{cam.height} image; "
                        f"the calibration or the workspace radius ({radius_m} m) looks wrong, or give --crop")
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
