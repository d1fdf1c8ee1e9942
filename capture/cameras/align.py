"""Depth-to-colour alignment that gives what librealsense's `rs.align(rs.stream.color)` gives
for z16 depth, bit for bit, as a numba kernel that runs without Python's GIL.

Why: rs.align holds the GIL for its whole run (1-2 ms a frame), so on the capture daemon's
reader thread it stalls every other Python thread meanwhile. This kernel releases it.

What librealsense computes (the x86 build of pyrealsense2 runs its SSE aligner; the figures
below were checked against the installed wheel, 2.59, by tests/capture/test_align.py):

- per depth pixel (x, y) a corner point (x - 0.5, y - 0.5) is deprojected once, at build
  time, into float32 maps  mx = (x - 0.5 - ppx) / fx,  my = (y - 0.5 - ppy) / fy  (the depth
  model's coefficients are applied there only for inverse_brown_conrady; brown_conrady and
  none deproject without distortion);
- per frame and pixel, all in float32 and in this order: z = depth * scale; px = z*mx,
  py = z*my; the point is rotated (column-major R) as r0*px + (r3*py + (r6*z + t0)) (and the
  same for y, z); u = X/Z, v = Y/Z; the colour model's distortion is applied only for
  modified_brown_conrady (the others project without distortion); then u*fx + ppx + 0.5 and
  v*fy + ppy + 0.5 are truncated toward zero to int32 (a value out of int32 range or NaN gives
  INT32_MIN, as the SSE conversion does);
- a second corner (x + 0.5, y + 0.5) is mapped the same way only when the depth stream has
  fewer pixels per degree than the colour one in x or y (rs2_fov, float32 atan2) or the pair is
  one of two "special" resolutions (depth 640x240 -> 320x180, 640x480 -> 640x360); otherwise a
  depth pixel lands on the one colour pixel of its top-left corner (so two equal 640x480
  cameras with an identity extrinsic do not give the identity: rounding moves a few per cent of
  the pixels one to the left or up);
- every colour pixel in the rectangle [corner 1, corner 2] (inside the image) takes the depth,
  the nearest (smallest non-zero) depth winning where rectangles overlap; zero depth writes
  nothing.

Pairs outside what was checked bit for bit (other distortion models, a depth image whose
pixel count is not a multiple of 8, a pixels-per-degree comparison too close to call in float32)
are refused: `DepthAligner.create` returns None and `unsupported_reason` says why, so the
driver keeps rs.align for them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numba as nb
import numpy as np

from tdcr.camera import Intrinsics

F32 = np.float32
_HALF = np.float32(0.5)
_ONE = np.float32(1.0)
_TWO = np.float32(2.0)
_ZERO = np.float32(0.0)
_I32_LO = np.float32(-2147483648.0)      # exactly representable; 2**31 is the first float out of range
_I32_HI = np.float32(2147483648.0)
_I32_MIN = np.int32(-2147483648)

DEPTH_MODELS = ("none", "brown_conrady", "inverse_brown_conrady")
COLOR_MODELS = ("none", "brown_conrady", "inverse_brown_conrady", "modified_brown_conrady")
# depth (w, h) -> colour (w, h) pairs that librealsense always maps with both corners
SPECIAL_RESOLUTIONS = {((640, 240), (320, 180)), ((640, 480), (640, 360))}
FOV_TIE = 1e-5          # relative pixels-per-degree gap below which float32 atan2 could decide either way


# ---------------------------------------------------------------- kernels

@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _to_i32(a: np.float32) -> np.int32:
    """cvttps2dq: truncate toward zero; NaN or out of int32 range -> INT32_MIN (branch-free,
    so the corner loops vectorise)."""
    ok = (a >= _I32_LO) & (a < _I32_HI)
    t = np.int32(a if ok else _ZERO)
    return t if ok else _I32_MIN


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _nearest(o: np.uint16, dm: np.int64) -> np.uint16:
    """The nearest of an output pixel o (0: none yet) and a depth dm + 1 >= 1, branch-free:
    o - 1 wraps 0 to 65535, so min(o - 1, d - 1) + 1 is d where o is 0."""
    return np.uint16(min((np.int64(o) + 65535) & 65535, dm) + 1)


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _colour_plane(z: np.float32, mx: np.float32, my: np.float32, rot: np.ndarray,
                  tr: np.ndarray) -> tuple[np.float32, np.float32]:
    """A depth pixel's corner at depth z, in the colour camera's normalised image plane."""
    px = z * mx
    py = z * my
    X = rot[0] * px + (rot[3] * py + (rot[6] * z + tr[0]))
    Y = rot[1] * px + (rot[4] * py + (rot[7] * z + tr[1]))
    Z = rot[2] * px + (rot[5] * py + (rot[8] * z + tr[2]))
    return X / Z, Y / Z


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _corners_row(drow: np.ndarray, mxr: np.ndarray, myr: np.ndarray, uo: np.ndarray, vo: np.ndarray,
                 scale: np.float32, rot: np.ndarray, tr: np.ndarray, cf: np.ndarray,
                 fx: np.float32, fy: np.float32, ppx: np.float32, ppy: np.float32, mbc: bool) -> None:
    """One depth row's corner (mxr, myr) on the colour image, rounded as librealsense does;
    computed for every pixel (a zero depth's value is never used). Two loops, so that the
    undistorted one has no branch in it and vectorises."""
    k0, k1, k2, k3, k4 = cf[0], cf[1], cf[2], cf[3], cf[4]
    n = drow.shape[0]
    if mbc:
        for i in range(n):
            u, v = _colour_plane(np.float32(drow[i]) * scale, mxr[i], myr[i], rot, tr)
            q2 = u * u + v * v
            q3 = k1 * (q2 * q2) + k4 * (q2 * (q2 * q2))
            f = _ONE + (k0 * q2 + q3)
            xf = u * f
            yf = v * f
            xy = xf * yf
            q4 = k3 * (q2 + _TWO * (xf * xf))
            q5 = k2 * (q2 + _TWO * (yf * yf))
            u = xf + (_TWO * (k2 * xy) + q4)
            v = yf + (_TWO * (k3 * xy) + q5)
            uo[i] = _to_i32((u * fx + ppx) + _HALF)
            vo[i] = _to_i32((v * fy + ppy) + _HALF)
    else:
        for i in range(n):
            u, v = _colour_plane(np.float32(drow[i]) * scale, mxr[i], myr[i], rot, tr)
            uo[i] = _to_i32((u * fx + ppx) + _HALF)
            vo[i] = _to_i32((v * fy + ppy) + _HALF)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _align_kernel(depth: np.ndarray, out: np.ndarray, scale: np.float32,
                  mx0: np.ndarray, my0: np.ndarray, mx1: np.ndarray, my1: np.ndarray,
                  rot: np.ndarray, tr: np.ndarray, cf: np.ndarray,
                  fx: np.float32, fy: np.float32, ppx: np.float32, ppy: np.float32,
                  mbc: bool, both: bool) -> None:
    hd, wd = depth.shape
    hc, wc = out.shape
    out[:, :] = 0
    u0 = np.empty(wd, dtype=np.int32)
    v0 = np.empty(wd, dtype=np.int32)
    u1 = np.empty(wd, dtype=np.int32)
    v1 = np.empty(wd, dtype=np.int32)
    for y in range(hd):
        drow = depth[y]
        _corners_row(drow, mx0[y], my0[y], u0, v0, scale, rot, tr, cf, fx, fy, ppx, ppy, mbc)
        if both:
            _corners_row(drow, mx1[y], my1[y], u1, v1, scale, rot, tr, cf, fx, fy, ppx, ppy, mbc)
            for x in range(wd):
                d = drow[x]
                if d == 0:
                    continue
                # the rectangle [u0, u1] x [v0, v1] clipped to the image (int64: no wrap)
                a = max(np.int64(u0[x]), 0)
                b = max(np.int64(v0[x]), 0)
                c = min(np.int64(u1[x]), wc - 1)
                e = min(np.int64(v1[x]), hc - 1)
                dm = np.int64(d) - 1
                for yy in range(b, e + 1):
                    for xx in range(a, c + 1):
                        out[yy, xx] = _nearest(out[yy, xx], dm)
        else:
            for x in range(wd):
                d = drow[x]
                uu = u0[x]
                vv = v0[x]
                if d != 0 and uu >= 0 and vv >= 0 and uu < wc and vv < hc:
                    out[vv, uu] = _nearest(out[vv, uu], np.int64(d) - 1)


# ---------------------------------------------------------------- set-up (numpy, float32)

def _deprojection_map(intr: Intrinsics, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """The depth corner maps librealsense precomputes, float32 and in its operation order."""
    w, h = intr.width, intr.height
    px = np.arange(w, dtype=F32) + F32(offset)
    py = np.arange(h, dtype=F32) + F32(offset)
    x = np.broadcast_to((px - F32(intr.cx)) / F32(intr.fx), (h, w))
    y = np.broadcast_to(((py - F32(intr.cy)) / F32(intr.fy))[:, None], (h, w))
    if intr.model == "inverse_brown_conrady":
        c = [F32(v) for v in intr.coeffs]
        r2 = x * x + y * y
        f = _ONE + c[0] * r2 + c[1] * r2 * r2 + c[4] * r2 * r2 * r2
        ux = x * f + _TWO * c[2] * x * y + c[3] * (r2 + _TWO * x * x)
        uy = y * f + _TWO * c[3] * x * y + c[2] * (r2 + _TWO * y * y)
        x, y = ux, uy
    return np.ascontiguousarray(x, dtype=F32), np.ascontiguousarray(y, dtype=F32)


def _pixels_per_degree(intr: Intrinsics, dtype: type) -> tuple[float, float]:
    """rs2_fov, then width / fov and height / fov, in `dtype` (float32 as librealsense does)."""
    t = dtype
    half = t(0.5)
    fov_x = (np.arctan2(t(intr.cx) + half, t(intr.fx))
             + np.arctan2(t(intr.width) - (t(intr.cx) + half), t(intr.fx))) * t(57.2957795)
    fov_y = (np.arctan2(t(intr.cy) + half, t(intr.fy))
             + np.arctan2(t(intr.height) - (t(intr.cy) + half), t(intr.fy))) * t(57.2957795)
    return t(t(intr.width) / t(fov_x)), t(t(intr.height) / t(fov_y))


def _uses_both_corners(depth: Intrinsics, color: Intrinsics) -> bool | None:
    """Whether librealsense maps both corners of each depth pixel; None: too close to call."""
    if ((depth.width, depth.height), (color.width, color.height)) in SPECIAL_RESOLUTIONS:
        return True
    d32, c32 = _pixels_per_degree(depth, F32), _pixels_per_degree(color, F32)
    d64, c64 = _pixels_per_degree(depth, np.float64), _pixels_per_degree(color, np.float64)
    less = False
    for axis in (0, 1):
        same = (depth.width, depth.cx, depth.fx) if axis == 0 else (depth.height, depth.cy, depth.fy)
        same_c = (color.width, color.cx, color.fx) if axis == 0 else (color.height, color.cy, color.fy)
        if tuple(F32(v) for v in same) == tuple(F32(v) for v in same_c):
            continue                       # the same float32 inputs: equal, whatever atan2f rounds to
        if abs(d64[axis] - c64[axis]) <= FOV_TIE * abs(c64[axis]):
            return None
        less = less or bool(d32[axis] < c32[axis])
    return less


def unsupported_reason(depth: Intrinsics, color: Intrinsics, rotation: Sequence[float],
                       translation: Sequence[float], depth_scale: float) -> str | None:
    """Why DepthAligner would not match rs.align for this pair (None: it does)."""
    if depth.model not in DEPTH_MODELS:
        return f"depth distortion model {depth.model!r} (supported: {', '.join(DEPTH_MODELS)})"
    if color.model not in COLOR_MODELS:
        return f"colour distortion model {color.model!r} (supported: {', '.join(COLOR_MODELS)})"
    for name, i in (("depth", depth), ("colour", color)):
        if len(i.coeffs) != 5:
            return f"{name} intrinsics have {len(i.coeffs)} distortion coefficients, not 5"
        if i.width <= 0 or i.height <= 0:
            return f"{name} size {i.width}x{i.height}"
        vals = (i.fx, i.fy, i.cx, i.cy, *i.coeffs)
        if not all(math.isfinite(v) for v in vals) or i.fx == 0 or i.fy == 0:
            return f"{name} intrinsics not finite or a zero focal length"
    if (depth.width * depth.height) % 8:
        return f"depth {depth.width}x{depth.height}: pixel count not a multiple of 8 (librealsense reads 8 at a time)"
    if len(rotation) != 9 or len(translation) != 3 or not all(math.isfinite(v) for v in (*rotation, *translation)):
        return "extrinsics need 9 finite rotation and 3 finite translation values"
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        return f"depth scale {depth_scale}"
    if _uses_both_corners(depth, color) is None:
        return "depth and colour pixels per degree too close to tell in float32 which rule librealsense takes"
    return None


_warmed = False


def warm() -> None:
    """Compile the kernels (or load them from numba's cache: ~0.3 s, a cold compile ~1 s) on a
    tiny image, so that the first frame a stream aligns does not wait for it."""
    global _warmed
    if _warmed:
        return
    tiny = Intrinsics(8, 2, 4.0, 4.0, 4.0, 1.0)
    DepthAligner(tiny, tiny, (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0), (0.0, 0.0, 0.0), 1e-3).align(
        np.ones((2, 8), dtype=np.uint16))
    _warmed = True


@dataclass(frozen=True)
class DepthAligner:
    """rs.align(rs.stream.color) for z16 depth of one stream pair, without the GIL.

    Build once per stream from the depth and colour intrinsics, the depth-to-colour extrinsics
    (rotation: 9 floats, column-major as librealsense gives them; translation: 3, metres) and
    the depth scale (metres per unit); `align(depth)` returns the depth on the colour grid.
    The constructor raises ValueError for a pair it does not reproduce; `create` returns None."""

    depth: Intrinsics
    color: Intrinsics
    rotation: tuple[float, ...]
    translation: tuple[float, ...]
    depth_scale: float
    both_corners: bool = field(init=False)
    _maps: tuple = field(init=False, repr=False, compare=False)
    _args: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation", tuple(float(r) for r in self.rotation))
        object.__setattr__(self, "translation", tuple(float(t) for t in self.translation))
        object.__setattr__(self, "depth_scale", float(self.depth_scale))
        why = unsupported_reason(self.depth, self.color, self.rotation, self.translation, self.depth_scale)
        if why is not None:
            raise ValueError(f"DepthAligner does not reproduce rs.align here: {why}")
        both = bool(_uses_both_corners(self.depth, self.color))
        object.__setattr__(self, "both_corners", both)
        mx0, my0 = _deprojection_map(self.depth, -0.5)
        mx1, my1 = _deprojection_map(self.depth, 0.5) if both else (mx0, my0)
        object.__setattr__(self, "_maps", (mx0, my0, mx1, my1))
        c = self.color
        object.__setattr__(self, "_args", (
            np.array(self.rotation, dtype=F32), np.array(self.translation, dtype=F32),
            np.array(c.coeffs, dtype=F32), F32(c.fx), F32(c.fy), F32(c.cx), F32(c.cy),
            c.model == "modified_brown_conrady", both))

    @classmethod
    def create(cls, depth: Intrinsics, color: Intrinsics, rotation: Sequence[float],
               translation: Sequence[float], depth_scale: float) -> "DepthAligner | None":
        """The aligner, or None where it would not match rs.align (see unsupported_reason)."""
        if unsupported_reason(depth, color, rotation, translation, depth_scale) is not None:
            return None
        return cls(depth, color, tuple(rotation), tuple(translation), depth_scale)

    @property
    def scale32(self) -> np.float32:
        return F32(self.depth_scale)

    def for_units(self, units: float) -> "DepthAligner | None":
        """This aligner for depth in `units` (itself where the float32 unit is the same), None
        where it would not match rs.align. rs.align's x86 build keeps the unit of the first frame
        it aligns for the rest of the stream: the callers build for that frame's unit."""
        if F32(units) == self.scale32:
            return self
        return DepthAligner.create(self.depth, self.color, self.rotation, self.translation, units)

    def align(self, depth: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Depth (Hd x Wd uint16) on the colour grid (Hc x Wc uint16, 0 = no depth)."""
        d = self.depth
        if depth.shape != (d.height, d.width) or depth.dtype != np.uint16:
            raise ValueError(f"depth must be uint16 {d.height}x{d.width}, got {depth.dtype} {depth.shape}")
        c = self.color
        if out is None:
            out = np.empty((c.height, c.width), dtype=np.uint16)
        elif out.shape != (c.height, c.width) or out.dtype != np.uint16:
            raise ValueError(f"out must be uint16 {c.height}x{c.width}, got {out.dtype} {out.shape}")
        mx0, my0, mx1, my1 = self._maps
        _align_kernel(depth, out, self.scale32, mx0, my0, mx1, my1, *self._args)
        return out
