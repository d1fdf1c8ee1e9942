"""Marker colour model -> a 7-bit-per-channel RGB look-up table.

Any colour model with `mask(rgb_uint8) -> bool` (the calibration's `MarkerColourModel`, an HSV box)
is evaluated once on every quantised RGB value, so per-frame segmentation of an ROI is one integer
index and one table read instead of a float HSV conversion.
"""

from __future__ import annotations

import numpy as np

BITS = 7
_SHIFT = 8 - BITS


def build_lut(model) -> np.ndarray:
    """uint8 table of 2**(3*BITS) entries, 1 where the model calls the colour a marker colour."""
    n = 1 << BITS
    levels = (np.arange(n, dtype=np.uint16) << _SHIFT) + ((1 << _SHIFT) >> 1)
    levels = levels.clip(0, 255).astype(np.uint8)
    r, g, b = np.meshgrid(levels, levels, levels, indexing="ij")
    rgb = np.stack([r.ravel(), g.ravel(), b.ravel()], axis=1).reshape(-1, 1, 3)
    mask = np.asarray(model.mask(rgb)).reshape(-1)
    return mask.astype(np.uint8)


def swap_order(lut: np.ndarray) -> np.ndarray:
    """The same table indexed by (b, g, r) instead of (r, g, b)."""
    n = 1 << BITS
    return np.ascontiguousarray(lut.reshape(n, n, n).transpose(2, 1, 0)).reshape(-1)


def lut_index(rgb: np.ndarray) -> np.ndarray:
    c = rgb.astype(np.int32) >> _SHIFT
    return (c[..., 0] << (2 * BITS)) | (c[..., 1] << BITS) | c[..., 2]


def apply_lut(lut: np.ndarray, rgb: np.ndarray, stride: int = 1) -> np.ndarray:
    """HxWx3 uint8 RGB (every stride-th pixel) -> uint8 mask (0/1)."""
    from labeling._fit import lut_mask

    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected HxWx3 uint8 RGB, got {rgb.dtype} {rgb.shape}")
    return lut_mask(rgb, lut, int(stride), _SHIFT, BITS)
