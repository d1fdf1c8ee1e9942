"""The simulated rig: one world that the fake D435 and the fake motor controller are views of.

`SimWorld(config, clock)` owns the true motors (`self.motors`, a `sim.motors.MotorBank` the fake
controller commands and reads encoders from), the tendon hysteresis state, the Cosserat statics
and the renderer. `observe(t_ns)` gives the colour image, aligned depth and the full truth for
the instant t_ns (a frame's mid-exposure on the host clock): motor positions are interpolated
from the motor history at t_ns, and hysteresis is integrated along that history in time order.

Threading: the fake camera calls `observe` from its thread while the fake controller commands
and samples `motors` from another. `MotorBank` has its own lock; everything the world itself
mutates (hysteresis state, statics warm start, render buffers, frame counter) sits behind one
re-entrant world lock, so observations are serialised. Observations asked for out of time order
(an older t after a newer one) are answered from hysteresis snapshots and leave the main state
untouched, so a late frame cannot rewind the tendons. Per-frame noise comes from a generator
seeded by (config.seed, t_ns): the same world seed and instant give the same image.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import threading
from collections import deque
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from sim.camera import SimCamera
from sim.hysteresis import HysteresisConfig, TendonHysteresis, _feed
from sim.motors import MotorBank, MotorConfig
from sim.render import Board, Frame, Renderer, RenderOptions
from sim.scene import (RobotTemplate, SceneStyle, load_dynamic_prims, load_geometry, load_static_prims,
                       mount_prims, robot_prims)
from sim.statics import Shape, StaticsModel
from tdcr import messages as M
from tdcr.clock import Clock, HostClock
from tdcr.loads import Load, as_load
from tdcr.robot import ConfigError, RobotConfig
from tdcr.transforms import invert, transform

log = logging.getLogger(__name__)


@dataclass(eq=False)          # numpy fields: compare by identity
class WorldConfig:
    robot: RobotConfig = field(default_factory=RobotConfig)
    load: str | Load = "free"
    camera: SimCamera = field(default_factory=SimCamera)
    hysteresis: HysteresisConfig = field(default_factory=HysteresisConfig)
    motors: MotorConfig = field(default_factory=MotorConfig)
    render: RenderOptions = field(default_factory=RenderOptions)
    scene: SceneStyle = field(default_factory=SceneStyle)
    world_T_base: np.ndarray = field(default_factory=lambda: np.eye(4))
    boards: tuple[Board, ...] = ()
    seed: int = 0
    n_segments: int | None = None        # statics discretisation (None: the physics default)
    dense_points: int = 41               # points of the dense true backbone in the truth
    # a marker counts as visible when at least this fraction of its image is unoccluded (on the
    # default rig disks and tendons always hide some of it; Truth.marker_visible_fraction is exact)
    visible_fraction: float = 0.5

    def validate(self) -> "WorldConfig":
        if not isinstance(self.robot, RobotConfig):
            raise ConfigError("world.robot", f"must be a RobotConfig, got {type(self.robot).__name__}")
        self.robot.validate()
        as_load(self.load).validate(length=self.robot.length)
        if not isinstance(self.camera, SimCamera):
            raise ConfigError("world.camera", f"must be a SimCamera, got {type(self.camera).__name__}")
        T = np.asarray(self.world_T_base, float)
        if T.shape != (4, 4):
            raise ConfigError("world.world_T_base", f"must be 4x4, got shape {T.shape}")
        if int(self.dense_points) < 2:
            raise ConfigError("world.dense_points", f"must be >= 2, got {self.dense_points}")
        if not 0 < self.visible_fraction <= 1:
            raise ConfigError("world.visible_fraction", f"must be in (0, 1], got {self.visible_fraction}")
        for i, b in enumerate(self.boards):
            if not isinstance(b, Board):
                raise ConfigError(f"world.boards[{i}]", f"must be a sim.render.Board, got {type(b).__name__}")
        return self


# the repeated fields of tdcr.SimTruth and their kinds
_REPEATED = tuple((name, kind) for name, kind, repeated in M.SCHEMAS["SimTruth"] if repeated)


@dataclass(eq=False)          # numpy fields: compare by identity
class Truth:
    """Everything true about one frame. Field names match tdcr.messages.SimTruth (arrays here)."""

    timestamp: int
    frame_number: int
    markers_base: np.ndarray              # (K, 3) marker surface point facing the camera, robot_base
    markers_camera: np.ndarray            # (K, 3) the same, camera_color
    backbone_at_markers_base: np.ndarray  # (K, 3) backbone (= marker sphere centres), robot_base
    backbone_base: np.ndarray             # (N, 3) dense backbone, robot_base
    backbone_s: np.ndarray                # (N,) arc lengths
    q_motor: np.ndarray                   # (4,) m
    q_effective: np.ndarray               # (4,) m, after hysteresis
    tension: np.ndarray                   # (4,) N
    marker_visible: np.ndarray            # (K,) bool
    load: str
    # beyond the message
    backbone_at_markers_camera: np.ndarray = None    # (K, 3)
    base_T_camera: np.ndarray = None                 # (4, 4) camera_color -> robot_base
    marker_pixels: np.ndarray = None                 # (K, 2) projected marker centres (u, v)
    marker_visible_fraction: np.ndarray = None       # (K,) visible / unoccluded image area
    marker_centroids: np.ndarray = None              # (K, 2) centroid of the visible part, px

    def to_message(self) -> "M.SimTruth":
        msg = M.SimTruth(timestamp=int(self.timestamp), frame_number=int(self.frame_number), load=self.load)
        for name, kind in _REPEATED:
            value = getattr(self, name, None)
            if value is None:
                continue
            # one extend from a list: protobuf converts a list in C, a generator item by item
            arr = np.asarray(value).ravel()
            getattr(msg, name).extend(arr.astype(bool if kind == "bool" else float).tolist())
        return msg


@dataclass(eq=False)          # numpy fields: compare by identity
class Observation:
    t_ns: int
    color: np.ndarray        # (H, W, 3) uint8 RGB
    depth: np.ndarray        # (H, W) uint16 in camera.depth_unit_m, aligned to colour, 0 invalid
    truth: Truth
    frame: Frame             # the noiseless render (label image, per-object coverage)
    shape: Shape


class SimWorld:
    def __init__(self, config: WorldConfig | None = None, clock: Clock | None = None) -> None:
        self.config = cfg = (config or WorldConfig()).validate()
        self.clock = clock or HostClock()
        self.robot = cfg.robot
        self.load = as_load(cfg.load).validate(length=cfg.robot.length)
        self.camera = cfg.camera
        self.world_T_base = np.asarray(cfg.world_T_base, float)
        self.base_T_camera = self.camera.base_T_camera(self.world_T_base)
        self.camera_T_base = invert(self.base_T_camera)
        self.motors = MotorBank(cfg.motors, self.clock)
        self.hysteresis = TendonHysteresis(cfg.hysteresis)
        kw = {} if cfg.n_segments is None else {"n_segments": int(cfg.n_segments)}
        self.statics = StaticsModel(self.robot, self.load, self.world_T_base, **kw)
        table_z = cfg.render.table_z_m
        self._load_geom = load_geometry(self.load, self.robot, self.world_T_base, cfg.scene, table_z)
        static = np.vstack([mount_prims(self.robot, self.world_T_base, cfg.scene, table_z),
                            load_static_prims(self._load_geom, self.robot, cfg.scene, table_z)])
        self.renderer = Renderer(self.camera, cfg.render, static, seed=cfg.seed)
        # the robot's rows but for the solved points, once (the config is read here, as for the
        # statics and the static layer)
        self._robot_template = RobotTemplate(self.robot, cfg.scene)
        self.boards: list[Board] = list(cfg.boards)
        self._lock = threading.RLock()
        t0 = self.motors.oldest_ns()
        self.hysteresis.reset(self.motors.position_at(t0))
        self._t_fed = t0
        self._snaps: deque[tuple[int, TendonHysteresis]] = deque(maxlen=256)
        self._snaps.append((t0, self.hysteresis.copy()))
        self._frames = 0
        # the truth's arc lengths (markers, then the dense backbone): the same every frame
        self._marker_s = np.asarray(self.robot.marker_s, float)
        self._dense_s = np.linspace(0.0, self.robot.length, int(cfg.dense_points))
        self._truth_s = np.concatenate([self._marker_s, self._dense_s])

    # --- tendon state -----------------------------------------------------------------------
    def _integrate(self, hyst: TendonHysteresis, t_from: int, t_to: int, q_to: np.ndarray | None = None,
                   compiled: bool = True) -> None:
        """Feed hyst the motor steps in (t_from, t_to], then the position at t_to (q_to if known);
        compiled=False: by the numpy steps `_integrate_ring` equals (for tests)."""
        if q_to is not None:
            q_to = np.ascontiguousarray(q_to, np.float64)
        if compiled and q_to is not None and q_to.shape == (4,):
            m = self.motors
            with m.lock:                  # the ring is read in place: nothing integrates meanwhile
                ring, k0, k1, t0, step = m.history_ring(t_from, t_to)
                if ring.shape[1] == 4:
                    fric, out, last = hyst._fric.copy(), hyst._out.copy(), np.empty(4)
                    if _integrate_ring(ring, k0, k1, t0, step, int(t_from), int(t_to), q_to, hyst._last_motor,
                                       fric, out, last, hyst._radii, hyst._weights, hyst._backlash,
                                       hyst._no_friction):
                        hyst._fric, hyst._out, hyst._last_motor = fric, out, last
                        return
        # the numpy steps the kernel does in one call (also what raises for non-finite samples)
        times, qs = self.motors.history_between(t_from, t_to)
        q_to = self.motors.position_at(t_to) if q_to is None else q_to
        seq = np.vstack([qs[(times > t_from) & (times <= t_to)], q_to[None]])
        hyst.feed(turning_points(hyst.q_motor, seq))

    def tendon_state(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(q_motor, q_effective) at host time t_ns, hysteresis integrated in time order."""
        t_ns = int(t_ns)
        with self._lock:
            q_motor = self.motors.position_at(t_ns)
            if t_ns >= self._t_fed:
                self._integrate(self.hysteresis, self._t_fed, t_ns, q_motor)
                self._t_fed = t_ns
                self._snaps.append((t_ns, self.hysteresis.copy()))
                return q_motor, self.hysteresis.q_eff
            times = [t for t, _ in self._snaps]
            i = bisect.bisect_right(times, t_ns) - 1
            if i < 0:
                log.warning("observe(t=%d): older than the kept hysteresis snapshots; using the oldest", t_ns)
                i = 0
            t_snap, snap = self._snaps[i]
            h = snap.copy()
            if t_ns > t_snap:
                self._integrate(h, t_snap, t_ns, q_motor)
            return q_motor, h.q_eff

    def solve(self, q_motor, q_eff=None) -> Shape:
        """Shape for a tendon state, bypassing motors and hysteresis (q_eff defaults to q_motor)."""
        with self._lock:
            return self.statics.solve_displacements(q_motor if q_eff is None else q_eff)

    # --- observations -----------------------------------------------------------------------
    def set_boards(self, boards) -> None:
        with self._lock:
            self.boards = list(boards)

    def observe(self, t_ns: int) -> Observation:
        """Colour, aligned depth and truth for the instant t_ns (host clock)."""
        with self._lock:
            q_motor, q_eff = self.tendon_state(t_ns)
            shape = self.statics.solve_displacements(q_eff)
            return self._observe_shape(int(t_ns), shape, q_motor, q_eff)

    def warm(self) -> None:
        """Compile what a frame runs before the session starts: numba compiles a kernel on its
        first call (seconds on a cold cache), and the motor-ring kernel runs under the motor
        bank's lock, which the fake controller needs to answer the host. Compiled inside the
        first observe, it held the controller past the driver's 1 s handshake timeout
        ("SetRate was not acknowledged", a session that failed to start on a cold cache).
        Motors and hysteresis stay as they are (the ring kernel feeds a copy over an empty
        interval); the snapshot is the one the fake camera's warm-up rendered before."""
        with self._lock:
            t = self._t_fed
            self._integrate(self.hysteresis.copy(), t, t, self.motors.position_at(t))
            self.snapshot(np.zeros(4))

    def snapshot(self, q_motor, q_eff=None, t_ns: int = 0) -> Observation:
        """An observation of a given tendon state, leaving motors and hysteresis alone."""
        with self._lock:
            q_motor = np.asarray(q_motor, float)
            q_eff = q_motor if q_eff is None else np.asarray(q_eff, float)
            shape = self.statics.solve_displacements(q_eff)
            return self._observe_shape(int(t_ns), shape, q_motor, q_eff)

    def scene_prims(self, shape: Shape) -> tuple[np.ndarray, np.ndarray]:
        """World-frame primitive rows of the moving parts, and the row of each marker."""
        cfg = self.config
        if self._load_geom is None:
            return robot_prims(self.robot, shape, self.world_T_base, cfg.scene, template=self._robot_template)
        prims, marker_rows, att = robot_prims(self.robot, shape, self.world_T_base, cfg.scene,
                                              extra_s=[self._load_geom.attach_s], template=self._robot_template)
        prims = np.vstack([prims, load_dynamic_prims(self._load_geom, att[0], cfg.scene)])
        return prims, marker_rows

    def _observe_shape(self, t_ns: int, shape: Shape, q_motor, q_eff) -> Observation:
        prims, marker_rows = self.scene_prims(shape)
        rng = np.random.default_rng([self.config.seed & 0xFFFFFFFF, t_ns & 0x7FFFFFFFFFFFFFFF])
        # render + sensor (the rendering does not draw from rng), in one compiled call where it can
        frame, color, depth = self.renderer.render_and_sense(prims, self.boards, rng)
        truth = self._truth(t_ns, shape, q_motor, q_eff, frame, marker_rows)
        self._frames += 1
        return Observation(t_ns, color, depth, truth, frame, shape)

    def _truth(self, t_ns, shape, q_motor, q_eff, frame: Frame, marker_rows) -> Truth:
        rb = self.robot
        nm = len(self._marker_s)
        pts = shape.points_at(self._truth_s)       # one interpolation (points are per query)
        centres_b, dense_b = pts[:nm], pts[nm:]
        cTb = self.camera_T_base
        centres_c = transform(cTb, centres_b)
        # the marker surface point an RGB-D sensor measures: on the sphere, facing the camera
        surf_c, frac, cent = _truth_parts(np.ascontiguousarray(centres_c, np.float64), float(rb.marker_radius),
                                          np.ascontiguousarray(frame.stats, np.float64),
                                          np.ascontiguousarray(marker_rows, np.int64))
        surf_b = transform(self.base_T_camera, surf_c)
        dense_s = self._dense_s.copy()
        return Truth(
            timestamp=t_ns, frame_number=self._frames,
            markers_base=surf_b, markers_camera=surf_c,
            backbone_at_markers_base=centres_b,
            backbone_base=dense_b, backbone_s=dense_s,
            q_motor=np.asarray(q_motor, float).copy(), q_effective=np.asarray(q_eff, float).copy(),
            tension=np.asarray(shape.tension, float).copy(),
            marker_visible=frac >= self.config.visible_fraction,
            load=self.load.name,
            backbone_at_markers_camera=centres_c,
            base_T_camera=self.base_T_camera.copy(),
            marker_pixels=self.camera.project(centres_c),
            marker_visible_fraction=frac,
            marker_centroids=cent,
        )

    def truth_calibration(self) -> dict:
        """The camera truth calibration must recover (intrinsics, base_T_camera, depth scale, bias)."""
        return self.camera.truth(self.world_T_base)


def turning_points(q_prev: np.ndarray, seq: np.ndarray) -> np.ndarray:
    """The samples of a (T, 4) motor sequence that a rate-independent play-operator cascade
    (sim.hysteresis) needs: where some tendon reverses, and the last one. A play operator fed a
    monotone run ends where it would after its last sample alone, bit for bit (max/min and
    rounding are monotone), so dropping the rest is exact and saves ~30 updates per frame."""
    seq = np.atleast_2d(np.asarray(seq, float))
    if len(seq) <= 1:
        return seq
    return seq[_turning_keep(np.ascontiguousarray(q_prev, float), np.ascontiguousarray(seq))]


# keeps the interpreter lock: a call is a few microseconds, and a release lets any thread that
# waits for the lock take it, which can cost the frame a switch interval (5 ms) to get it back
@nb.njit(cache=True)
def _turning_keep(q_prev, seq):
    """keep[i]: after sample i some tendon's next move reverses the direction of its last
    non-zero move (the first move counts as the last one until there is one); keep[-1] always.
    One pass instead of ~15 small numpy calls a frame."""
    n, m = seq.shape
    keep = np.zeros(n, np.bool_)
    keep[n - 1] = True
    last = np.empty(m)                  # direction of each tendon's last non-zero move so far
    for j in range(m):
        last[j] = np.sign(seq[0, j] - q_prev[j])
    for i in range(n - 1):
        for j in range(m):
            d = np.sign(seq[i + 1, j] - seq[i, j])
            if last[j] * d < 0.0:
                keep[i] = True
            if d != 0.0:
                last[j] = d
    return keep


# keeps the interpreter lock: a call is a few microseconds, in place of ~15 small numpy calls
@nb.njit(cache=True, error_model="numpy")
def _truth_parts(centres_c, radius, stats, rows):
    """(marker surface points, camera frame; visible fraction; visible centroid) from the marker
    centres and their rows of the frame's coverage stats (columns: visible area, its u and v
    sums, full area). The numpy expression it equals bit for bit is in
    tests/sim/test_sim_frame_kernels.py: |c| as numpy's norm sums the squares, ((x^2 + y^2) +
    z^2); np.maximum and np.clip by their float rules."""
    n = centres_c.shape[0]
    surf = np.empty((n, 3))
    frac = np.empty(n)
    cent = np.empty((n, 2))
    for i in range(n):
        x, y, z = centres_c[i, 0], centres_c[i, 1], centres_c[i, 2]
        nrm = np.sqrt(x * x + y * y + z * z)
        for d in range(3):
            c = centres_c[i, d]
            surf[i, d] = c - radius * (c / nrm)
        r = rows[i]
        vis, full = stats[r, 0], stats[r, 3]
        if full > 0:
            f = vis / (full if full >= 1e-9 else 1e-9)                  # np.maximum(full, 1e-9)
            if f == f:                                                   # np.clip keeps NaN
                f = f if f > 0.0 else 0.0                                # (numpy's max, then min)
                f = f if f < 1.0 else 1.0
            frac[i] = f
        else:
            frac[i] = 0.0
        for d in range(2):
            cent[i, d] = stats[r, 1 + d] / vis if vis > 0 else np.nan
    return surf, frac, cent


# keeps the interpreter lock (a few microseconds a frame), like the two kernels it calls
@nb.njit(cache=True)
def _integrate_ring(ring, k0, k1, t0, step, t_from, t_to, q_to, q_prev, fric, out, last, radii, weights,
                    backlash, no_friction):
    """`SimWorld._integrate`'s numpy steps in one call: the steps k0..k1 of the motor ring whose
    times t0 + k step lie in (t_from, t_to], then q_to, thinned by `_turning_keep` against q_prev
    and fed through `sim.hysteresis._feed` into fric, out, last (in place). False, with nothing
    fed, if a sample is not finite (the numpy path raises for it)."""
    cap = ring.shape[0]
    seq = np.empty((k1 - k0 + 2, 4))
    n = 0
    for k in range(k0, k1 + 1):
        t = t0 + k * step
        if t > t_from and t <= t_to:
            r = k % cap
            for j in range(4):
                seq[n, j] = ring[r, j]
            n += 1
    for j in range(4):
        seq[n, j] = q_to[j]
    n += 1
    for i in range(n):
        for j in range(4):
            if not np.isfinite(seq[i, j]):
                return False
    seq = seq[:n]
    if n > 1:
        keep = _turning_keep(q_prev, seq)
        m = 0
        for i in range(n):
            if keep[i]:
                for j in range(4):
                    seq[m, j] = seq[i, j]
                m += 1
        seq = seq[:m]
    _feed(seq, fric, out, radii, weights, backlash, no_friction, last)
    return True


def with_load(config: WorldConfig, load: str | Load) -> WorldConfig:
    return dataclasses.replace(config, load=load)


__all__ = ["WorldConfig", "SimWorld", "Observation", "Truth", "with_load", "turning_points"]
