"""Z-buffered RGB-D rendering of the simulated rig, as the D435 colour camera sees it.

Two layers: a static one (backdrop, breadboard table, base mount, pulley), rendered once per
renderer with full boundary supersampling, and the per-frame solids (backbone, disks, tendons,
markers, wire, mass) ray cast over their small bounding boxes on top of it (`sim.raycast`).
Planar textured boards (a ChArUco target for calibration) go between the two, per frame.
Colour noise and the D435 depth model (`sim.depth_noise`) are applied last, from a caller's
generator, so a seeded world is reproducible. `Renderer.render_and_sense` does both for a frame
in one compiled call (`render_kernels.frame_kernel`): what `SimWorld.observe` uses, bit for bit `render` then
`sensor`, releasing the interpreter lock once a frame instead of once per kernel.

Colours are shaded in linear RGB and written as sRGB; albedos below are linear.
"""

from __future__ import annotations

import itertools
import sys
import threading
from dataclasses import dataclass, field

import cv2
import numpy as np

from sim import depth_noise, raycast
from sim import render_kernels as RK
from sim.camera import SimCamera
from tdcr.transforms import transform

# object labels of the label image (`Frame.labels()`)
LABEL_NONE, LABEL_WALL, LABEL_TABLE, LABEL_MOUNT = 0, 1, 2, 3
LABEL_BACKBONE, LABEL_DISK, LABEL_TENDON, LABEL_WIRE = 4, 5, 6, 7
LABEL_PULLEY, LABEL_MASS, LABEL_BOARD = 8, 9, 10
LABEL_MARKER0 = 16                     # marker k has label LABEL_MARKER0 + k
LABEL_NAMES = {LABEL_NONE: "none", LABEL_WALL: "wall", LABEL_TABLE: "table", LABEL_MOUNT: "mount",
               LABEL_BACKBONE: "backbone", LABEL_DISK: "disk", LABEL_TENDON: "tendon",
               LABEL_WIRE: "wire", LABEL_PULLEY: "pulley", LABEL_MASS: "mass", LABEL_BOARD: "board"}


class RenderError(ValueError):
    """Bad render input or option; the message names the field."""


@dataclass
class RenderOptions:
    ss_marker: int = 4              # boundary supersampling (per axis) next to markers
    ss_edge: int = 2                # ... elsewhere
    ambient: float = 0.28
    # direction towards each light in the world frame, and its intensity
    lights: tuple[tuple[float, float, float, float], ...] = (
        (-0.35, -0.55, 0.76, 0.72),   # key light: front-left, above
        (0.70, -0.45, 0.25, 0.28),    # fill light: right
    )
    vignetting: float = 0.22        # relative darkening at the image corners
    background: bool = True         # backdrop and table (off: nothing behind the rig, depth 0)
    color_noise: bool = True
    depth_noise: bool = True
    wall_y_m: float = -0.25         # backdrop plane y = wall_y in the world (behind the robot)
    table_z_m: float = -0.066       # table top z in the world

    def __post_init__(self) -> None:
        for name in ("ss_marker", "ss_edge"):
            v = getattr(self, name)
            if int(v) != v or not 1 <= v <= 8:
                raise RenderError(f"render.{name} must be an integer in 1..8, got {v}")
        if not 0 <= self.vignetting < 1:
            raise RenderError(f"render.vignetting must be in [0, 1), got {self.vignetting}")


@dataclass(eq=False)          # numpy fields: compare by identity
class Board:
    """A planar textured target. Board frame: origin at the texture's top-left corner, x along
    texture columns, y along rows, z into the board (its printed face looks along -z)."""

    texture: np.ndarray                 # (h, w, 3) uint8 RGB (grey (h, w) accepted)
    size_m: tuple[float, float]         # metric (width, height) of the whole texture
    world_T_board: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        tex = np.asarray(self.texture)
        if tex.ndim == 2:
            tex = np.repeat(tex[:, :, None], 3, axis=2)
        if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
            raise RenderError(f"board.texture must be HxWx3 uint8, got {tex.shape} {tex.dtype}")
        self.texture = np.ascontiguousarray(tex)
        if len(self.size_m) != 2 or min(self.size_m) <= 0:
            raise RenderError(f"board.size_m must be two positive lengths, got {self.size_m}")
        self.world_T_board = np.asarray(self.world_T_board, float).reshape(4, 4)


@dataclass(eq=False)          # numpy fields: compare by identity
class Frame:
    """One noiseless render: colour (sRGB), true depth and what the solver knows about it."""

    color: np.ndarray            # (H, W, 3) uint8, before sensor noise
    depth_m: np.ndarray          # (H, W) float32 true depth seen by the depth camera, inf = none
    pid: np.ndarray              # (H, W) int32 winning dynamic primitive (< 0: static/board)
    prim_labels: np.ndarray      # (P,) label of each dynamic primitive
    stats: np.ndarray            # (P, 5) visible px, sum u, sum v, unoccluded px, -
    base_labels: np.ndarray      # (H, W) uint8 labels of the static + board layer
    # boxes (u0, v0, u1, v1), inclusive, outside which depth_m is the renderer's static layer
    # (None: unknown; empty: nothing changed)
    dirty: tuple[tuple[int, int, int, int], ...] | None = None
    # which render drew these buffers: frames with the same number hold the same pixels (an
    # unchanged scene hands out the last frame's buffers again), so the sensor may reuse its work
    render_id: int | None = field(default=None, repr=False)

    def labels(self) -> np.ndarray:
        """(H, W) uint8 object label of every pixel centre (LABEL_*)."""
        out = self.base_labels.copy()
        m = self.pid >= 0
        out[m] = self.prim_labels[self.pid[m]]
        return out

    def object_stats(self, label: int) -> tuple[float, np.ndarray, float]:
        """(visible area px, visible centroid (u, v) or NaN, unoccluded area px) of one object."""
        sel = self.prim_labels == label
        area = float(self.stats[sel, 0].sum())
        full = float(self.stats[sel, 3].sum())
        if area <= 0:
            return 0.0, np.full(2, np.nan), full
        c = np.array([self.stats[sel, 1].sum(), self.stats[sel, 2].sum()]) / area
        return area, c, full


# --- static scene: backdrop and table -----------------------------------------------------------
def _srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x, np.float32) / 255.0) ** 2.2


def _linear_to_srgb_u8(x: np.ndarray) -> np.ndarray:
    return (np.clip(x, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)


def _blur_wrap(a: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a periodic tile (OpenCV has no wrapping border for filters)."""
    n, m = a.shape[:2]
    big = cv2.GaussianBlur(np.tile(a, (3, 3)), (0, 0), sigma)
    return big[n:2 * n, m:2 * m]


def _fabric_tile(rng: np.random.Generator, n: int = 512) -> np.ndarray:
    """Dark grey-blue backdrop cloth: weave, mottling and a few folds. Linear RGB (n, n, 3)."""
    y, x = np.mgrid[0:n, 0:n].astype(np.float32)
    weave = 0.5 + 0.25 * (np.sin(x * 2.2) * np.sin(y * 2.2))
    mott = _blur_wrap(rng.standard_normal((n, n)).astype(np.float32), 18)
    mott /= mott.std() + 1e-9
    grain = _blur_wrap(rng.standard_normal((n, n)).astype(np.float32), 1.2)
    grain /= grain.std() + 1e-9
    folds = 0.5 + 0.5 * np.sin(x * (2 * np.pi * 3 / n) + 1.5 * np.sin(y * (2 * np.pi / n)))
    lum = 0.050 * (1 + 0.10 * mott + 0.06 * grain + 0.08 * (weave - 0.5)) * (0.85 + 0.3 * folds)
    tint = np.array([0.85, 0.95, 1.15], np.float32)
    return np.clip(lum[..., None] * tint, 0, 1)


def _breadboard(xw: np.ndarray, yw: np.ndarray, footprint: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Black-anodised optical breadboard: M6 holes on a 25 mm grid. Linear RGB."""
    pitch, r_hole = 0.025, 0.0034
    dx = np.abs((xw + pitch / 2) % pitch - pitch / 2)
    dy = np.abs((yw + pitch / 2) % pitch - pitch / 2)
    d = np.hypot(dx, dy)
    hole = np.clip((r_hole - d) / np.maximum(footprint, 1e-5) + 0.5, 0, 1)
    scratch = 1 + 0.06 * cv2.GaussianBlur(rng.standard_normal(xw.shape).astype(np.float32), (0, 0), 1.5)
    lum = (0.035 * scratch) * (1 - hole) + 0.004 * hole
    return np.clip(lum[..., None] * np.array([1.0, 1.0, 1.04], np.float32), 0, 1)


def _merge_boxes(boxes, gap: int) -> tuple[tuple[int, int, int, int], ...]:
    """Inclusive pixel boxes, those less than `gap` px apart merged into their bounding box
    (`render_kernels.merge_boxes`, the frame kernel's merge, for boxes given as a sequence)."""
    arr = np.asarray([[int(x) for x in b] for b in boxes], dtype=np.int64).reshape(-1, 4)
    return tuple(map(tuple, RK.merge_boxes(arr, int(gap)).tolist()))


def _union(boxes) -> tuple[int, int, int, int] | None:
    """Bounding box of inclusive pixel boxes (u0, v0, u1, v1), None for none."""
    b = np.asarray(boxes, np.int64).reshape(-1, 4)
    if not len(b):
        return None
    return int(b[:, 0].min()), int(b[:, 1].min()), int(b[:, 2].max()), int(b[:, 3].max())


_RENDER_IDS = itertools.count(1)       # Frame.render_id: unique over all renderers of a process

_NO_TILE = np.zeros((1, 1, 3), np.int8)
_NO_RESTORE = np.zeros(4, np.bool_)
_EMPTY_BOX = np.array([1, 1, 0, 0], np.int64)
_NO_STATS = np.zeros((0, 5))


def _restore(dst: np.ndarray, src: np.ndarray, box) -> None:
    """dst = src on an inclusive box (one strided copy: cheaper than per-box or per-row ones)."""
    if box is not None:
        u0, v0, u1, v1 = box
        dst[v0:v1 + 1, u0:u1 + 1] = src[v0:v1 + 1, u0:u1 + 1]


class Renderer:
    """Renders rig primitives (world-frame rows of `sim.raycast`) for one fixed camera."""

    def __init__(self, camera: SimCamera, options: RenderOptions | None = None,
                 static_prims: np.ndarray | None = None, seed: int = 0) -> None:
        self.camera = camera
        self.options = options or RenderOptions()
        self.h, self.w = camera.height, camera.width
        self.cTw = camera.camera_T_world()
        xn, yn = camera.ray_grid()
        self.xn, self.yn = np.ascontiguousarray(xn), np.ascontiguousarray(yn)
        self.reach = raycast.pixel_reach(self.xn, self.yn)
        R = self.cTw[:3, :3]
        ls = np.array(self.options.lights, float).reshape(-1, 4)
        dirs = ls[:, :3] / np.linalg.norm(ls[:, :3], axis=1, keepdims=True)
        self.lights = np.ascontiguousarray(np.column_stack([dirs @ R.T, ls[:, 3] * camera.exposure]))
        self.ambient = float(self.options.ambient * camera.exposure)
        r2 = ((np.arange(self.w) - camera.cx) / (self.w / 2)) ** 2 + ((np.arange(self.h)[:, None] - camera.cy) / (self.w / 2)) ** 2
        self.vig = np.ascontiguousarray((1 - self.options.vignetting * np.clip(r2 / 1.6, 0, 1)).astype(np.float32))
        rng = np.random.default_rng([seed, 7])
        self._build_static(np.zeros((0, raycast.NCOL)) if static_prims is None else static_prims, rng)
        self._noise_tiles(rng)
        self._mips: dict[int, list[np.ndarray]] = {}
        # reused per-frame buffers (see `_frame_buffers`) and the boxes the last frame drew in;
        # the lock serialises the frames that share them
        self._lock = threading.RLock()
        self._work: tuple[np.ndarray, ...] | None = None
        self._drawn: tuple[int, int, int, int] | None = None    # the box the last frame drew in
        # the last board-free frame: (camera-frame prims, stats, dirty, render_id, supersampling),
        # so the same scene again (the rig at rest) is that frame's buffers again, not a new render
        self._last: tuple | None = None
        # (static zf, zf, edge, box of the last changes, render_id they were made for, changed boxes)
        self._zwork: tuple | None = None

    # --- static layer ---------------------------------------------------------------------------
    def _build_static(self, static_prims: np.ndarray, rng: np.random.Generator) -> None:
        h, w = self.h, self.w
        rgb_lin = np.zeros((h, w, 3), np.float32)
        z = np.full((h, w), np.inf, np.float32)
        labels = np.zeros((h, w), np.uint8)
        if self.options.background:
            wTc = self.camera.world_T_camera
            Rw, eye = wTc[:3, :3], wTc[:3, 3]
            d = np.stack([self.xn, self.yn, np.ones_like(self.xn)], -1) @ Rw.T   # world rays, z_cam = 1
            o = self.options
            with np.errstate(divide="ignore", invalid="ignore"):
                t_wall = (o.wall_y_m - eye[1]) / d[..., 1]
                t_tab = (o.table_z_m - eye[2]) / d[..., 2]
            hit_w = eye + t_wall[..., None] * d
            hit_t = eye + t_tab[..., None] * d
            ok_w = (t_wall > 0) & (hit_w[..., 2] >= o.table_z_m)
            ok_t = (t_tab > 0) & ((hit_t[..., 1] - o.wall_y_m) * (eye[1] - o.wall_y_m) >= 0)
            t_wall = np.where(ok_w, t_wall, np.inf)
            t_tab = np.where(ok_t, t_tab, np.inf)
            use_t = t_tab < t_wall
            tile = _fabric_tile(rng)
            n = tile.shape[0]
            scale = n / 0.30                               # one tile = 0.3 m of cloth
            mx = ((hit_w[..., 0] * scale) % n).astype(np.float32)
            my = ((-hit_w[..., 2] * scale) % n).astype(np.float32)
            wall = cv2.remap(tile, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            foot = np.abs(t_tab) / self.camera.fx * 1.5 / np.maximum(np.abs(d[..., 2]) / np.linalg.norm(d, axis=-1), 0.05)
            table = _breadboard(hit_t[..., 0], hit_t[..., 1], foot.astype(np.float32), rng)
            nrm_wall = self.cTw[:3, :3] @ np.array([0.0, np.sign(eye[1] - o.wall_y_m), 0.0])
            nrm_tab = self.cTw[:3, :3] @ np.array([0.0, 0.0, 1.0])
            sh_w = self.ambient + sum(li * max(0.0, float(nrm_wall @ l)) for *l, li in self.lights)
            sh_t = self.ambient + sum(li * max(0.0, float(nrm_tab @ l)) for *l, li in self.lights)
            rgb_lin = np.where(use_t[..., None], table * sh_t, wall * sh_w).astype(np.float32)
            z = np.minimum(t_wall, t_tab).astype(np.float32)
            labels = np.where(np.isfinite(z), np.where(use_t, LABEL_TABLE, LABEL_WALL), LABEL_NONE).astype(np.uint8)
        rgb = _linear_to_srgb_u8(rgb_lin * self.vig[..., None])
        zdep = z.copy()
        pid = np.full((h, w), -1, np.int32)
        prims = raycast.transform_prims(np.asarray(static_prims, float).reshape(-1, raycast.NCOL), self.cTw)
        if len(prims):
            bbox, spans = self.boxes_and_spans(prims)
            stats = np.zeros((len(prims), 5))
            base_rgb, base_z = rgb.copy(), z.copy()
            raycast.render_prims(prims, bbox, self.xn, self.yn, self.lights, self.ambient, self.vig,
                                 rgb, z, zdep, pid, base_rgb, base_z, 3, 3, stats, self.reach,
                                 spans)
            m = pid >= 0
            labels[m] = prims[pid[m], raycast.C_LABEL].astype(np.uint8)
            pid[m] = -2 - pid[m]
        self.static_rgb, self.static_z, self.static_zdep = rgb, z, zdep
        self.static_pid, self.static_labels = pid, labels

    def _noise_tiles(self, rng: np.random.Generator) -> None:
        std = self.camera.color_noise_std if self.options.color_noise else 0.0
        self._pad = 32
        if std <= 0:
            self._tile = None
            return
        n = np.rint(rng.normal(0, std, (self.h + self._pad, self.w + self._pad, 3)))
        self._tile = np.clip(n, -127, 127).astype(np.int8)

    # --- geometry helpers -----------------------------------------------------------------------
    def bboxes(self, prims_cam: np.ndarray) -> np.ndarray:
        """Conservative pixel bounding boxes (P, 4) [u0, v0, u1, v1] of camera-frame primitives."""
        n = len(prims_cam)
        if n == 0:
            return np.zeros((0, 4), np.int64)
        lo, hi = raycast.aabb(prims_cam)
        corners = np.empty((n, 8, 3))
        for i in range(8):
            corners[:, i] = np.where([(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1], hi, lo)
        cyl = np.flatnonzero(prims_cam[:, 0] == raycast.CYLINDER)
        if len(cyl):
            corners = self._cylinder_hulls(prims_cam, cyl, corners)
        z = corners[..., 2]
        uv = self.camera.project(corners.reshape(-1, 3)).reshape(n, -1, 2)
        near = (z <= 1e-3).any(axis=1)
        bb = np.empty((n, 4), np.int64)
        with np.errstate(invalid="ignore"):
            bb[:, 0] = np.floor(uv[..., 0].min(axis=1)) - 2
            bb[:, 1] = np.floor(uv[..., 1].min(axis=1)) - 2
            bb[:, 2] = np.ceil(uv[..., 0].max(axis=1)) + 2
            bb[:, 3] = np.ceil(uv[..., 1].max(axis=1)) + 2
        behind = (z <= 1e-3).all(axis=1)
        bb[near] = [0, 0, self.w - 1, self.h - 1]
        bb[behind] = [1, 1, 0, 0]                               # empty
        bb[:, [0, 2]] = np.clip(bb[:, [0, 2]], 0, self.w - 1)
        bb[:, [1, 3]] = np.clip(bb[:, [1, 3]], 0, self.h - 1)
        if any(self.camera.dist):
            # distortion can bend a box's image outside its corners' hull: widen a little
            bb[~behind] += np.array([-4, -4, 4, 4])
            bb[:, [0, 2]] = np.clip(bb[:, [0, 2]], 0, self.w - 1)
            bb[:, [1, 3]] = np.clip(bb[:, [1, 3]], 0, self.h - 1)
        return np.ascontiguousarray(bb)

    def boxes_and_spans(self, prims_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel boxes and row spans of camera-frame primitives. Undistorted: the boxes are those
        of the stadiums (`raycast.footprints`, which hold the solids' images), without projecting
        box corners; with distortion, or for a solid at or behind the camera, `bboxes`."""
        cam = self.camera
        if not any(cam.dist) and len(prims_cam):
            sp, bb, ok = raycast.stadium_boxes(np.ascontiguousarray(prims_cam, float), float(cam.fx), float(cam.fy),
                                               float(cam.cx), float(cam.cy), 1.0,
                                               float(self.reach * max(cam.fx, cam.fy)), self.w, self.h)
            if not ok.all():
                bb[~ok] = self.bboxes(prims_cam[~ok])
            return bb, sp
        sp = self.spans(prims_cam)
        n = len(prims_cam)
        ok = sp[:, 4] >= 0
        if not ok.any():
            return self.bboxes(prims_cam), sp
        bb = np.empty((n, 4), np.int64)
        if not ok.all():
            bb[~ok] = self.bboxes(prims_cam[~ok])
        s = sp[ok]
        r = s[:, 4] + 2.0                                  # the 2 px margin of `bboxes`
        lo_u = np.floor(np.minimum(s[:, 0], s[:, 2]) - r)
        hi_u = np.ceil(np.maximum(s[:, 0], s[:, 2]) + r)
        lo_v = np.floor(np.minimum(s[:, 1], s[:, 3]) - r)
        hi_v = np.ceil(np.maximum(s[:, 1], s[:, 3]) + r)
        out = (hi_u < 0) | (lo_u > self.w - 1) | (hi_v < 0) | (lo_v > self.h - 1)
        b = np.column_stack([np.clip(lo_u, 0, self.w - 1), np.clip(lo_v, 0, self.h - 1),
                             np.clip(hi_u, 0, self.w - 1), np.clip(hi_v, 0, self.h - 1)]).astype(np.int64)
        b[out] = [1, 1, 0, 0]                              # empty
        bb[ok] = b
        return np.ascontiguousarray(bb), sp

    def spans(self, prims_cam: np.ndarray) -> np.ndarray:
        """Per-row column limits of each primitive (`raycast.footprints`); none with distortion."""
        cam = self.camera
        if any(cam.dist):
            return np.full((len(prims_cam), 6), -1.0)
        return raycast.footprints(prims_cam, cam.fx, cam.fy, cam.cx, cam.cy,
                                  reach_px=self.reach * max(cam.fx, cam.fy))

    def _mark_thin(self, prims: np.ndarray) -> np.ndarray:
        """Flag solids whose image is under ~1 px in radius: their whole footprint is supersampled."""
        if not len(prims):
            return prims
        prims = np.ascontiguousarray(prims, np.float64)
        if np.isfinite(prims[:, :8]).all():
            RK.mark_thin_rows(prims, float(self.camera.fx))         # the same, compiled
            return prims
        # a row with a non-finite coordinate: numpy's NaN rules decide
        zmin = np.minimum(prims[:, raycast.C_A + 2], np.where(prims[:, 0] == raycast.BOX, np.inf, prims[:, raycast.C_B + 2]))
        px = self.camera.fx * prims[:, raycast.C_R] / np.maximum(zmin, 1e-3)
        thin = (px < 1.2) & (prims[:, 0] != raycast.BOX)
        flags = prims[:, raycast.C_FLAGS].astype(np.int64)
        prims[:, raycast.C_FLAGS] = np.where(thin, flags | raycast.F_THIN, flags)
        return prims

    @staticmethod
    def _cylinder_hulls(prims: np.ndarray, idx: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """Tighter hulls for flat cylinders (tilted disks): both rims as circumscribed 12-gons."""
        m = 12
        a = prims[idx, raycast.C_A:raycast.C_A + 3]
        b = prims[idx, raycast.C_B:raycast.C_B + 3]
        r = prims[idx, raycast.C_R] / np.cos(np.pi / m)
        ax = b - a
        ax /= np.maximum(np.linalg.norm(ax, axis=1, keepdims=True), 1e-12)
        ref = np.where(np.abs(ax[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
        e1 = np.cross(ax, ref)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(ax, e1)
        th = np.arange(m) * (2 * np.pi / m)
        ring = (np.cos(th)[None, :, None] * e1[:, None] + np.sin(th)[None, :, None] * e2[:, None]) * r[:, None, None]
        hull = np.concatenate([a[:, None] + ring, b[:, None] + ring], axis=1)      # (c, 2m, 3)
        out = np.repeat(corners, (2 * m + 7) // 8, axis=1)[:, :2 * m]            # room for 2m points
        out[idx] = hull
        return out

    # --- boards -----------------------------------------------------------------------------------
    def _mip(self, board: Board, texels_per_px: float) -> tuple[np.ndarray, float]:
        key = id(board.texture)
        if key not in self._mips:
            levels = [_srgb_to_linear(board.texture)]
            while min(levels[-1].shape[:2]) > 8:
                levels.append(cv2.resize(levels[-1], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
            self._mips = {key: levels}                 # keep the latest board's pyramid only
        levels = self._mips[key]
        lvl = int(np.clip(np.floor(np.log2(max(texels_per_px, 1.0))), 0, len(levels) - 1))
        return levels[lvl], 2.0 ** -lvl

    def _draw_board(self, board: Board, rgb, zcol, zdep, pid, labels) -> None:
        cTb = self.cTw @ board.world_T_board
        o, ex, ey, nz = cTb[:3, 3], cTb[:3, 0], cTb[:3, 1], cTb[:3, 2]
        sx, sy = board.size_m
        corners = np.array([o, o + ex * sx, o + ey * sy, o + ex * sx + ey * sy])
        if (corners[:, 2] <= 1e-3).all():
            return None
        if (corners[:, 2] <= 1e-3).any():
            u0, v0, u1, v1 = 0, 0, self.w - 1, self.h - 1
        else:
            uv = self.camera.project(corners)
            u0, v0 = np.floor(uv.min(0)).astype(int) - 2
            u1, v1 = np.ceil(uv.max(0)).astype(int) + 2
            u0, u1 = max(u0, 0), min(u1, self.w - 1)
            v0, v1 = max(v0, 0), min(v1, self.h - 1)
        if u1 < u0 or v1 < v0:
            return None
        xn = self.xn[v0:v1 + 1, u0:u1 + 1]
        yn = self.yn[v0:v1 + 1, u0:u1 + 1]
        th, tw = board.texture.shape[:2]
        n_o = float(nz @ o)
        # texel footprint of one pixel at the board centre chooses the pyramid level
        mid = o + ex * sx / 2 + ey * sy / 2
        pixel_m = max(float(mid[2]), 1e-3) / self.camera.fx            # one pixel's size at the board
        slant = max(abs(float(nz @ mid)) / float(np.linalg.norm(mid)), 0.2)
        tex, _ = self._mip(board, pixel_m / slant / max(sx / tw, 1e-12))
        tex_h, tex_w = tex.shape[:2]
        gx = (self.xn[v0, min(u0 + 1, self.w - 1)] - self.xn[v0, u0]) if u1 > u0 else 1 / self.camera.fx
        gy = (self.yn[min(v0 + 1, self.h - 1), u0] - self.yn[v0, u0]) if v1 > v0 else 1 / self.camera.fy
        acc = np.zeros(xn.shape + (3,), np.float32)
        cov = np.zeros(xn.shape, np.float32)
        tsum = np.zeros(xn.shape, np.float32)
        offs = (-0.25, 0.25)
        for fv in offs:
            for fu in offs:
                dx, dy = xn + fu * gx, yn + fv * gy
                den = nz[0] * dx + nz[1] * dy + nz[2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = n_o / den
                px, py, pz = t * dx - o[0], t * dy - o[1], t - o[2]
                lx = px * ex[0] + py * ex[1] + pz * ex[2]
                ly = px * ey[0] + py * ey[1] + pz * ey[2]
                inside = (t > 0) & (lx >= 0) & (lx < sx) & (ly >= 0) & (ly < sy)
                mx = (lx / sx * tex_w - 0.5).astype(np.float32)
                my = (ly / sy * tex_h - 0.5).astype(np.float32)
                smp = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                acc += np.where(inside[..., None], smp, 0)
                cov += inside
                tsum += np.where(inside, t, 0).astype(np.float32)
        # depth: the plane at the pixel centre (not the nearest sub-sample: a steeply tilted board
        # would read 0.1-0.2 mm too close); the mean of the covered sub-samples where the centre's
        # ray misses the plane
        with np.errstate(divide="ignore", invalid="ignore"):
            t_mid = n_o / (nz[0] * xn + nz[1] * yn + nz[2])
            t_sub = np.where(cov > 0, tsum / np.maximum(cov, 1), np.inf)
        tc = np.where(np.isfinite(t_mid) & (t_mid > 0), t_mid, t_sub).astype(np.float32)
        sub = zcol[v0:v1 + 1, u0:u1 + 1]
        draw = (cov > 0) & (tc < sub)
        if not draw.any():
            return None
        facing = nz if n_o < 0 else -nz          # normal towards the camera
        shade = self.ambient + sum(li * max(0.0, float(facing @ l)) for *l, li in self.lights)
        col = acc / np.maximum(cov, 1)[..., None] * shade * self.vig[v0:v1 + 1, u0:u1 + 1, None]
        a = (cov / 4.0)[..., None]
        under = _srgb_to_linear(rgb[v0:v1 + 1, u0:u1 + 1])
        mixed = _linear_to_srgb_u8(a * col + (1 - a) * under)
        view = rgb[v0:v1 + 1, u0:u1 + 1]
        view[draw] = mixed[draw]
        zcol[v0:v1 + 1, u0:u1 + 1][draw] = tc[draw]
        zd = zdep[v0:v1 + 1, u0:u1 + 1]
        zd[draw] = np.minimum(zd[draw], tc[draw])
        pid[v0:v1 + 1, u0:u1 + 1][draw] = -1
        labels[v0:v1 + 1, u0:u1 + 1][draw] = LABEL_BOARD
        return int(u0), int(v0), int(u1), int(v1)

    # --- per frame --------------------------------------------------------------------------------
    def _free(self) -> bool:
        """Whether nobody but this renderer holds the reused buffers (see `_frame_buffers`)."""
        return self._work is not None and all(sys.getrefcount(b) <= 3 for b in self._work)

    def _frame_buffers(self, deferred: bool = False):
        """(rgb, zcol, zdep, pid) holding the static layer, for a frame to draw into.

        The last frame's buffers are reused when nobody else holds them any more (the fake
        camera drops each observation once encoded): only the box it drew in goes back to the
        static layer (~35 us), not four full frames (~100 us). Any that a caller still holds (an
        Observation or one of its arrays, a view included: a view keeps its base alive) are left
        to the caller and a fresh copy is made, so a frame handed out never changes afterwards."""
        w = self._work
        restore = np.zeros(4, np.bool_)
        if w is None:
            w = (self.static_rgb.copy(), self.static_z.copy(), self.static_zdep.copy(), self.static_pid.copy())
        else:
            statics = (self.static_rgb, self.static_z, self.static_zdep, self.static_pid)
            fresh = []
            for i in range(4):
                if sys.getrefcount(w[i]) > 2:          # the tuple's reference and getrefcount's
                    fresh.append(statics[i].copy())
                else:
                    if deferred:                       # (deferred: the frame kernel restores it)
                        restore[i] = True
                    else:
                        _restore(w[i], statics[i], self._drawn)
                    fresh.append(w[i])
            w = tuple(fresh)
        self._work = w
        return (w, restore) if deferred else w

    def render(self, prims_world: np.ndarray, boards: tuple[Board, ...] | list[Board] = ()) -> Frame:
        """Noiseless colour and true depth of the dynamic primitives over the static layer."""
        prims = raycast.transform_prims(np.asarray(prims_world, float).reshape(-1, raycast.NCOL), self.cTw)
        prims = np.ascontiguousarray(self._mark_thin(prims))
        with self._lock:
            last = self._last
            ss = (int(self.options.ss_marker), int(self.options.ss_edge))
            if (not boards and last is not None and last[4] == ss and last[0].shape == prims.shape
                    and np.array_equal(last[0], prims) and self._free()):
                # the same solids as the last frame, whose buffers nobody else holds: they are
                # this frame already (rendering is a function of the primitives alone)
                rgb, _, zdep, pid = self._work
                return Frame(rgb, zdep, pid, prims[:, raycast.C_LABEL].astype(np.uint8), last[1].copy(),
                             self.static_labels, last[2], last[3])
            self._last = None
            try:
                frame = self._render(prims, boards)
            except BaseException:
                self._work = None           # half drawn: start from fresh copies next time
                raise
            if not boards:
                self._last = (prims, frame.stats.copy(), frame.dirty, frame.render_id, ss)
            return frame

    def _render(self, prims: np.ndarray, boards) -> Frame:
        rgb, zcol, zdep, pid = self._frame_buffers()
        labels = self.static_labels
        base_rgb, base_z = self.static_rgb, self.static_z
        rects = []
        if boards:
            labels = labels.copy()
            for b in boards:
                rects.append(self._draw_board(b, rgb, zcol, zdep, pid, labels))
            base_rgb, base_z = rgb.copy(), zcol.copy()
        drawn = [r for r in rects if r is not None]
        stats = np.zeros((len(prims), 5))
        if len(prims):
            bbox, spans = self.boxes_and_spans(prims)
            raycast.render_prims(prims, bbox, self.xn, self.yn, self.lights, self.ambient, self.vig,
                                 rgb, zcol, zdep, pid, base_rgb, base_z,
                                 int(self.options.ss_marker), int(self.options.ss_edge), stats, self.reach,
                                 spans)
            # depth changes only under solids the depth camera sees: one box per object (label,
            # in label order); the next frame restores every solid's box and a 1 px ring (the
            # boundary pass rewrites pixels beside drawn ones, which lie 2 px inside a box)
            per_label, ring, ok = RK.frame_boxes(prims, bbox, self.w, self.h)
            if not ok:
                raise RenderError("render: primitive labels must be integers in 0..255")
            rects.extend(map(tuple, per_label.tolist()))
            if ring[2] >= ring[0]:
                drawn.append(ring.tolist())
        self._drawn = _union(drawn)
        dirty = _merge_boxes([r for r in rects if r is not None], gap=8)
        return Frame(rgb, zdep, pid, prims[:, raycast.C_LABEL].astype(np.uint8), stats, labels, dirty,
                     next(_RENDER_IDS))

    def render_and_sense(self, prims_world: np.ndarray, boards: tuple[Board, ...] | list[Board],
                         rng: np.random.Generator) -> tuple[Frame, np.ndarray, np.ndarray]:
        """`f = render(prims_world, boards)` and `sensor(f, rng)` as (f, colour, depth), the same
        arrays and state bit for bit. A board-free frame of an undistorted camera (the fake
        camera's) is drawn and sensed by one compiled call (`render_kernels.frame_kernel`): it releases and
        re-takes the interpreter lock once, not once per kernel, which is what a frame waits for
        when other threads keep the lock busy (a fast capture session). Anything else, or a scene
        the kernel declines, goes through `render` and `sensor`."""
        if boards or any(self.camera.dist) or self.h < 2 or self.w < 2:
            return self._render_then_sense(prims_world, boards, rng)
        prims = raycast.transform_prims(np.asarray(prims_world, float).reshape(-1, raycast.NCOL), self.cTw)
        prims = np.ascontiguousarray(self._mark_thin(prims))
        if not len(prims):
            return self._render_then_sense(prims_world, boards, rng)
        cfg = self.camera.depth_noise
        if not self.options.depth_noise:
            cfg = depth_noise.DepthNoiseConfig(**{**cfg.__dict__, "enabled": False})
        with self._lock:
            last = self._last
            ss = (int(self.options.ss_marker), int(self.options.ss_edge))
            zf0, edge0, scan = self._static_depth(cfg)
            zw = self._zwork
            if (last is not None and last[4] == ss and last[0].shape == prims.shape
                    and np.array_equal(last[0], prims) and self._free()):
                # at rest: `render` hands out the last frame's buffers again; its sensor reuses
                # the depth work when it was done for that frame
                rgb, _, zdep, pid = self._work
                frame = Frame(rgb, zdep, pid, prims[:, raycast.C_LABEL].astype(np.uint8), last[1].copy(),
                              self.static_labels, last[2], last[3])
                if zw is None or zw[0] is not zf0 or zw[4] != frame.render_id:
                    return (frame,) + self.sensor(frame, rng)
                res = self._kernel(False, prims, None, None, None, zf0, edge0, zw[1], zw[2], None,
                                   np.asarray(zw[5], np.int64).reshape(-1, 4), scan, cfg, rng)
                return frame, res[5] if self._tile is not None else frame.color, res[6]
            state = rng.bit_generator.state
            self._last = None
            work, restore = self._frame_buffers(deferred=True)
            if zw is None or zw[0] is not zf0:
                zf, edge, zbox = zf0.copy(), edge0.copy(), None
            else:
                zf, edge, zbox = zw[1], zw[2], zw[3]
            self._zwork = None
            stats = np.zeros((len(prims), 5))
            try:
                res = self._kernel(True, prims, work, restore, stats, zf0, edge0, zf, edge, zbox,
                                   np.empty((0, 4), np.int64), scan, cfg, rng)
            except BaseException:
                self._work = None
                raise
            status, per_label, ring, dirty, changed, color, depth = res
            if status == 1:
                # a solid at or behind the camera: the numpy boxes (nothing was drawn or drawn)
                rng.bit_generator.state = state
                return self._render_then_sense(prims_world, boards, rng)
            if status == 2:
                self._work = None
                raise RenderError("render: primitive labels must be integers in 0..255")
            rgb, _, zdep, pid = work
            # `_union` of the ring alone, and below of the changed boxes, on Python ints (the
            # same tuples without ~10 small numpy calls)
            ring = ring.tolist()
            self._drawn = tuple(ring) if ring[2] >= ring[0] else None
            dirty = tuple(map(tuple, dirty.tolist()))
            frame = Frame(rgb, zdep, pid, prims[:, raycast.C_LABEL].astype(np.uint8), stats, self.static_labels,
                          dirty, next(_RENDER_IDS))
            self._last = (prims, stats.copy(), dirty, frame.render_id, ss)
            changed = list(map(tuple, changed.tolist()))
            zunion = (min(c[0] for c in changed), min(c[1] for c in changed), max(c[2] for c in changed),
                      max(c[3] for c in changed)) if changed else None
            self._zwork = (zf0, zf, edge, zunion, frame.render_id, changed)
            return frame, color if self._tile is not None else rgb, depth

    def _render_then_sense(self, prims_world: np.ndarray, boards, rng: np.random.Generator
                           ) -> tuple[Frame, np.ndarray, np.ndarray]:
        """render_and_sense's two-call path (boards, a distorted camera, what the kernel declines)."""
        frame = self.render(prims_world, boards)
        return (frame,) + self.sensor(frame, rng)

    def _kernel(self, draw, prims, work, restore, stats, zf0, edge0, zf, edge, zbox, reuse_rows, scan, cfg, rng):
        """`render_kernels.frame_kernel` with the random draws `sensor` makes, in its order."""
        cam = self.camera
        if self._tile is not None:
            oy, ox = (int(x) for x in rng.integers(0, self._pad, 2))
            tile = self._tile
        else:
            oy = ox = 0
            tile = _NO_TILE
        on = cfg.enabled
        seed = np.uint64(rng.integers(0, 2 ** 63))                      # as depth_noise.finish draws
        if on and cfg.subpixel > 0:
            bank = depth_noise.noise_bank(tuple(zf.shape), float(cfg.corr_px))
            offs, signs = depth_noise._bank_draw(zf.shape, rng)
        else:
            bank, offs, signs = depth_noise._NO_BANK, np.zeros(4, np.int64), np.ones(2)
        if draw:
            rgb, zcol, zdep, pid = work
            rbox = np.array(self._drawn if self._drawn is not None else (1, 1, 0, 0), np.int64)
            zb = np.array(zbox if zbox is not None else (1, 1, 0, 0), np.int64)
        else:
            rgb, zcol, zdep, pid = self._work
            restore, rbox, zb, stats = _NO_RESTORE, _EMPTY_BOX, _EMPTY_BOX, _NO_STATS
        reach_px = float(self.reach * max(cam.fx, cam.fy))
        return RK.frame_kernel(
            draw, prims,
            RK.KCamera(float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), reach_px),
            RK.KShading(self.xn, self.yn, self.lights, self.ambient, self.vig),
            RK.KImages(rgb, zcol, zdep, pid),
            RK.KImages(self.static_rgb, self.static_z, self.static_zdep, self.static_pid),
            RK.KRaster(restore, rbox, int(self.options.ss_marker), int(self.options.ss_edge), self.reach, stats),
            RK.KColorNoise(self._tile is not None, tile, oy, ox),
            RK.KDepthWork(zf, edge, zf0, edge0, zb, reuse_rows),
            RK.KDepthModel(int(cfg.fatten_px), np.float32(cfg.edge_jump_m), bool(on and cfg.fatten_px > 0),
                           bool(on and cfg.edge_dropout > 0), depth_noise.margin(cfg),
                           float(cam.fx * cfg.baseline_m), float(cfg.subpixel) if on else 0.0,
                           float(cfg.edge_dropout) if on else 0.0, bool(cfg.shadow and on),
                           cfg.shadow_side == "left", float(cam.depth_bias_m), float(cfg.min_z_m),
                           float(cfg.max_z_m), float(cam.depth_unit_m)),
            RK.KDepthDraw(bank, offs, signs, seed),
            scan)

    def sensor(self, frame: Frame, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(colour uint8 with sensor noise, depth uint16 in depth units with the D435 model).
        A frame from this renderer's `render` reuses the static layer's depth model outside its
        `dirty` boxes; any other frame (dirty=None) gets the model on the whole image."""
        color = frame.color
        if self._tile is not None:
            oy, ox = (int(x) for x in rng.integers(0, self._pad, 2))
            if color.shape != (self.h, self.w, 3):
                raise RenderError(f"sensor: colour must be {self.h}x{self.w}x3, got {color.shape}")
            color = RK.add_noise(np.ascontiguousarray(color, np.uint8), self._tile, oy, ox)
        cfg = self.camera.depth_noise
        if not self.options.depth_noise:
            cfg = depth_noise.DepthNoiseConfig(**{**cfg.__dict__, "enabled": False})
        if frame.dirty is not None and frame.depth_m.shape == (self.h, self.w):
            # the static layer's fattening, edges and occlusion scan are done once; a frame only
            # redoes its dirty box (results equal to the full model: tests/sim/test_sim_render.py)
            with self._lock:
                zf0, edge0, scan = self._static_depth(cfg)
                zw = self._zwork
                if (zw is not None and zw[0] is zf0 and frame.render_id is not None
                        and zw[4] == frame.render_id):
                    zf, edge, changed = zw[1], zw[2], zw[5]      # the pixels the last call had
                else:
                    if zw is None or zw[0] is not zf0:
                        zf, edge = zf0.copy(), edge0.copy()
                    else:               # never handed out: back to static where the last frame changed
                        zf, edge = zw[1], zw[2]
                        _restore(zf, zf0, zw[3])
                        _restore(edge, edge0, zw[3])
                    self._zwork = None
                    changed = [depth_noise.update_region(zf, edge, frame.depth_m, box, cfg) for box in frame.dirty]
                    changed = [c for c in changed if c is not None]
                    self._zwork = (zf0, zf, edge, _union(changed), frame.render_id, changed)
                depth = depth_noise.finish(zf, edge, self.camera.fx, self.camera.depth_unit_m,
                                           self.camera.depth_bias_m, cfg, rng, static=scan, boxes=changed)
        else:
            zf, edge = depth_noise.fatten_and_edges(depth_noise.prepare(frame.depth_m), cfg)
            depth = depth_noise.finish(zf, edge, self.camera.fx, self.camera.depth_unit_m,
                                       self.camera.depth_bias_m, cfg, rng)
        return color, depth

    def _static_depth(self, cfg: depth_noise.DepthNoiseConfig) -> tuple[np.ndarray, np.ndarray, tuple]:
        key = (cfg.enabled, int(cfg.fatten_px), float(cfg.edge_jump_m), cfg.edge_dropout > 0,
               float(cfg.baseline_m), cfg.shadow_side)
        cached = getattr(self, "_sd", None)
        if cached is None or cached[0] != key:
            zf, edge = depth_noise.fatten_and_edges(depth_noise.prepare(self.static_zdep), cfg)
            fB = float(self.camera.fx * cfg.baseline_m)          # as depth_noise.finish forms it
            scan = depth_noise.static_scan(zf, fB, cfg.shadow_side == "left")
            scan = scan + depth_noise.static_lists(scan[0], edge) + (depth_noise.static_disparity(zf, fB),)
            self._sd = cached = (key, zf, edge, scan)
        return cached[1], cached[2], cached[3]

    def project_world(self, points_world: np.ndarray) -> np.ndarray:
        return self.camera.project(transform(self.cTw, points_world))
