"""Depth -> the 3D centre of a marker sphere, i.e. the backbone point it sits on.

Each valid depth pixel of the blob's central region is a point on the sphere's visible surface;
with the centre constrained to the fitted centre ray d and the radius known from the robot
description, every pixel gives its own closed-form centre range t_i (the surface point lies at
distance R from t_i * d). A trimmed mean of the t_i is the estimate: zeros are ignored, edge and
occluder pixels are outvoted, and the surface-to-centreline correction (R along the viewing ray,
exactly, for a sphere) is part of the model rather than an afterthought.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labeling.camera import CameraModel


@dataclass(frozen=True)
class DepthParams:
    core_fraction: float = 0.8      # use pixels within this share of the silhouette radius
    min_pixels: int = 4             # fewer valid depth pixels than this: DEPTH_INVALID
    trim_sigma: float = 2.5         # reject t_i beyond this many robust sigmas
    max_spread_m: float = 0.004     # robust spread of t_i above this: depth unreliable


@dataclass
class DepthFit:
    ok: bool
    range_m: float                  # |centre|, along the unit centre ray
    n_used: int
    n_valid: int
    n_total: int
    spread_m: float                 # robust sigma of per-pixel ranges
    sigma_m: float                  # standard error of the estimate


def to_metres(raw: np.ndarray, scale_m: float, bias_m: float) -> np.ndarray:
    z = raw.astype(np.float64) * scale_m - bias_m
    return np.where(raw > 0, z, np.nan)


def sphere_centre(cam: CameraModel, depth_raw: np.ndarray, scale_m: float, bias_m: float,
                  xs: np.ndarray, ys: np.ndarray, d: np.ndarray, tan_alpha: float,
                  radius_m: float, p: DepthParams) -> DepthFit:
    from labeling._fit import centre_ranges

    n_total = int(xs.size)
    if n_total == 0:
        return DepthFit(False, float("nan"), 0, 0, 0, float("nan"), float("nan"))
    u = cam.rays_unit[ys, xs].astype(np.float64)
    raw = depth_raw[ys, xs].astype(np.float64)
    cos_core = float(np.cos(np.arctan(tan_alpha) * p.core_fraction))
    ok, rng, n_used, n_valid, spread = centre_ranges(u, raw, float(scale_m), float(bias_m),
                                                     np.asarray(d, np.float64), float(radius_m),
                                                     cos_core, p.min_pixels, p.trim_sigma)
    ok = bool(ok) and spread <= p.max_spread_m
    return DepthFit(ok, float(rng), int(n_used), int(n_valid), n_total, float(spread),
                    float(spread) / np.sqrt(max(n_used, 1)))


def naive_point(cam: CameraModel, depth_raw: np.ndarray, scale_m: float, bias_m: float,
                mean_uv: np.ndarray) -> np.ndarray:
    """The baseline to beat: one depth pixel at the blob mean, deprojected, no correction."""
    return naive_points(cam, depth_raw, scale_m, bias_m, np.asarray(mean_uv)[None])[0]


def naive_points(cam: CameraModel, depth_raw: np.ndarray, scale_m: float, bias_m: float,
                 mean_uv: np.ndarray) -> np.ndarray:
    """naive_point of N blob means at once (Nx2 in, Nx3 out, NaN where no depth)."""
    out = np.full((len(mean_uv), 3), np.nan)
    z = np.full(len(mean_uv), np.nan)
    for i, (mu, mv) in enumerate(mean_uv):
        u, v = int(round(mu)), int(round(mv))
        if 0 <= u < cam.width and 0 <= v < cam.height and depth_raw[v, u] != 0:
            z[i] = float(depth_raw[v, u]) * scale_m - bias_m
    ok = ~np.isnan(z)
    if ok.any():
        xy = cam.pixel_to_xy(np.asarray(mean_uv, dtype=float)[ok])
        out[ok, 0], out[ok, 1], out[ok, 2] = xy[:, 0] * z[ok], xy[:, 1] * z[ok], z[ok]
    return out
