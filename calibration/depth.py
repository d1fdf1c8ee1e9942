"""Depth unit, scale and bias, checked against the board plane.

The board's pose from PnP (colour image, intrinsics) predicts, for every pixel on the board, the
depth z the camera should report. Comparing the aligned depth image with that prediction gives
the depth bias (a constant offset, what a D435 shows after a poor on-chip calibration), and, when
views span a range of distances, the scale. A plane fitted to the depth points themselves is
compared with the PnP plane too: a tilt between them means misaligned depth, not a bias.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from calibration.boards import BoardSpec
from tdcr.calibration_file import CalibrationError, DepthCal, IntrinsicsCal

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DepthConfig:
    inset_squares: float = 0.5       # ignore this much of the board's rim (edge fattening, holes)
    min_pixels: int = 500
    outlier_sigma: float = 4.0       # robust rejection of depth residuals (MAD-based)
    max_tilt_deg: float = 3.0        # refuse when depth plane and PnP plane disagree this much
    correlation_px: float = 5.0      # depth noise correlation length, for the 1-view error bar
    max_step_m: float = 0.006        # a depth step above this within step_radius_px is an edge
    step_radius_px: int = 3
    min_scale_span_m: float = 0.08   # views spanning this range of z also fit the scale
    max_scale_error: float = 0.05    # refuse a scale further than this from 1 (wrong unit)
    max_bias_m: float = 0.02         # a D435 is off by millimetres; centimetres mean a wrong unit


@dataclass(frozen=True)
class DepthView:
    bias_m: float                    # robust mean of measured - PnP-predicted depth
    resid_rms_m: float               # RMS about the bias
    n_pixels: int
    tilt_deg: float                  # angle between the depth-fitted plane and the PnP plane
    mean_z_m: float
    z_pred: np.ndarray               # per-pixel predicted and measured depth (for the scale fit)
    z_meas: np.ndarray


def board_mask(spec: BoardSpec, intr: IntrinsicsCal, camera_T_board: np.ndarray,
               inset_m: float) -> np.ndarray:
    """Pixels inside the board pattern, shrunk by inset_m on each side."""
    w, h = spec.size_m
    n = 16       # sample the outline densely: straight edges bend under distortion
    s = np.linspace(0, 1, n, endpoint=False)
    x0, x1, y0, y1 = inset_m, w - inset_m, inset_m, h - inset_m
    if x1 <= x0 or y1 <= y0:
        raise CalibrationError("depth: board inset leaves no area")
    outline = np.concatenate([
        np.stack([x0 + (x1 - x0) * s, np.full(n, y0)], 1), np.stack([np.full(n, x1), y0 + (y1 - y0) * s], 1),
        np.stack([x1 - (x1 - x0) * s, np.full(n, y1)], 1), np.stack([np.full(n, x0), y1 - (y1 - y0) * s], 1)])
    obj = np.concatenate([outline, np.zeros((len(outline), 1))], axis=1)
    rvec, _ = cv2.Rodrigues(camera_T_board[:3, :3])
    img, _ = cv2.projectPoints(obj, rvec, camera_T_board[:3, 3], intr.K(), intr.dist())
    mask = np.zeros((intr.height, intr.width), np.uint8)
    cv2.fillPoly(mask, [np.round(img.reshape(-1, 2) * 16).astype(np.int32)], 1, shift=4)
    return mask.astype(bool)


def smooth_depth_mask(depth_raw: np.ndarray, depth_scale_m: float, max_step_m: float,
                      radius_px: int) -> np.ndarray:
    """Pixels whose neighbourhood holds no depth step: away from occluders' silhouettes, where
    the sensor fattens foreground edges and mixes depths."""
    z = np.where(depth_raw > 0, depth_raw.astype(np.float32) * depth_scale_m, np.nan)
    k = np.ones((2 * radius_px + 1,) * 2, np.uint8)
    zmax = cv2.dilate(np.nan_to_num(z, nan=0.0), k)
    zmin = cv2.erode(np.nan_to_num(z, nan=1e6), k)
    holes = cv2.dilate((depth_raw == 0).astype(np.uint8), k).astype(bool)
    return ((zmax - zmin) < max_step_m) & ~holes


def _check_unit(depth_raw, depth_scale_m, mask, spec, camera_T_board) -> None:
    """Before anything finer: does the depth read the board's distance at all?"""
    v, u = np.nonzero(mask & (depth_raw > 0))
    if len(u) < 50:
        return
    centre = np.array([spec.size_m[0] / 2, spec.size_m[1] / 2, 0.0])    # z along the board is
    z_pred = float(camera_T_board[2, 3] + camera_T_board[2, :3] @ centre)  # about linear: median
    ratio = float(np.median(depth_raw[v, u])) * depth_scale_m / max(abs(z_pred), 1e-6)
    if not 0.8 < ratio < 1.25:
        raise CalibrationError(
            f"depth refused: the board reads {ratio:.2f}x its distance from the colour image; the "
            f"depth unit {depth_scale_m:g} m is wrong, or the depth is not this camera's")


def depth_view(depth_raw: np.ndarray, depth_scale_m: float, spec: BoardSpec, intr: IntrinsicsCal,
               camera_T_board: np.ndarray, config: DepthConfig = DepthConfig(),
               image_points: np.ndarray | None = None) -> DepthView:
    """One view's bias. image_points: the detected corners; the region used is then limited to
    their convex hull, which leaves out the parts of the board that something hides."""
    if depth_raw.shape != (intr.height, intr.width):
        raise CalibrationError(
            f"depth image is {depth_raw.shape[1]}x{depth_raw.shape[0]}, colour intrinsics are "
            f"{intr.width}x{intr.height}: depth must be aligned to colour")
    mask = board_mask(spec, intr, camera_T_board, config.inset_squares * spec.square_m)
    if image_points is not None and len(image_points) >= 3:
        hull = cv2.convexHull(np.round(np.asarray(image_points) * 16).astype(np.int32))
        region = np.zeros_like(mask, dtype=np.uint8)
        cv2.fillConvexPoly(region, hull, 1, shift=4)
        mask &= region.astype(bool)
    _check_unit(depth_raw, depth_scale_m, mask, spec, camera_T_board)
    mask &= smooth_depth_mask(depth_raw, depth_scale_m, config.max_step_m, config.step_radius_px)
    v, u = np.nonzero(mask)
    if len(u) < config.min_pixels:
        raise CalibrationError(
            f"depth: only {len(u)} valid depth pixels on the board, need {config.min_pixels}")
    xy = intr.to_intrinsics().pixel_to_xy(np.stack([u, v], axis=1))
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    n = camera_T_board[:3, 2]
    d = float(n @ camera_T_board[:3, 3])
    z_pred = d / (rays @ n)
    z_meas = depth_raw[v, u].astype(np.float64) * depth_scale_m
    r = z_meas - z_pred
    med = np.median(r)
    mad = 1.4826 * np.median(np.abs(r - med)) + 1e-9
    keep = np.abs(r - med) < config.outlier_sigma * mad
    r_k = r[keep]
    bias = float(np.mean(r_k))
    # plane through the measured points (z = a x + b y + c in normalised coordinates, i.e.
    # 1/z linear in the ray): compare its normal with the PnP normal
    P = rays[keep] * z_meas[keep, None]
    c = P.mean(axis=0)
    normal = np.linalg.svd(P - c, full_matrices=False)[2][2]
    tilt = float(np.degrees(np.arccos(min(1.0, abs(float(normal @ n))))))
    return DepthView(bias, float(np.sqrt(np.mean((r_k - bias) ** 2))), int(keep.sum()), tilt,
                     float(np.mean(z_pred)), z_pred[keep], z_meas[keep])


def calibrate_depth(views: Sequence[tuple], depth_scale_m: float,
                    spec: BoardSpec, intr: IntrinsicsCal, config: DepthConfig = DepthConfig(),
                    pose_depth_std_m: float = 0.0,
                    scale_views: Sequence[tuple] = ()) -> tuple[DepthCal, dict]:
    """views: (raw aligned depth, camera_T_board from PnP[, detected image points]) tuples.
    Returns the section and the figures.

    scale_views: further views (e.g. a board held at several distances) used only for the scale
    check; the bias comes from `views` (the board at the working distance, facing the camera).

    pose_depth_std_m: the PnP pose's own depth uncertainty (PoseEstimate.point_depth_std plus the
    intrinsics' focal-length error times distance); it bounds how well any bias can be known.
    """
    if not views:
        raise CalibrationError("depth: no views")

    def run(vs):
        return [depth_view(v[0], depth_scale_m, spec, intr, v[1], config, v[2] if len(v) > 2 else None)
                for v in vs]

    res = run(views)
    extra = run(scale_views) if scale_views else []
    tilts = [r.tilt_deg for r in res]
    if max(tilts) > config.max_tilt_deg:
        raise CalibrationError(
            f"depth refused: the depth plane is tilted {max(tilts):.2f} deg against the board's PnP "
            f"plane (limit {config.max_tilt_deg} deg): depth not aligned to colour, or wrong intrinsics")
    biases = np.array([r.bias_m for r in res])
    bias = float(biases.mean())
    if abs(bias) > config.max_bias_m:
        raise CalibrationError(
            f"depth refused: the depth reads {bias * 1e3:+.1f} mm off the board's plane (limit "
            f"{config.max_bias_m * 1e3:.0f} mm); the depth unit {depth_scale_m:g} m is wrong, or "
            "the depth is not aligned to this colour camera")
    if len(res) >= 3:
        err = float(biases.std(ddof=1) / np.sqrt(len(res)))
    else:   # noise is spatially correlated: count independent patches, not pixels
        n_eff = sum(r.n_pixels for r in res) / config.correlation_px ** 2
        err = float(np.sqrt(np.mean([r.resid_rms_m ** 2 for r in res])) / np.sqrt(max(n_eff, 1.0)))
    err = float(np.hypot(err, pose_depth_std_m))
    z = np.array([r.mean_z_m for r in res + extra])
    figures = {"depth_bias_m": bias, "depth_bias_err_m": err, "depth_plane_tilt_deg": max(tilts),
               "depth_views": len(res), "depth_scale_views": len(res) + len(extra),
               "depth_scale_ratio": None}
    if z.max() - z.min() >= config.min_scale_span_m:
        zp = np.concatenate([r.z_pred for r in res + extra])
        zm = np.concatenate([r.z_meas for r in res + extra])
        slope, intercept = np.polyfit(zp, zm, 1)
        figures["depth_scale_ratio"] = float(slope)
        if abs(slope - 1.0) > config.max_scale_error:
            raise CalibrationError(
                f"depth refused: depth grows {slope:.4f}x as fast as the board's distance (PnP); "
                f"the depth unit {depth_scale_m:g} m is wrong, or the depth is not this camera's")
        if abs(slope - 1.0) > 0.01:
            log.warning("depth scale off by %.1f %%", (slope - 1) * 100)
    plane_rms = float(np.sqrt(np.mean([r.resid_rms_m ** 2 for r in res])))
    cal = DepthCal(depth_scale_m=depth_scale_m, depth_bias_m=bias, depth_bias_err_m=err,
                   plane_rms_m=plane_rms, n_views=len(res), method="board_plane")
    return cal, figures
