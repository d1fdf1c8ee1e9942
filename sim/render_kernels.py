"""Compiled kernels of the renderer (sim.render calls them), and the frame kernel's arguments.

`frame_kernel` draws and senses one frame in one call; its arguments are grouped in the named
tuples below (numba takes them as typed tuples: each field keeps its own type). Primitive rows
use sim.raycast's column layout (`C_*`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba as nb
import numpy as np

from sim import depth_noise, raycast
from sim.raycast import BOX, C_A, C_B, C_FLAGS, C_LABEL, C_R, C_TYPE, F_DEPTH, F_THIN


class KCamera(NamedTuple):
    fx: float
    fy: float
    cx: float
    cy: float
    reach_px: float          # how far a solid's image can reach past its projected box


class KShading(NamedTuple):
    xn: Any                  # (H, W) float64: the pixels' normalised ray coordinates
    yn: Any
    lights: Any              # (L, 4): direction and intensity
    ambient: float
    vig: Any                 # (H, W) vignetting


class KImages(NamedTuple):   # colour, colour z, depth z, primitive id (the reused buffers / static layer)
    rgb: Any
    z: Any
    zdep: Any
    pid: Any


class KRaster(NamedTuple):
    restore: Any             # (4,) bool: which of the reused buffers are restored from static
    rbox: Any                # (4,) int64: the box to restore (drawn last frame)
    ss_hi: int               # supersampling of markers' / edges' boundary pixels
    ss_lo: int
    reach: Any
    stats: Any               # (P, 5) per-primitive counters


class KColorNoise(NamedTuple):
    on: bool
    tile: Any                # int8 noise tile
    oy: int                  # this frame's offset into it
    ox: int


class KDepthWork(NamedTuple):
    zf: Any                  # fattened depth and edges, worked on in place
    edge: Any
    zf0: Any                 # ... of the static layer
    edge0: Any
    zbox: Any                # (4,): where zf / edge differ from static now
    reuse_rows: Any          # without draw: the changed boxes of an earlier call


class KDepthModel(NamedTuple):   # depth_noise.DepthNoiseConfig, resolved for this camera
    fat_px: int
    jump: Any                # float32 edge jump, m
    fat: bool
    edges: bool
    margin: int
    fB: float                # focal length x baseline
    subpixel: float
    dropout: float
    shadow: bool
    left: bool
    bias: float
    zmin: float
    zmax: float
    unit: float


class KDepthDraw(NamedTuple):    # the random draws of depth_noise.finish, in its order
    bank: Any
    offs: Any
    signs: Any
    seed: Any                # uint64


@nb.njit(cache=True, nogil=True, error_model="numpy")
def add_noise(color, tile, oy, ox):
    """clip(color + tile[oy:oy + h, ox:ox + w], 0, 255) as a new image: the colour sensor noise in
    one int16 pass (two saturating OpenCV passes over a positive and a negative tile, before,
    gave the same bytes: only one of the two was non-zero per value, at 2-3x the time)."""
    h, w, c = color.shape
    n = w * c
    out = np.empty_like(color)
    src = color.reshape(h, n)
    dst = out.reshape(h, n)
    off = ox * c
    for v in range(h):
        noise_row(src[v], tile[v + oy].reshape(-1)[off:off + n], dst[v])
    return out


@nb.njit(cache=True, nogil=True, error_model="numpy")
def noise_row(src, noise, dst):
    lo, hi = np.int16(0), np.int16(255)
    for i in range(src.shape[0]):
        x = np.int16(np.int16(src[i]) + np.int16(noise[i]))
        dst[i] = np.uint8(min(max(x, lo), hi))


@nb.njit(cache=True, nogil=True)
def frame_boxes(prims, bbox, w, h):
    """(per-label boxes (L, 4) of the non-empty solids the depth camera sees, in label order;
    the union of every non-empty box grown by 1 px and clipped, (1, 1, 0, 0) for none; False
    where a label is not an integer in 0..255)."""
    lo = np.full((256, 2), np.iinfo(np.int64).max)
    hi = np.full((256, 2), -1)
    seen = np.zeros(256, np.bool_)
    ring = np.array([w, h, -1, -1])
    for k in range(prims.shape[0]):
        if bbox[k, 2] < bbox[k, 0] or bbox[k, 3] < bbox[k, 1]:
            continue
        ring[0] = min(ring[0], max(bbox[k, 0] - 1, 0))
        ring[1] = min(ring[1], max(bbox[k, 1] - 1, 0))
        ring[2] = max(ring[2], min(bbox[k, 2] + 1, w - 1))
        ring[3] = max(ring[3], min(bbox[k, 3] + 1, h - 1))
        if (np.int64(prims[k, C_FLAGS]) & F_DEPTH) == 0:
            continue
        lab = np.int64(prims[k, C_LABEL])               # labels are uint8 values (Frame.prim_labels)
        if not (0 <= lab <= 255 and prims[k, C_LABEL] == lab):
            return np.empty((0, 4), np.int64), ring, False
        seen[lab] = True
        lo[lab, 0] = min(lo[lab, 0], bbox[k, 0])
        lo[lab, 1] = min(lo[lab, 1], bbox[k, 1])
        hi[lab, 0] = max(hi[lab, 0], bbox[k, 2])
        hi[lab, 1] = max(hi[lab, 1], bbox[k, 3])
    out = np.empty((seen.sum(), 4), np.int64)
    j = 0
    for lab in range(256):
        if seen[lab]:
            out[j, 0], out[j, 1], out[j, 2], out[j, 3] = lo[lab, 0], lo[lab, 1], hi[lab, 0], hi[lab, 1]
            j += 1
    if ring[2] < 0:
        ring[0], ring[1], ring[2], ring[3] = 1, 1, 0, 0
    return out, ring, True


# keeps the interpreter lock: a call is a few microseconds, and a release lets any thread that
# waits for the lock take it, which can cost the frame a switch interval (5 ms) to get it back
@nb.njit(cache=True)
def mark_thin_rows(prims, fx):
    """Flag the solids whose image is under ~1.2 px in radius (F_THIN): their whole footprint is
    supersampled. Boxes are never thin."""
    for k in range(prims.shape[0]):
        box = prims[k, C_TYPE] == BOX
        za, zb = prims[k, C_A + 2], prims[k, C_B + 2]
        zmin = za if box else min(za, zb)
        px = fx * prims[k, C_R] / max(zmin, 1e-3)
        flags = np.int64(prims[k, C_FLAGS])
        if px < 1.2 and not box:
            flags |= F_THIN
        prims[k, C_FLAGS] = flags


@nb.njit(cache=True, nogil=True)
def merge_boxes(boxes, gap):
    """(n, 4) int64 inclusive boxes, those less than `gap` px apart merged into their bounding
    box: repeatedly the first pair found (i < j), j taken out, until none merges."""
    out = boxes.copy()
    m = out.shape[0]
    merged = True
    while merged and m > 1:
        merged = False
        for i in range(m):
            for j in range(i + 1, m):
                if (out[i, 0] - gap <= out[j, 2] and out[j, 0] - gap <= out[i, 2]
                        and out[i, 1] - gap <= out[j, 3] and out[j, 1] - gap <= out[i, 3]):
                    out[i, 0] = min(out[i, 0], out[j, 0])
                    out[i, 1] = min(out[i, 1], out[j, 1])
                    out[i, 2] = max(out[i, 2], out[j, 2])
                    out[i, 3] = max(out[i, 3], out[j, 3])
                    for r in range(j, m - 1):
                        out[r] = out[r + 1]
                    m -= 1
                    merged = True
                    break
            if merged:
                break
    return out[:m].copy()


@nb.njit(cache=True, nogil=True)
def restore_box(dst, src, box):
    """dst[box] = src[box] (box (4,) inclusive u0, v0, u1, v1; u1 < u0: nothing), 2-d and 3-d images."""
    u0, v0, u1, v1 = box[0], box[1], box[2], box[3]
    if u1 < u0 or v1 < v0:
        return
    dst[v0:v1 + 1, u0:u1 + 1] = src[v0:v1 + 1, u0:u1 + 1]


@nb.njit(cache=True, nogil=True)
def frame_kernel(draw, prims, cam, shade, work, static, raster, cnoise, dwork, dmodel, ddraw, scan):
    """One frame in one compiled call (one release of the interpreter lock instead of ~8): with
    draw, what `Renderer.render` does for a board-free scene (restore the reused buffers, boxes
    and spans, ray casting, the frame's dirty boxes), then what `Renderer.sensor` does for it
    (colour noise, the depth model's dirty boxes, `depth_noise.finish`), each by the very kernels
    those call, in the same order; without draw only the sensor part, on the changed boxes
    dwork.reuse_rows of an earlier call (a frame at rest). The arguments are the named tuples
    above (scan: depth_noise's static scan tuple). Returns (status, per-label boxes, ring,
    dirty boxes, depth-changed boxes, noisy colour, depth); status 1: some solid needs
    `Renderer.bboxes` (nothing done), 2: a label is not in 0..255 (drawn, no sensor)."""
    fx, fy, cx, cy, reach_px = cam
    xn, yn, lights, ambient, vig = shade
    rgb, zcol, zdep, pid = work
    s_rgb, s_z, s_zdep, s_pid = static
    restore, rbox, ss_hi, ss_lo, reach, stats = raster
    noisy_color, tile, oy, ox = cnoise
    zf, edge, zf0, edge0, zbox, reuse_rows = dwork
    fat_px, jump, fat, edges, margin, fB, subpixel, dropout, shadow, left, bias, zmin, zmax, unit = dmodel
    bank, offs, signs, seed = ddraw
    s_hidden, s_prev, hptr, hcol, eptr, ecol, s_disp = scan
    h, w = zcol.shape
    none4 = np.empty((0, 4), np.int64)
    ring = np.array([1, 1, 0, 0])
    c_out = np.empty((0, 0, 3), np.uint8)
    d_out = np.empty((0, 0), np.uint16)
    per_label = none4
    dirty = none4
    if draw:
        sp, bb, ok = raycast.stadium_boxes(prims, fx, fy, cx, cy, 1.0, reach_px, w, h)
        if not ok.all():
            return 1, none4, ring, none4, none4, c_out, d_out
        if restore[0]:
            restore_box(rgb, s_rgb, rbox)
        if restore[1]:
            restore_box(zcol, s_z, rbox)
        if restore[2]:
            restore_box(zdep, s_zdep, rbox)
        if restore[3]:
            restore_box(pid, s_pid, rbox)
        raycast.render_prims(prims, bb, xn, yn, lights, ambient, vig, rgb, zcol, zdep, pid, s_rgb, s_z,
                             ss_hi, ss_lo, stats, reach, sp)
        per_label, ring, lab_ok = frame_boxes(prims, bb, w, h)
        if not lab_ok:
            return 2, none4, ring, none4, none4, c_out, d_out
        dirty = merge_boxes(per_label, 8)
    if noisy_color:
        c_out = add_noise(rgb, tile, oy, ox)
    if draw:
        restore_box(zf, zf0, zbox)
        restore_box(edge, edge0, zbox)
        changed = np.empty((dirty.shape[0], 4), np.int64)
        n = 0
        for i in range(dirty.shape[0]):
            # depth_noise.update_region
            a0 = max(dirty[i, 0] - margin, 0)
            b0 = max(dirty[i, 1] - margin, 0)
            a1 = min(dirty[i, 2] + margin, w - 1)
            b1 = min(dirty[i, 3] + margin, h - 1)
            if a1 < a0 or b1 < b0:
                continue
            depth_noise._fatten_edges_box(zdep, zf, edge, a0, b0, a1, b1, fat_px, jump, fat, edges)
            changed[n, 0], changed[n, 1], changed[n, 2], changed[n, 3] = a0, b0, a1, b1
            n += 1
        changed = changed[:n].copy()
    else:
        changed = reuse_rows
    rows = depth_noise._changed_rows(h, changed)
    d_out = depth_noise._finish(zf, edge, bank, offs, signs, seed, fB, subpixel, dropout, shadow, left, bias,
                                zmin, zmax, unit, s_hidden, s_prev, rows, hptr, hcol, eptr, ecol, s_disp)
    return 0, per_label, ring, dirty, changed, c_out, d_out
