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


BANK_SEED = 20240605
BANK_SCALE = 4096.0                # int16 bank units per standard deviation (clips at 8)


@lru_cache(maxsize=4)
def noise_bank(shape: tuple[int, int], corr_px: float) -> np.ndarray:
    """Two independent correlated fields (2, BH, BW), zero mean and unit variance each, stored as
    int16 in units of 1/BANK_SCALE (half the memory traffic of float32; the rounding adds 1e-8 of
    the variance), at least twice the frame in each direction. Built once per (shape, corr_px): drawing a fresh
    field per frame cost more than the rest of the sensor model, while a frame's noise taken as
    the sum of two windows at random offsets (and random signs) is still a fresh sample of the
    same stationary field: two frames only share noise if both offsets coincide (~1e-11)."""
    h, w = (int(x) for x in shape)
    bh, bw = max(2 * h, h + 256), max(2 * w, w + 256)
    rng = np.random.default_rng(BANK_SEED)
    bank = np.stack([_raw_field((bh, bw), corr_px, rng) for _ in range(2)]).astype(np.float32)
    bank -= bank.mean(axis=(1, 2), keepdims=True)
    bank /= bank.std(axis=(1, 2), keepdims=True)
    bank = np.rint(np.clip(bank * BANK_SCALE, -32767, 32767)).astype(np.int16)
    bank.setflags(write=False)
    return bank


def _bank_draw(shape: tuple[int, int], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame window offsets (oy_a, ox_a, oy_b, ox_b) and signs into the bank."""
    h, w = shape
    bh, bw = max(2 * h, h + 256), max(2 * w, w + 256)
    o = rng.integers(0, [bh - h + 1, bw - w + 1, bh - h + 1, bw - w + 1]).astype(np.int64)
    s = np.where(rng.random(2) < 0.5, -1.0, 1.0)
    return o, s


_NO_BANK = np.zeros((2, 1, 1), np.int16)
_NO_BANK.setflags(write=False)


@nb.njit(cache=True, nogil=True)
def _uniform(seed, v, u, w):
    """Counter-based uniform in [0, 1) for pixel (v, u) (SplitMix64): one independent draw per
    pixel whatever order pixels are visited in, so static rows can be skipped."""
    x = seed + np.uint64(v * w + u + 1) * np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    x = x ^ (x >> np.uint64(31))
    return float(x >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _disparity_row(zr, fb, disp):
    for u in range(zr.shape[0]):
        disp[u] = fb / zr[u]


@nb.njit(cache=True, nogil=True)
def _scan(disp, u, left, nothing, run):
    """One step of the occlusion scan: (hidden, new run) for pixel u of a row's disparities.
    run is the largest (disparity -/+ column) seen so far from the shadow side's far end."""
    dp = disp[u]
    if dp <= nothing:                  # nothing there: no match, no occluder
        return False, run
    key = float(dp) - u if left else float(dp) + u
    return run > key + 0.5, max(run, key)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def static_scan(zf, fB, left):
    """(hidden mask, run before each pixel) of the occlusion scan over a whole map, for `_finish`
    to reuse on the rows and columns a frame leaves as they were."""
    h, w = zf.shape
    hidden = np.zeros((h, w), np.bool_)
    prev = np.empty((h, w), np.float64)
    disp = np.empty(w, np.float32)
    fb = np.float32(fB)
    nothing = np.float32(fB * 1e-5)
    for v in range(h):
        _disparity_row(zf[v], fb, disp)
        run = -1e30
        for i in range(w):
            u = w - 1 - i if left else i
            prev[v, u] = run
            hid, run = _scan(disp, u, left, nothing, run)
            hidden[v, u] = hid
    return hidden, prev


@nb.njit(cache=True, nogil=True, error_model="numpy")
def static_disparity(zf, fB):
    """f*B / z of a whole (static) map in float32, as `_finish` divides per pixel: read by the rows
    a frame leaves as they were (one division a pixel less there)."""
    h, w = zf.shape
    out = np.empty((h, w), np.float32)
    fb = np.float32(fB)
    for v in range(h):
        _disparity_row(zf[v], fb, out[v])
    return out


@nb.njit(cache=True, nogil=True, error_model="numpy")   # x/0 = inf, no check: the row loops vectorise
def _finish(zf, edge, bank, offs, signs, seed, fB, subpixel, dropout, shadow, left, bias, zmin, zmax, unit,
            s_hidden, s_prev, rows, hptr, hcol, eptr, ecol, s_disp):
    """Disparity noise, bias, range and quantisation, then occlusion band and edge dropout.

    Per row, a branch-free float32 pass (vectorised by LLVM) turns true depth into quantised
    noisy depth; the occlusion scan then clears what the second imager cannot see, and edge
    pixels drop out. The disparity error of pixel (v, u) is the sum of two bank windows at
    `offs` over sqrt(2). float32 keeps the depth within 1e-7 relative, far below the 0.1 mm
    unit. With a static scan (s_hidden, s_prev non-empty), zf equals the static map outside
    columns rows[v, 0]..rows[v, 1] of each row v (none where rows[v, 1] < rows[v, 0]): other rows
    take the static mask, and a changed row is scanned from its changed columns only until its
    running maximum meets the static one again (exactly equal results).
    Static pixels are visited from per-row lists (CSR: row v's columns are col[ptr[v]:ptr[v+1]])
    of the static map's hidden (hptr, hcol) and edge (eptr, ecol) pixels instead of row scans:
    only they can be cleared there, and the dropout draw is per pixel, so the result is the same.
    s_disp (non-empty): `static_disparity` of that static map, whose rows the static rows read
    instead of dividing (the same float32 values)."""
    h, w = zf.shape
    out = np.empty((h, w), np.uint16)
    disp = np.empty(w, np.float32)
    f32 = np.float32
    fb = f32(fB)
    nothing = f32(fB * 1e-5)               # true depth beyond 1e5 m: nothing there
    inv_unit = f32(1.0 / unit)
    b32, lo, hi = f32(bias), f32(zmin), f32(zmax)
    ka = f32(signs[0] * subpixel * 0.7071067811865476 / 4096.0)     # bank units -> px
    kb = f32(signs[1] * subpixel * 0.7071067811865476 / 4096.0)
    oya, oxa, oyb, oxb = offs[0], offs[1], offs[2], offs[3]
    noisy = subpixel > 0.0
    have_static = s_hidden.shape[0] == h
    have_disp = have_static and s_disp.shape[0] == h
    for v in range(h):
        zr = zf[v]
        orow = out[v]
        if noisy and have_disp and rows[v, 1] < rows[v, 0]:
            # a static row: its disparity is the static map's (the scan needs none here)
            ra = bank[0, v + oya, oxa:oxa + w]
            rb = bank[1, v + oyb, oxb:oxb + w]
            sd = s_disp[v]
            for u in range(w):
                dp = sd[u]
                d = dp + ka * f32(ra[u]) + kb * f32(rb[u])
                zm = fb / d + b32
                q = zm * inv_unit + f32(0.5)
                ok = (dp > nothing) & (d > f32(0.0)) & (zm >= lo) & (zm <= hi) & (q >= f32(1.0)) & (q < f32(65535.5))
                orow[u] = np.uint16(q if ok else f32(0.0))
        elif noisy:
            ra = bank[0, v + oya, oxa:oxa + w]
            rb = bank[1, v + oyb, oxb:oxb + w]
            for u in range(w):
                dp = fb / zr[u]
                disp[u] = dp
                d = dp + ka * f32(ra[u]) + kb * f32(rb[u])
                zm = fb / d + b32
                q = zm * inv_unit + f32(0.5)
                ok = (dp > nothing) & (d > f32(0.0)) & (zm >= lo) & (zm <= hi) & (q >= f32(1.0)) & (q < f32(65535.5))
                orow[u] = np.uint16(q if ok else f32(0.0))
        else:
            for u in range(w):
                dp = fb / zr[u]
                disp[u] = dp
                zm = fb / dp + b32
                q = zm * inv_unit + f32(0.5)
                ok = (dp > nothing) & (zm >= lo) & (zm <= hi) & (q >= f32(1.0)) & (q < f32(65535.5))
                orow[u] = np.uint16(q if ok else f32(0.0))
        r0, r2 = (rows[v, 0], rows[v, 1]) if have_static else (1, 0)
        static_row = have_static and r2 < r0
        if shadow:
            if static_row:
                for j in range(hptr[v], hptr[v + 1]):
                    orow[hcol[j]] = 0
            elif have_static:
                # static up to the changed columns, scanned through them, static again once the run agrees
                pr = s_prev[v]
                if left:
                    for j in range(hptr[v], hptr[v + 1]):
                        if hcol[j] > r2:
                            orow[hcol[j]] = 0
                    run = pr[r2]
                    u = r2
                    while u >= 0:
                        if u < r0 and run == pr[u]:
                            break
                        hid, run = _scan(disp, u, True, nothing, run)
                        if hid:
                            orow[u] = 0
                        u -= 1
                    for j in range(hptr[v], hptr[v + 1]):
                        if hcol[j] <= u:
                            orow[hcol[j]] = 0
                else:
                    for j in range(hptr[v], hptr[v + 1]):
                        if hcol[j] < r0:
                            orow[hcol[j]] = 0
                    run = pr[r0]
                    u = r0
                    while u < w:
                        if u > r2 and run == pr[u]:
                            break
                        hid, run = _scan(disp, u, False, nothing, run)
                        if hid:
                            orow[u] = 0
                        u += 1
                    for j in range(hptr[v], hptr[v + 1]):
                        if hcol[j] >= u:
                            orow[hcol[j]] = 0
            else:
                run = -1e30
                for i in range(w):
                    u = w - 1 - i if left else i
                    hid, run = _scan(disp, u, left, nothing, run)
                    if hid:
                        orow[u] = 0
        if dropout > 0.0:
            er = edge[v]
            if have_static:
                # static edge pixels from the list (outside the changed columns of the row)
                for j in range(eptr[v], eptr[v + 1]):
                    u = ecol[j]
                    if (static_row or u < r0 or u > r2) and orow[u] != 0 and _uniform(seed, v, u, w) < dropout:
                        orow[u] = 0
                if not static_row:
                    for u in range(r0, r2 + 1):
                        if er[u] and orow[u] != 0 and _uniform(seed, v, u, w) < dropout:
                            orow[u] = 0
            else:
                for u in range(w):
                    if er[u] and orow[u] != 0 and _uniform(seed, v, u, w) < dropout:
                        orow[u] = 0
    return out


def prepare(z_true: np.ndarray) -> np.ndarray:
    """Perfect depth -> float32 with inf wherever nothing is there (NaN, 0, negative)."""
    z = np.asarray(z_true, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        return np.where(z > 0, z, np.float32(np.inf))


def fatten_and_edges(z: np.ndarray, cfg: DepthNoiseConfig) -> tuple[np.ndarray, np.ndarray]:
    """(depth with the foreground grown by fatten_px, silhouette-edge mask) of a prepared map."""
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
    else:
        edge = np.zeros(z.shape, bool)
    return z, edge


_NO_SCAN = (np.zeros((0, 0), np.bool_), np.zeros((0, 0), np.float64))
_NO_DISP = np.zeros((0, 0), np.float32)
_NO_LISTS = (np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64))


def finish(zf: np.ndarray, edge: np.ndarray, f_px: float, unit_m: float, bias_m: float,
           cfg: DepthNoiseConfig, rng: np.random.Generator, static=None, rect=None,
           boxes=None) -> np.ndarray:
    """The random part of the model on a fattened map and its edge mask -> uint16 depth units.
    static: `static_scan` of a map that zf equals outside rect (u0, v0, u1, v1), or outside the
    union of boxes (inclusive boxes like rect; tighter per row than their bounding rect), to reuse."""
    on = cfg.enabled
    seed = np.uint64(rng.integers(0, 2 ** 63))
    if on and cfg.subpixel > 0:
        bank = noise_bank(tuple(zf.shape), float(cfg.corr_px))
        offs, signs = _bank_draw(zf.shape, rng)
    else:
        bank, offs, signs = _NO_BANK, np.zeros(4, np.int64), np.ones(2)
    if static is None:
        s_hidden, s_prev, lists = _NO_SCAN[0], _NO_SCAN[1], _NO_LISTS
    else:
        s_hidden, s_prev = static[0], static[1]
        # (hidden, prev) from `static_scan`, optionally + `static_lists(hidden, static edge)`
        # (outside the changed columns the current edge mask is the static one; inside, every pixel is checked)
        lists = static[2:6] if len(static) >= 6 else static_lists(s_hidden, edge)
    # optionally + `static_disparity(static map, f_px * cfg.baseline_m)`: read, not recomputed
    s_disp = static[6] if static is not None and len(static) >= 7 else _NO_DISP
    rows = changed_rows(zf.shape[0], [rect] if boxes is None and rect is not None else (boxes or ()))
    return _finish(np.ascontiguousarray(zf, np.float32), edge, bank, offs, signs, seed,
                   float(f_px * cfg.baseline_m), float(cfg.subpixel) if on else 0.0,
                   float(cfg.edge_dropout) if on else 0.0, bool(cfg.shadow and on), cfg.shadow_side == "left",
                   float(bias_m), float(cfg.min_z_m), float(cfg.max_z_m), float(unit_m), s_hidden, s_prev, rows,
                   *lists, s_disp)


def changed_rows(h: int, boxes) -> np.ndarray:
    """(h, 2) first and last changed column of each row under inclusive boxes (u0, v0, u1, v1);
    (1, 0) for a row that none covers."""
    return _changed_rows(int(h), np.asarray(boxes, np.int64).reshape(-1, 4))


@nb.njit(cache=True, nogil=True)
def _changed_rows(h, boxes):
    rows = np.empty((h, 2), np.int64)
    rows[:, 0] = np.iinfo(np.int64).max
    rows[:, 1] = -1
    for b in range(boxes.shape[0]):
        u0, v0, u1, v1 = boxes[b, 0], boxes[b, 1], boxes[b, 2], boxes[b, 3]
        for v in range(max(v0, 0), min(max(v1 + 1, 0), h)):
            rows[v, 0] = min(rows[v, 0], u0)
            rows[v, 1] = max(rows[v, 1], u1)
    for v in range(h):
        if rows[v, 1] < 0:
            rows[v, 0], rows[v, 1] = 1, 0
    return rows


def static_lists(hidden: np.ndarray, edge: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-row column lists (CSR: ptr (H+1,), col) of a static map's hidden and edge pixels,
    for `finish(static=(hidden, prev, *static_lists(hidden, edge)))`."""
    out = []
    for mask in (hidden, edge):
        rows, cols = np.nonzero(mask)
        ptr = np.zeros(mask.shape[0] + 1, np.int64)
        np.cumsum(np.bincount(rows, minlength=mask.shape[0]), out=ptr[1:])
        out += [ptr, cols.astype(np.int64)]
    return tuple(out)



def margin(cfg: DepthNoiseConfig) -> int:
    """How far (px) a change of the true depth reaches into the fattened map and edge mask."""
    return int(cfg.fatten_px) + 1 if cfg.enabled else 0


def update_region(zf: np.ndarray, edge: np.ndarray, z_true: np.ndarray, rect, cfg: DepthNoiseConfig):
    """Redo fattening and edges where the true depth changed, inside rect = (u0, v0, u1, v1)
    (inclusive), in place on zf/edge that hold the result for the map before the change; returns
    the box where zf/edge changed. Equal to `fatten_and_edges` on the whole map, bit for bit
    (`_fatten_edges_box` is OpenCV's erode/dilate with its constant border, in one pass)."""
    h, w = z_true.shape
    u0, v0, u1, v1 = (int(x) for x in rect)
    m = margin(cfg)
    # pixels whose result can change
    a0, b0, a1, b1 = max(u0 - m, 0), max(v0 - m, 0), min(u1 + m, w - 1), min(v1 + m, h - 1)
    if a1 < a0 or b1 < b0:
        return None
    on = cfg.enabled
    _fatten_edges_box(np.asarray(z_true, np.float32), zf, edge, a0, b0, a1, b1, int(cfg.fatten_px),
                      np.float32(cfg.edge_jump_m), bool(on and cfg.fatten_px > 0), bool(on and cfg.edge_dropout > 0))
    return a0, b0, a1, b1          # where zf and edge may now differ


_FLT_MAX = np.float32(np.finfo(np.float32).max)    # OpenCV's erode/dilate border value (+-)


@nb.njit(cache=True, nogil=True)
def _min_filter(a, r, rows, cols):
    """out[y, x] = min of a[y:y + 2r + 1, x:x + 2r + 1], for y < rows, x < cols (separable)."""
    tmp = a[:, :cols].copy()
    for d in range(1, 2 * r + 1):
        for y in range(a.shape[0]):
            for x in range(cols):
                tmp[y, x] = min(tmp[y, x], a[y, x + d])
    out = tmp[:rows].copy()
    for d in range(1, 2 * r + 1):
        for y in range(rows):
            for x in range(cols):
                out[y, x] = min(out[y, x], tmp[y + d, x])
    return out


@nb.njit(cache=True, nogil=True)
def _fatten_edges_box(z_true, zf, edge, a0, b0, a1, b1, f, jump, fat, edges):
    """`fatten_and_edges(prepare(z_true))` written into zf/edge on the box (a0, b0)-(a1, b1):
    erosion over (2f+1)^2, then 3x3 dilation minus erosion; pixels outside the image count as
    +FLT_MAX (erode) / -FLT_MAX (dilate), as with cv2's default constant border. min and max are
    exact, so the separable filters here equal OpenCV's bit for bit."""
    h, w = z_true.shape
    big = _FLT_MAX
    inf = np.float32(np.inf)
    F = f if fat else 0
    # z2 (the fattened map) is needed on the box grown by 1; its erosion reads F further
    g0, h0, g1, h1 = a0 - 1, b0 - 1, a1 + 1, b1 + 1
    n_r, n_c = h1 - h0 + 1, g1 - g0 + 1
    P = np.full((n_r + 2 * F, n_c + 2 * F), inf, np.float32)        # prepared depth, +inf outside
    for y in range(max(h0 - F, 0), min(h1 + F, h - 1) + 1):
        for x in range(max(g0 - F, 0), min(g1 + F, w - 1) + 1):
            z = z_true[y, x]
            P[y - h0 + F, x - g0 + F] = z if z > np.float32(0.0) else inf
    z2 = P[F:F + n_r, F:F + n_c].copy()
    if fat:
        mn = _min_filter(P, F, n_r, n_c)
        for y in range(n_r):
            v = h0 + y
            for x in range(n_c):
                u = g0 + x
                m = mn[y, x]
                if v - F < 0 or v + F > h - 1 or u - F < 0 or u + F > w - 1:
                    m = min(m, big)
                if z2[y, x] - m > jump:
                    z2[y, x] = m
    for v in range(b0, b1 + 1):
        for u in range(a0, a1 + 1):
            zf[v, u] = z2[v - h0, u - g0]
    if not edges:
        for v in range(b0, b1 + 1):
            for u in range(a0, a1 + 1):
                edge[v, u] = False
        return
    # 3x3 erosion / dilation (as the erosion of -z2) over the box; the ring outside the image
    # is +inf for both (never the minimum), FLT_MAX enters for pixels on the image border
    for y in range(n_r):
        for x in range(n_c):
            if h0 + y < 0 or h0 + y > h - 1 or g0 + x < 0 or g0 + x > w - 1:
                z2[y, x] = inf
    lo = _min_filter(z2, 1, n_r - 2, n_c - 2)
    for y in range(n_r):
        for x in range(n_c):
            if not (h0 + y < 0 or h0 + y > h - 1 or g0 + x < 0 or g0 + x > w - 1):
                z2[y, x] = -z2[y, x]
    hi = _min_filter(z2, 1, n_r - 2, n_c - 2)                    # -max
    for v in range(b0, b1 + 1):
        for u in range(a0, a1 + 1):
            mn_ = lo[v - b0, u - a0]
            mx_ = -hi[v - b0, u - a0]
            if v == 0 or v == h - 1 or u == 0 or u == w - 1:
                mn_ = min(mn_, big)
                mx_ = max(mx_, -big)
            edge[v, u] = mx_ - mn_ > jump


def apply(z_true: np.ndarray, f_px: float, unit_m: float, bias_m: float, cfg: DepthNoiseConfig,
          rng: np.random.Generator) -> np.ndarray:
    """Perfect depth (H,W float, metres, inf/0 = nothing) -> D435-like uint16 depth units."""
    zf, edge = fatten_and_edges(prepare(z_true), cfg)
    return finish(zf, edge, f_px, unit_m, bias_m, cfg, rng)


def decode(depth_u16: np.ndarray, unit_m: float) -> np.ndarray:
    """uint16 depth units -> metres, NaN where invalid."""
    d = depth_u16.astype(np.float32) * np.float32(unit_m)
    d[depth_u16 == 0] = np.nan
    return d
