"""What the rig is made of, as ray-castable solids in the world frame (rows of `sim.raycast`).

Static parts (base mount, pulley and its post) are built once per world; the robot (backbone,
spacer disks, tendons, markers) and the loading wire and mass are rebuilt from every solved
shape. The loading wire runs from the attach point to the pulley, around it, and down to the
hanging mass; the paper warns it is a visual cue, so it is drawn (thin, supersampled) but, like
real fishing line, is not seen by the depth camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from sim import raycast as rc
from sim.render import (LABEL_BACKBONE, LABEL_DISK, LABEL_MARKER0, LABEL_MASS, LABEL_MOUNT,
                        LABEL_PULLEY, LABEL_TENDON, LABEL_WIRE, RenderError)

# linear-RGB albedos
IDENTICAL_MARKER = (0.90, 0.22, 0.015)          # fluorescent orange stickers
DISTINCT_MARKERS = ((0.85, 0.05, 0.04), (0.05, 0.60, 0.08), (0.04, 0.12, 0.85),
                    (0.85, 0.70, 0.02), (0.70, 0.05, 0.65), (0.03, 0.60, 0.65),
                    (0.95, 0.40, 0.03), (0.40, 0.75, 0.02))


@dataclass
class SceneStyle:
    marker_colors: str | tuple = "identical"   # "identical", "distinct" or a tuple of RGB albedos
    backbone_segments: int = 20
    tendons: bool = True
    tendon_radius_m: float = 0.00025           # braided line through the disks
    wire_radius_m: float = 0.0002              # loading wire (fishing line)
    pulley_radius_m: float = 0.012
    pulley_width_m: float = 0.005
    hang_m: float = 0.055                       # wire below the pulley to the mass, unbent robot
    mass_radius_m: float = 0.0055               # 10 g of brass: 5.5 mm x 12.5 mm cylinder
    mass_height_m: float = 0.0125
    mount_half_m: float = 0.026                 # housing half width
    backbone_albedo: tuple = (0.55, 0.55, 0.57)
    disk_albedo: tuple = (0.78, 0.78, 0.74)     # white PLA
    tendon_albedo: tuple = (0.70, 0.70, 0.68)
    wire_albedo: tuple = (0.85, 0.85, 0.85)
    mass_albedo: tuple = (0.62, 0.42, 0.12)     # brass
    mount_albedo: tuple = (0.30, 0.30, 0.32)    # anodised aluminium
    plate_albedo: tuple = (0.03, 0.03, 0.035)   # black base plate
    pulley_albedo: tuple = (0.75, 0.75, 0.72)

    def __post_init__(self) -> None:
        if isinstance(self.marker_colors, str) and self.marker_colors not in ("identical", "distinct"):
            raise RenderError(f"scene.marker_colors must be 'identical', 'distinct' or RGB tuples, "
                              f"got {self.marker_colors!r}")
        if int(self.backbone_segments) < 1:
            raise RenderError(f"scene.backbone_segments must be >= 1, got {self.backbone_segments}")

    def marker_albedos(self, k: int) -> np.ndarray:
        if self.marker_colors == "identical":
            return np.tile(IDENTICAL_MARKER, (k, 1))
        if self.marker_colors == "distinct":
            return np.array([DISTINCT_MARKERS[i % len(DISTINCT_MARKERS)] for i in range(k)])
        cols = np.asarray(self.marker_colors, float).reshape(-1, 3)
        if len(cols) < k:
            raise RenderError(f"scene.marker_colors gives {len(cols)} colours for {k} markers")
        return cols[:k]


def _tf(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p, float) @ T[:3, :3].T + T[:3, 3]


# --- static: base mount ----------------------------------------------------------------------
def mount_prims(robot, world_T_base: np.ndarray, style: SceneStyle, table_z: float) -> np.ndarray:
    """Black base plate (the robot's base disk) on an aluminium actuation housing."""
    T = world_T_base
    th = robot.disk_thickness
    plate = rc.rows(rc.CYLINDER, _tf(T, [0, 0, -th]), _tf(T, [0, 0, 0.0]), robot.disk_radius * 1.4,
                    style.plate_albedo, LABEL_MOUNT, ks=0.15, shine=30)
    top = _tf(T, np.array([[0, 0, -th]]))[0]
    hgt = max(top[2] - table_z, 0.005)
    hw = style.mount_half_m
    housing = rc.box(top - np.array([0, 0, hgt / 2]), [hw, hw, hgt / 2], T[:3, :3], style.mount_albedo,
                     LABEL_MOUNT, ks=0.25, shine=25)
    screws = rc.rows(rc.CYLINDER, _tf(T, [[0.6 * hw * sx, 0.6 * hw * sy, -th] for sx in (-1, 1) for sy in (-1, 1)]),
                     _tf(T, [[0.6 * hw * sx, 0.6 * hw * sy, -th + 0.0012] for sx in (-1, 1) for sy in (-1, 1)]),
                     0.0022, (0.5, 0.5, 0.5), LABEL_MOUNT, ks=0.4, shine=40)
    return np.vstack([plate, housing[None], screws])


# --- load: pulley, wire, mass ----------------------------------------------------------------
@dataclass
class LoadGeometry:
    attach_s: float
    attach_rest: np.ndarray       # unbent attach point, world
    t1: np.ndarray                # where the wire meets the pulley
    wheel_centre: np.ndarray
    wheel_axis: np.ndarray
    arc: np.ndarray               # (n, 3) wire around the wheel, t1 .. t2
    t2: np.ndarray                # where the wire leaves the pulley downwards
    down: np.ndarray              # (0, 0, -1)
    rest_span: float              # |t1 - attach_rest|
    hang_rest: float
    has_pulley: bool


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v * 0


def load_geometry(load, robot, world_T_base: np.ndarray, style: SceneStyle, table_z: float) -> LoadGeometry | None:
    """Wheel placement: the wire along the load direction turns over the wheel to hang straight down."""
    if load is None or load.is_free:
        return None
    s_att = load.attach_arc(robot.length)
    a0 = _tf(world_T_base, np.array([[0, 0, s_att]]))[0]
    d = _unit(load.direction_world)
    e = np.array([0.0, 0.0, -1.0])
    rw = style.pulley_radius_m
    if d @ e > 0.999:                     # hangs straight down: no pulley
        t1 = a0 + d * load.pulley_distance
        return LoadGeometry(s_att, a0, t1, t1, np.array([1.0, 0, 0]), t1[None], t1, e,
                            float(np.linalg.norm(t1 - a0)), style.hang_m, False)
    t1 = load.pulley_world(a0)
    n1 = _unit(e - (e @ d) * d)
    if np.linalg.norm(n1) < 0.5:          # straight up: turn towards +x
        n1 = np.array([1.0, 0, 0])
    wc = t1 + (rw + style.wire_radius_m) * n1
    n2 = _unit(-d + (d @ e) * e)
    if np.linalg.norm(n2) < 0.5:
        n2 = -n1
    t2 = wc - (rw + style.wire_radius_m) * n2
    axis = _unit(np.cross(d, e))
    if np.linalg.norm(axis) < 0.5:
        axis = np.array([0.0, 1.0, 0.0])
    # wire around the wheel from t1 to t2 (rotating about the axis)
    u0, u1 = t1 - wc, t2 - wc
    ang = np.arctan2(np.cross(u0, u1) @ axis, u0 @ u1)
    if ang < 0:
        ang += 2 * np.pi
    phis = np.linspace(0, ang, 7)
    w = np.cross(axis, u0)
    arc = wc + np.cos(phis)[:, None] * u0 + np.sin(phis)[:, None] * w
    hang = min(style.hang_m, t2[2] - table_z - style.mass_height_m - 0.008)
    return LoadGeometry(s_att, a0, t1, wc, axis, arc, t2, e, float(np.linalg.norm(t1 - a0)),
                        max(hang, 0.01), True)


def load_static_prims(g: LoadGeometry | None, robot, style: SceneStyle, table_z: float) -> np.ndarray:
    if g is None or not g.has_pulley:
        return np.zeros((0, rc.NCOL))
    hw = style.pulley_width_m / 2
    wc, ax = g.wheel_centre, g.wheel_axis
    wheel = rc.rows(rc.CYLINDER, wc - ax * hw, wc + ax * hw, style.pulley_radius_m, style.pulley_albedo,
                    LABEL_PULLEY, ks=0.2, shine=20)
    hub = rc.rows(rc.CYLINDER, wc - ax * (hw + 0.001), wc + ax * (hw + 0.009), 0.002, (0.5, 0.5, 0.52),
                  LABEL_PULLEY, ks=0.5, shine=40)
    post_at = wc + ax * (hw + 0.012)
    if wc[2] > robot.length + 0.03:      # pulley above the robot: hangs from a rod out of view
        post = rc.rows(rc.CYLINDER, post_at, post_at + np.array([0, 0, 0.4]), 0.004, style.mount_albedo,
                       LABEL_PULLEY, ks=0.3, shine=25)
    else:
        post = rc.rows(rc.CYLINDER, [post_at[0], post_at[1], table_z], post_at + np.array([0, 0, 0.006]),
                       0.005, style.mount_albedo, LABEL_PULLEY, ks=0.3, shine=25)
        foot = rc.rows(rc.CYLINDER, [post_at[0], post_at[1], table_z], [post_at[0], post_at[1], table_z + 0.004],
                       0.012, style.mount_albedo, LABEL_PULLEY, ks=0.3, shine=25)
        post = np.vstack([post, foot])
    arm = rc.rows(rc.CYLINDER, wc + ax * (hw + 0.008), post_at, 0.0035, style.mount_albedo, LABEL_PULLEY,
                  ks=0.3, shine=25)
    return np.vstack([wheel, hub, post, arm])


def load_dynamic_prims(g: LoadGeometry | None, attach_world: np.ndarray, style: SceneStyle,
                       compiled: bool = True) -> np.ndarray:
    """Wire from the (moving) attach point over the wheel to the mass; the mass rises and falls.
    compiled=False: the numpy steps `_load_rows` equals (for tests)."""
    if g is None:
        return np.zeros((0, rc.NCOL))
    span = float(np.linalg.norm(g.t1 - attach_world))
    hang = max(g.hang_rest + (g.rest_span - span), 0.005) if g.has_pulley else g.hang_rest
    att = attach_world
    if compiled and type(att) is np.ndarray and att.dtype == np.float64 and att.shape == (3,):
        # the numpy steps below in one compiled call (the same operations, element by element)
        n_wire = len(g.arc) + 1 if g.has_pulley else 1
        return _load_rows(_load_template(g, style, n_wire), att, np.asarray(g.arc, float),
                          bool(g.has_pulley), np.asarray(g.t2, float), np.asarray(g.down, float),
                          float(hang), float(style.mass_height_m))
    top = g.t2 + g.down * hang
    pts = np.vstack([attach_world[None], g.arc, top[None]]) if g.has_pulley else \
        np.vstack([attach_world[None], top[None]])
    out = _load_template(g, style, len(pts) - 1).copy()
    n = len(pts) - 1
    out[:n, rc.C_A:rc.C_A + 3] = pts[:-1]
    out[:n, rc.C_B:rc.C_B + 3] = pts[1:]
    out[n, rc.C_A:rc.C_A + 3] = top
    out[n, rc.C_B:rc.C_B + 3] = top + g.down * 0.004
    m0 = top + g.down * 0.004
    out[n + 1, rc.C_A:rc.C_A + 3] = m0
    out[n + 1, rc.C_B:rc.C_B + 3] = m0 + g.down * style.mass_height_m
    return out


# keeps the interpreter lock: a call is a microsecond or two, in place of ~15 small numpy calls
@nb.njit(cache=True)
def _load_rows(template, att, arc, has_pulley, t2, down, hang, mass_h):
    """`load_dynamic_prims`'s numpy steps from `top = t2 + down * hang` on: the template's copy
    with the wire through att (, the arc) and top, the hook below top and the mass below it."""
    out = template.copy()
    top = np.empty(3)
    for d in range(3):
        top[d] = t2[d] + down[d] * hang
    n = arc.shape[0] + 1 if has_pulley else 1
    a, b = rc.C_A, rc.C_B
    for i in range(n):                          # wire segments pts[i] -> pts[i + 1]
        for d in range(3):
            if i == 0:
                p0 = att[d]
            else:
                p0 = arc[i - 1, d]
            if i + 1 < n:
                p1 = arc[i, d]
            else:
                p1 = top[d]
            out[i, a + d] = p0
            out[i, b + d] = p1
    for d in range(3):
        m0 = top[d] + down[d] * 0.004
        out[n, a + d] = top[d]
        out[n, b + d] = m0
        out[n + 1, a + d] = m0
        out[n + 1, b + d] = m0 + down[d] * mass_h
    return out


def _load_template(g: LoadGeometry, style: SceneStyle, n_wire: int) -> np.ndarray:
    """Rows of wire, hook and mass without their end points (the same every frame): built once
    per load geometry and look, then copied."""
    key = (n_wire, style.wire_radius_m, tuple(style.wire_albedo), style.mass_radius_m, tuple(style.mass_albedo))
    memo = g.__dict__.setdefault("_templates", {})
    out = memo.get(key)
    if out is None:
        z = np.zeros((n_wire, 3))
        wire = rc.rows(rc.CAPSULE, z, z, style.wire_radius_m, style.wire_albedo, LABEL_WIRE, ks=0.3, shine=30,
                       flags=0)
        hook = rc.rows(rc.CAPSULE, z[:1], z[:1], 0.0008, (0.5, 0.5, 0.5), LABEL_MASS, ks=0.4, shine=40)
        mass = rc.rows(rc.CYLINDER, z[:1], z[:1], style.mass_radius_m, style.mass_albedo, LABEL_MASS, ks=0.6,
                       shine=45)
        out = np.vstack([wire, hook, mass])
        out.setflags(write=False)
        memo[key] = out
    return out


# --- robot ------------------------------------------------------------------------------------
class RobotTemplate:
    """What `robot_prims` rebuilds identically every frame, built once per (robot, style): the
    rows with every column but the end points filled, the arc-length queries and the tendon
    offsets. Only the solved points and frames are new per frame."""

    def __init__(self, robot, style: SceneStyle) -> None:
        L = robot.length
        self.nb = nb = int(style.backbone_segments) + 1
        ds = np.asarray(robot.disk_s, float)
        ms = np.asarray(robot.marker_s, float)
        self.nd, self.nm = nd, nm = len(ds), len(ms)
        self.queries = np.concatenate([np.linspace(0.0, L, nb), ds, ms])
        self.frame_queries = np.concatenate([[0.0], ds])
        self.need_frames = bool(nd or style.tendons)
        self.half = robot.disk_thickness / 2
        self.offsets = robot.tendon_offsets                            # (4, 3) body frame
        n_t = 4 * nd if style.tendons else 0
        self.tendons = bool(style.tendons and nd)
        out = np.zeros((nb - 1 + nd + n_t + nm, rc.NCOL))
        out[:, rc.C_ROT:rc.C_ROT + 9] = np.eye(3).ravel()

        def fill(lo, n, kind, r, albedo, label, ks, shine, flags):
            blk = out[lo:lo + n]
            blk[:, rc.C_TYPE] = kind
            blk[:, rc.C_R] = r
            blk[:, rc.C_ALBEDO:rc.C_ALBEDO + 3] = albedo
            blk[:, rc.C_KS], blk[:, rc.C_SHINE], blk[:, rc.C_FLAGS], blk[:, rc.C_LABEL] = ks, shine, flags, label
            return lo + n

        i = fill(0, nb - 1, rc.CAPSULE, robot.backbone_radius, style.backbone_albedo, LABEL_BACKBONE, 0.55, 40,
                 rc.F_DEPTH)
        self.disk0 = i
        if nd:
            i = fill(i, nd, rc.CYLINDER, robot.disk_radius, style.disk_albedo, LABEL_DISK, 0.08, 12, rc.F_DEPTH)
        self.tendon0 = i
        if self.tendons:
            i = fill(i, 4 * nd, rc.CAPSULE, style.tendon_radius_m, style.tendon_albedo, LABEL_TENDON, 0.2, 20,
                     rc.F_DEPTH)
        self.marker0 = i
        fill(i, nm, rc.SPHERE, robot.marker_radius, style.marker_albedos(nm), LABEL_MARKER0 + np.arange(nm),
             0.12, 18, rc.F_DEPTH | rc.F_PRECISE)
        out.setflags(write=False)
        self.rows = out
        self.marker_rows = i + np.arange(nm)
        self._extra: dict[bytes, np.ndarray] = {}

    def with_extra(self, ex: np.ndarray) -> np.ndarray:
        """`queries` followed by the arc lengths ex, built once per ex (a world asks for the same
        load attachment every frame)."""
        key = ex.tobytes()
        q = self._extra.get(key)
        if q is None:
            if len(self._extra) >= 16:
                self._extra.clear()
            q = np.concatenate([self.queries, ex])
            q.setflags(write=False)
            self._extra[key] = q
        return q


def robot_prims(robot, shape, world_T_base: np.ndarray, style: SceneStyle, extra_s=(),
                template: RobotTemplate | None = None
                ) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(world-frame rows of backbone, disks, tendons and markers; row index of each marker).
    With extra_s, also the world points of the backbone there (one interpolation for all).
    template: `RobotTemplate(robot, style)` built once by the caller (SimWorld keeps one for the
    robot and style it was made with); without one it is built for this call."""
    T = world_T_base
    tpl = RobotTemplate(robot, style) if template is None else template
    nb, nd, nm = tpl.nb, tpl.nd, tpl.nm
    ex = np.asarray(extra_s, float).ravel()
    # every backbone point and frame the rows need, in one interpolation each
    pts = shape.points_at(tpl.with_extra(ex) if len(ex) else tpl.queries)
    pb, pd, pm_b, pe = pts[:nb], pts[nb:nb + nd], pts[nb + nd:nb + nd + nm], pts[nb + nd + nm:]
    RR = shape.frames_at(tpl.frame_queries) if tpl.need_frames else np.zeros((0, 3, 3))
    Rd = RR[1:]
    pbw = _tf(T, pb)
    out = tpl.rows.copy()
    A, B = slice(rc.C_A, rc.C_A + 3), slice(rc.C_B, rc.C_B + 3)
    out[:nb - 1, A] = pbw[:-1]
    out[:nb - 1, B] = pbw[1:]
    if nd:
        half = Rd[:, :, 2] * tpl.half                # (one product for both faces)
        i = tpl.disk0
        out[i:i + nd, A] = _tf(T, pd - half)
        out[i:i + nd, B] = _tf(T, pd + half)
    if tpl.tendons:
        # hole positions on the base plate (s = 0) and every disk
        P = np.concatenate([pb[:1], pd])                              # (n+1, 3)
        holes = P[:, None, :] + np.einsum("nij,kj->nki", RR, tpl.offsets)   # (n+1, 4, 3)
        hw = _tf(T, holes.reshape(-1, 3)).reshape(-1, 4, 3)
        i = tpl.tendon0
        out[i:i + 4 * nd, A] = hw[:-1].reshape(-1, 3)
        out[i:i + 4 * nd, B] = hw[1:].reshape(-1, 3)
    pm = _tf(T, pm_b)
    i = tpl.marker0
    out[i:i + nm, A] = pm
    out[i:i + nm, B] = pm
    if len(ex):
        return out, tpl.marker_rows.copy(), _tf(T, pe)
    return out, tpl.marker_rows.copy()
