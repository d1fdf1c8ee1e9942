"""The compiled twins of SimWorld.observe's numpy steps: the same bits as the numpy expressions
they replace (tests/sim/render_reference.py checks whole worlds against an older tree)."""

import numpy as np

from sim.statics import Shape
from sim.world import _truth_parts


def _truth_parts_np(centres_c: np.ndarray, radius: float, st: np.ndarray):
    """The numpy reference of sim.world._truth_parts (st: the markers' rows of the stats)."""
    view = centres_c / np.linalg.norm(centres_c, axis=1, keepdims=True)
    surf_c = centres_c - radius * view
    full = st[:, 3]
    vis_area = st[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(full > 0, np.clip(vis_area / np.maximum(full, 1e-9), 0, 1), 0.0)
        cent = np.where(vis_area[:, None] > 0, st[:, 1:3] / vis_area[:, None], np.nan)
    return surf_c, frac, cent


def _bits(a) -> np.ndarray:
    return np.ascontiguousarray(a, np.float64).view(np.int64)


def test_points_at_kernel_is_the_numpy_hermite_bit_for_bit():
    rng = np.random.default_rng(3)
    for _ in range(300):
        n = int(rng.integers(3, 40))
        s = np.linspace(0.0, rng.uniform(0.05, 1.0), n)
        p = rng.standard_normal((n, 3)) * 10.0 ** int(rng.integers(-6, 3))
        R = rng.standard_normal((n, 3, 3))
        shape = Shape(s=s, p=p, R=R, tension=np.zeros(4))
        q = rng.uniform(0.0, s[-1], int(rng.integers(1, 60)))
        q[0] = s[-1]                                   # the last node (k clipped to n - 2)
        _, k, _, (h, c0, c1, c2, c3) = shape._lookup(q)
        ref = c0 * p[k] + c1 * (R[k, :, 2] * h) + c2 * p[k + 1] + c3 * (R[k + 1, :, 2] * h)
        np.testing.assert_array_equal(_bits(shape.points_at(q)), _bits(ref))
    # non-float arrays are taken as float64: the same result as float ones
    si = Shape(s=s, p=np.round(p * 1e3).astype(np.int64), R=R, tension=np.zeros(4))
    sf = Shape(s=s, p=np.round(p * 1e3), R=R, tension=np.zeros(4))
    np.testing.assert_array_equal(si.points_at(q), sf.points_at(q))


def test_truth_parts_kernel_is_the_numpy_expression_bit_for_bit():
    rng = np.random.default_rng(5)
    for t in range(500):
        n = int(rng.integers(1, 9))
        c = rng.standard_normal((n, 3)) * 10.0 ** int(rng.integers(-4, 2))
        c[:, 2] += rng.uniform(0.0, 1.0)
        st = rng.uniform(0.0, 500.0, (n + 10, 5))
        st[:, 1:3] *= 300.0
        m = rng.random((n + 10, 5))
        st[m < 0.15] = 0.0                             # nothing visible / no footprint
        st[m > 0.97] = rng.uniform(0.0, 1e-9)          # below np.maximum's floor
        if t % 7 == 0:
            st[0, 3] = np.nan
        if t % 11 == 0:
            st[1, 0] = np.nan
        rows = rng.permutation(n + 10)[:n].astype(np.int64)
        if t % 5 == 0:
            rows[0] = 0
        if t % 17 == 0:
            c[0] = 0.0                                 # 0 / 0: NaN surface point
        got = _truth_parts(c, 0.003, st, rows)
        with np.errstate(all="ignore"):
            ref = _truth_parts_np(c, 0.003, st[rows])
        for a, b in zip(got, ref):
            np.testing.assert_array_equal(_bits(a), _bits(b))


def test_integrate_kernel_feeds_the_same_hysteresis_as_the_numpy_steps():
    from sim.hysteresis import HysteresisConfig
    from sim.world import SimWorld, WorldConfig
    from tdcr.clock import ManualClock

    clock = ManualClock(t0=10**18)
    hyst = HysteresisConfig(backlash_m=(4e-4, 2e-4, 0.0, 1e-4), friction_m=(6e-4, 0.0, 3e-4, 2e-4))
    w = SimWorld(WorldConfig(load="free", hysteresis=hyst), clock)
    rng = np.random.default_rng(2)
    fast, slow = w.hysteresis.copy(), w.hysteresis.copy()
    t = clock.now_ns()
    for i in range(60):
        w.motors.command(rng.uniform(-0.01, 0.01, 4), max_speed=float(rng.uniform(0.005, 0.02)))
        clock.sleep(float(rng.uniform(0.001, 0.05)))
        t_to = clock.now_ns() - int(rng.integers(0, 2_000_000))   # between steps, or on one
        t_to = max(t_to, t)
        q_to = w.motors.position_at(t_to)
        w._integrate(fast, t, t_to, q_to)                 # the compiled path
        w._integrate(slow, t, t_to, q_to, compiled=False)
        for name in ("_fric", "_out", "_last_motor"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
        t = t_to
    assert np.any(fast._out != 0.0)


def test_warm_runs_the_ring_kernel_with_a_frames_types_and_leaves_the_world_alone(monkeypatch):
    # the ring kernel runs under the motor bank's lock: compiled there on a session's first
    # frame, it kept the fake controller from answering the driver's handshake
    import numba

    import sim.world as world
    from tdcr.clock import ManualClock

    calls = []
    kernel = world._integrate_ring

    def spy(*args):
        calls.append(tuple(numba.typeof(a) for a in args))
        return kernel(*args)
    monkeypatch.setattr(world, "_integrate_ring", spy)

    def run(warm):
        calls.clear()
        clock = ManualClock(t0=10**18)
        w = world.SimWorld(world.WorldConfig(load="fe1", seed=5), clock)
        if warm:
            w.warm()
        else:
            w.snapshot(np.zeros(4))                      # the fake camera's warm-up before warm()
        w.motors.command(np.array([0.004, -0.004, 0.002, -0.002]), max_speed=0.01)
        clock.sleep(0.2)
        return w.observe(clock.now_ns()), list(calls)

    (warmed, warm_calls), (cold, _) = run(True), run(False)
    # warm(), then the frame: one signature
    assert len(warm_calls) == 2 and warm_calls[0] == warm_calls[1], warm_calls
    np.testing.assert_array_equal(warmed.color, cold.color)
    np.testing.assert_array_equal(warmed.depth, cold.depth)
    assert warmed.truth.to_message().SerializeToString() == cold.truth.to_message().SerializeToString()


def test_load_rows_kernel_is_the_numpy_steps_bit_for_bit():
    from tdcr.loads import LOAD_PRESETS, Load
    from tdcr.robot import RobotConfig
    from sim.scene import SceneStyle, load_dynamic_prims, load_geometry

    rb, style = RobotConfig(), SceneStyle()
    rng = np.random.default_rng(4)
    loads = [LOAD_PRESETS[n] for n in ("fe1", "fe2", "fe3")] + [Load("down", 0.01, (0.0, 0.0, -1.0))]
    pulleys = set()
    for load in loads:
        g = load_geometry(load, rb, np.eye(4), style, -0.02)
        pulleys.add(g.has_pulley)
        for _ in range(50):
            att = g.attach_rest + rng.normal(0.0, 0.02, 3)
            got = load_dynamic_prims(g, att, style)
            ref = load_dynamic_prims(g, att, style, compiled=False)
            assert got.flags.writeable
            np.testing.assert_array_equal(_bits(got), _bits(ref))
    assert pulleys == {True, False}
