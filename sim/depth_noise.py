"""What a D435 makes of a perfect depth map: stereo noise, edge fattening, holes, quantisation.

The noise is applied to disparity, as stereo matching makes it: d = f*B/z gets an error of
`subpixel` px RMS, so the depth error is RMS = z^2 * subpixel / (f * B) to first order. The
disparity error is spatially correlated over `corr_px` pixels (the matching window), so
averaging a marker-sized patch does not beat the physics. Block matching also smears the
foreground over `fatten_px` pixels of background, and the second imager cannot see background
just beside a foreground edge, which leaves an occlusion band of invalid pixels as wide as the
disparity jump; remaining edge pixels drop out at random.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numba as nb
import numpy as np


class DepthNoiseError(ValueError):
    """Bad depth-noise configuration; the message names the field."""


@dataclass
class DepthNoiseConfig:
    enabled: bool = True
    subpixel: float = 0.08          # disparity noise RMS, px (D435 datasheet figure)
    baseline_m: float = 0.050       # stereo baseline
    corr_px: float = 2.0            # Gaussian correlation sigma of the disparity error, px
    fatten_px: int = 1              # foreground grows this far into the background
    edge_jump_m: float = 0.010      # a depth step larger than this is a silhouette edge
    edge_dropout: float = 0.35      # probability that an edge pixel reads invalid
    shadow: bool = True             # occlusion band beside foreground edges
    shadow_side: str = "left"       # the side of the foreground the band falls on
    min_z_m: float = 0.11           # closer than this reads invalid
    max_z_m: float = 6.0

    def __post_init__(self) -> None:
        for name in ("subpixel", "baseline_m", "corr_px", "edge_jump_m", "min_z_m"):
            if getattr(self, name) < 0:
                raise DepthNoiseError(f"depth_noise.{name} must be >= 0, got {getattr(self, name)}")
        if self.baseline_m == 0:
            raise DepthNoiseError("depth_noise.baseline_m must be > 0")
        if not 0 <= self.edge_dropout <= 1:
            raise DepthNoiseError(f"depth_noise.edge_dropout must be in [0, 1], got {self.edge_dropout}")
        if int(self.fatten_px) != self.fatten_px or self.fatten_px < 0:
            raise DepthNoiseError(f"depth_noise.fatten_px must be a non-negative integer, got {self.fatten_px}")
        if self.shadow_side not in ("left", "right"):
            raise DepthNoiseError(f"depth_noise.shadow_side must be 'left' or 'right', got {self.shadow_side!r}")
        if self.max_z_m <= self.min_z_m:
            raise DepthNoiseError("depth_noise.max_z_m must be > min_z_m")


def depth_rms(z_m, f_px: float, cfg: DepthNoiseConfig | None = None) -> np.ndarray:
    """The model's depth noise RMS at depth z: z^2 * subpixel / (f * B)."""
    cfg = cfg or DepthNoiseConfig()
    z = np.asarray(z_m, float)
    return z * z * cfg.subpixel / (f_px * cfg.baseline_m)


def _grid(corr_px: float) -> tuple[int, float]:
    """Decimation of the noise grid and the blur on it: cheap and still smooth."""
    if corr_px >= 1.5:
        return 2, corr_px / 2.0
    return 1, corr_px


def _raw_field(shape: tuple[int, int], corr_px: float, rng: np.random.Generator) -> np.ndarray:
    h, w = shape
    if corr_px <= 0:
        return rng.standard_normal((h, w), dtype=np.float32)
    g, s = _grid(corr_px)
    small = rng.standard_normal(((h + g - 1) // g, (w + g - 1) // g), dtype=np.float32)
    small = cv2.GaussianBlur(small, (0, 0), s, borderType=cv2.BORDER_REFLECT)
    if g == 1:
        return small
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


@lru_cache(maxsize=16)
def _field_scale(shape: tuple[int, int], corr_px: float) -> float:
    """1 / std of the raw field, measured once (fixed seed) so every frame has unit variance."""
    if corr_px <= 0:
        return 1.0
    rng = np.random.default_rng(12345)
    acc = [float(np.var(_raw_field(shape, corr_px, rng))) for _ in range(6)]
    return float(1.0 / np.sqrt(np.mean(acc)))


def correlated_field(shape: tuple[int, int], corr_px: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-variance Gaussian field with Gaussian correlation of sigma ~corr_px."""
    return _raw_field(shape, corr_px, rng) * np.float32(_field_scale(tuple(shape), float(corr_px)))


@nb.njit(cache=True)
def _finish(zf, edge, field, uni, fB, subpixel, dropout, shadow, left, bias, zmin, zmax, unit):
    """Occlusion band, edge dropout, disparity noise, bias, range and quantisation, one pass."""
    h, w = zf.shape
    out = np.zeros((h, w), np.uint16)
    k = 0
    nu = uni.shape[0]
    inv_unit = 1.0 / unit
    for v in range(h):
        run = -1e30
        for i in range(w):
            u = w - 1 - i if left else i
            zz = zf[v, u]
            if zz > 1e5:              # nothing there: no match, no occluder
                continue
            disp = fB / zz
            key = disp - u if left else disp + u
            if shadow:
                hidden = run > key + 0.5
                if key > run:
                    run = key
                if hidden:
                    continue
            if edge[v, u] and dropout > 0.0:
                r = uni[k % nu]
                k += 1
                if r < dropout:
                    continue
            d = disp + subpixel * field[v, u]
            if d <= 0.0:
                continue
            zm = fB / d + bias
            if zm < zmin or zm > zmax:
                continue
            q = zm * inv_unit + 0.5
            if q >= 1.0 and q < 65535.5:
                out[v, u] = np.uint16(q)
    return out


def apply(z_true: np.ndarray, f_px: float, unit_m: float, bias_m: float, cfg: DepthNoiseConfig,
          rng: np.random.Generator) -> np.ndarray:
    """Perfect depth (H,W float, metres, inf/0 = nothing) -> D435-like uint16 depth units."""
    z = np.asarray(z_true, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        z = np.where(z > 0, z, np.float32(np.inf))         # NaN, 0, negative: nothing there
    on = cfg.enabled
    jump = np.float32(cfg.edge_jump_m)
    if on and cfg.fatten_px > 0:
        zmin = cv2.erode(z, np.ones((2 * cfg.fatten_px + 1,) * 2, np.uint8))
        with np.errstate(invalid="ignore"):
            z = np.where(z - zmin > jump, zmin, z)
    if on and cfg.edge_dropout > 0:
        k3 = np.ones((3, 3), np.uint8)
        with np.errstate(invalid="ignore"):
            edge = (cv2.dilate(z, k3) - cv2.erode(z, k3)) > jump
        uni = rng.random(4096)
    else:
        edge = np.zeros(z.shape, bool)
        uni = np.ones(1)
    if on and cfg.subpixel > 0:
        field = correlated_field(z.shape, cfg.corr_px, rng)
    else:
        field = np.zeros(z.shape, np.float32)
    return _finish(z, edge, field, uni, float(f_px * cfg.baseline_m), float(cfg.subpixel) if on else 0.0,
                   float(cfg.edge_dropout) if on else 0.0, bool(cfg.shadow and on),
                   cfg.shadow_side == "left", float(bias_m), float(cfg.min_z_m), float(cfg.max_z_m),
                   float(unit_m))


def decode(depth_u16: np.ndarray, unit_m: float) -> np.ndarray:
    """uint16 depth units -> metres, NaN where invalid."""
    d = depth_u16.astype(np.float32) * np.float32(unit_m)
    d[depth_u16 == 0] = np.nan
    return d
