"""SimWorld: truth consistency, determinism, motors -> hysteresis -> shape in time order, threads."""

import threading

import numpy as np
import pytest

from sim.camera import CameraConfigError, SimCamera
from sim.checks import bend_to_q
from sim.hysteresis import HysteresisConfig
from sim.render import LABEL_MARKER0
from sim.scene import SceneStyle
from sim.world import SimWorld, WorldConfig
from tdcr import messages as M
from tdcr.clock import ManualClock
from tdcr.robot import ConfigError, RobotConfig
from tdcr.transforms import invert, transform


@pytest.fixture(scope="module")
def world():
    return SimWorld(WorldConfig(load="fe1", seed=5), ManualClock())


def test_truth_is_consistent(world):
    q = bend_to_q(world.robot, np.radians(35), np.radians(120))
    obs = world.snapshot(q, t_ns=123)
    tr = obs.truth
    rb = world.robot
    K = len(rb.marker_s)
    assert obs.color.shape == (480, 640, 3) and obs.color.dtype == np.uint8
    assert obs.depth.shape == (480, 640) and obs.depth.dtype == np.uint16
    shape = world.solve(q)
    np.testing.assert_allclose(tr.backbone_at_markers_base, shape.points_at(rb.marker_s), atol=1e-9)
    np.testing.assert_allclose(tr.backbone_base[-1], shape.tip, atol=1e-9)
    assert tr.backbone_s[-1] == pytest.approx(rb.length)
    # marker surface points: on the sphere, facing the camera, in both frames
    cTb = invert(tr.base_T_camera)
    np.testing.assert_allclose(transform(cTb, tr.markers_base), tr.markers_camera, atol=1e-12)
    centres_c = transform(cTb, tr.backbone_at_markers_base)
    np.testing.assert_allclose(np.linalg.norm(tr.markers_camera - centres_c, axis=1), rb.marker_radius, rtol=1e-9)
    assert np.all(np.linalg.norm(tr.markers_camera, axis=1) < np.linalg.norm(centres_c, axis=1))
    np.testing.assert_allclose(tr.base_T_camera, world.camera.world_T_camera, atol=1e-12)  # base at world origin
    np.testing.assert_allclose(tr.q_effective, q)
    assert tr.tension.shape == (4,) and tr.load == "fe1"
    # the depth image agrees with the truth where a marker is seen: the sphere's front surface
    for k in range(K):
        if tr.marker_visible_fraction[k] < 0.5:
            continue
        u, v = np.round(tr.marker_pixels[k]).astype(int)
        # only pixels where the marker itself is the nearest surface (a tendon may cross it)
        mine = obs.frame.labels()[v - 1:v + 2, u - 1:u + 2] == LABEL_MARKER0 + k
        z = obs.depth[v - 1:v + 2, u - 1:u + 2].astype(float) * world.camera.depth_unit_m
        z = z[(z > 0) & mine]
        if z.size:
            assert np.median(z) == pytest.approx(tr.markers_camera[k, 2], abs=0.003)
    msg = tr.to_message()
    assert isinstance(msg, M.SimTruth)
    assert len(msg.markers_base) == 3 * K and len(msg.marker_visible) == K
    assert len(msg.backbone_base) == 3 * len(tr.backbone_s)
    assert msg.load == "fe1" and msg.timestamp == 123
    np.testing.assert_allclose(np.array(msg.base_T_camera).reshape(4, 4), tr.base_T_camera)
    assert len(msg.marker_visible_fraction) == K


def test_world_markers_unoccluded_centroids_within_half_pixel():
    """On a robot whose markers are free of disks and tendons, every visible marker's rendered
    centroid sits on the projection of its true centre."""
    rb = RobotConfig(n_disks=1, marker_s=(0.02, 0.04, 0.06, 0.08, 0.095), marker_radius=0.0025)
    w = SimWorld(WorldConfig(robot=rb, scene=SceneStyle(tendons=False), load="free"), ManualClock())
    checked = 0
    for th, ph in [(0, 0), (40, 90), (55, 200), (30, 300)]:
        tr = w.snapshot(bend_to_q(rb, np.radians(th), np.radians(ph))).truth
        for k in np.flatnonzero(tr.marker_visible):
            assert np.linalg.norm(tr.marker_centroids[k] - tr.marker_pixels[k]) < 0.5
            checked += 1
    assert checked >= 15


def test_whole_robot_in_view_over_workspace():
    """+-60 deg in every direction, every load: backbone and markers inside the image."""
    cam = SimCamera()
    rb = RobotConfig()
    for load in ("free", "fe1", "fe2", "fe3"):
        w = SimWorld(WorldConfig(load=load, camera=cam), ManualClock())
        for ph in np.radians(np.arange(0, 360, 45)):
            shape = w.solve(bend_to_q(rb, np.radians(60), ph))
            pts = transform(w.camera_T_base, shape.points_at(np.linspace(0, rb.length, 21)))
            uv = cam.project(pts)
            margin = cam.fx * rb.disk_radius / pts[:, 2]
            assert np.all(uv[:, 0] - margin > 0) and np.all(uv[:, 0] + margin < cam.width)
            assert np.all(uv[:, 1] - margin > 0) and np.all(uv[:, 1] + margin < cam.height)


def test_deterministic_with_seed():
    clock = ManualClock()
    a = SimWorld(WorldConfig(load="fe2", seed=11), clock)
    b = SimWorld(WorldConfig(load="fe2", seed=11), clock)
    c = SimWorld(WorldConfig(load="fe2", seed=12), clock)
    q = bend_to_q(a.robot, np.radians(20), 1.0)
    oa, ob, oc = (w.snapshot(q, t_ns=10**9) for w in (a, b, c))
    assert np.array_equal(oa.color, ob.color) and np.array_equal(oa.depth, ob.depth)
    assert not np.array_equal(oa.color, oc.color) and not np.array_equal(oa.depth, oc.depth)
    # a different instant gets different sensor noise, the same instant the same
    assert not np.array_equal(a.snapshot(q, t_ns=2 * 10**9).depth, oa.depth)
    assert np.array_equal(a.snapshot(q, t_ns=10**9).depth, oa.depth)


def _sweep(world, clock, targets, dt_s=0.25):
    out = []
    for tgt in targets:
        world.motors.command(tgt)
        clock.sleep(dt_s)
        out.append(world.tendon_state(clock.now_ns()))
    return out


def test_motors_hysteresis_time_order():
    clock = ManualClock()
    w = SimWorld(WorldConfig(seed=1), clock)
    rb = w.robot
    up = [bend_to_q(rb, np.radians(a), 0.0) for a in (10, 20, 30, 40)]
    states = _sweep(w, clock, up + up[-2::-1])
    qm = np.array([s[0] for s in states])
    qe = np.array([s[1] for s in states])
    np.testing.assert_allclose(qm, np.array(up + up[-2::-1]), atol=1e-9)   # motors settled at targets
    # same motor reading on the way up and down, different effective displacement
    assert np.allclose(qm[2], qm[4]) and np.abs(qe[2] - qe[4]).max() > 1e-4
    # observe() reports exactly the state at its instant
    t = clock.now_ns()
    obs = w.observe(t)
    np.testing.assert_allclose(obs.truth.q_motor, w.motors.position_at(t))
    np.testing.assert_allclose(obs.truth.q_effective, qe[-1], atol=1e-12)
    # no hysteresis: effective = motor
    c2 = ManualClock()
    w0 = SimWorld(WorldConfig(hysteresis=HysteresisConfig.zero()), c2)
    for qm_i, qe_i in _sweep(w0, c2, up + up[-2::-1]):
        np.testing.assert_allclose(qe_i, qm_i, atol=1e-12)


def test_out_of_order_observation_does_not_rewind_state():
    def run(with_late: bool):
        clock = ManualClock()
        w = SimWorld(WorldConfig(seed=2), clock)
        q = bend_to_q(w.robot, np.radians(30), 0.5)
        w.motors.command(q)
        clock.sleep(0.3)
        t1 = clock.now_ns()
        w.tendon_state(t1)
        w.motors.command(q * 0.3)
        clock.sleep(0.3)
        t2 = clock.now_ns()
        a = w.tendon_state(t2)[1]
        late = w.tendon_state(t1 + 10_000_000)[1] if with_late else None
        w.motors.command(q * 0.6)
        clock.sleep(0.3)
        return a, late, w.tendon_state(clock.now_ns())[1]

    a1, late, b1 = run(True)
    a2, _, b2 = run(False)
    np.testing.assert_allclose(b1, b2, atol=1e-15)
    assert not np.allclose(late, a1)                     # the late frame saw the older state


def test_threads_observe_while_motors_move():
    clock = ManualClock()
    w = SimWorld(WorldConfig(seed=3), clock)
    errors = []
    q = bend_to_q(w.robot, np.radians(25), 2.0)

    def cam():
        try:
            for i in range(4):
                w.observe(clock.now_ns())
        except Exception as exc:   # pragma: no cover - reported below
            errors.append(exc)

    def ctrl():
        try:
            for i in range(50):
                w.motors.command(q * (i % 5) / 4)
                clock.sleep(0.01)
                w.motors.position_at(clock.now_ns())
        except Exception as exc:   # pragma: no cover
            errors.append(exc)

    ts = [threading.Thread(target=cam), threading.Thread(target=ctrl)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    assert not errors


@pytest.mark.parametrize("kw, field, exc", [
    ({"load": "fe9"}, "load", ConfigError),
    ({"visible_fraction": 0}, "visible_fraction", ConfigError),
    ({"dense_points": 1}, "dense_points", ConfigError),
])
def test_bad_world_config_is_named(kw, field, exc):
    with pytest.raises(exc, match=field):
        WorldConfig(**kw).validate()


def test_bad_camera_and_robot_are_named():
    with pytest.raises(CameraConfigError, match="fx"):
        SimCamera(fx=-1.0)
    with pytest.raises(CameraConfigError, match="dist"):
        SimCamera(dist=(0.1, 0.0))
    with pytest.raises(ConfigError, match="robot.length"):
        WorldConfig(robot=RobotConfig(length=-0.1)).validate()
    with pytest.raises(ConfigError, match="marker_s"):
        WorldConfig(robot=RobotConfig(marker_s=(0.0, 0.2))).validate()


def test_preview_cli_writes_png_and_names_bad_load(tmp_path, capsys):
    import cv2

    from sim.cli import main

    out = tmp_path / "p.png"
    assert main(["preview", "--load", "fe1", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] == 480 and img.shape[1] > 1200   # colour | depth
    assert main(["preview", "--load", "fe7", "--out", str(tmp_path / "x.png")]) == 2
    assert "fe7" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_turning_points_feed_hysteresis_exactly():
    """Feeding only the reversal samples gives the hysteresis state of feeding every sample."""
    from sim.hysteresis import TendonHysteresis
    from sim.world import turning_points
    rng = np.random.default_rng(4)
    for trial in range(20):
        full = TendonHysteresis(HysteresisConfig())
        short = TendonHysteresis(HysteresisConfig())
        n_kept = n_all = 0
        for _ in range(15):
            # ramps with plateaus and reversals, a few 1 kHz steps of 0..0.2 mm each
            steps = rng.choice([-1.0, 0.0, 1.0], size=(1, 4)) * rng.uniform(0, 2e-4, (rng.integers(1, 40), 4))
            steps[rng.random(len(steps)) < 0.2] *= -1
            seq = full.q_motor + np.cumsum(steps, axis=0)
            kept = turning_points(short.q_motor, seq)
            for q in seq:
                full.update(q)
            for q in kept:
                short.update(q)
            n_kept += len(kept)
            n_all += len(seq)
            assert np.array_equal(full.q_eff, short.q_eff) and np.array_equal(full._fric, short._fric)
        assert n_kept < n_all


def test_truth_message_equals_field_by_field_build(world):
    """to_message extends each repeated field from one list; the bytes must equal a message
    built value by value (the plain way), NaN centroids and bools included."""
    tr = world.snapshot(bend_to_q(world.robot, np.radians(50), 2.5), t_ns=77).truth
    want = M.SimTruth(timestamp=77, frame_number=int(tr.frame_number), load=tr.load)
    for name, kind, repeated in M.SCHEMAS["SimTruth"]:
        value = getattr(tr, name, None)
        if repeated and value is not None:
            conv = bool if kind == "bool" else float
            for x in np.asarray(value).ravel():
                getattr(want, name).append(conv(x))
    got = tr.to_message()
    assert got.SerializeToString() == want.SerializeToString()
    assert len(got.marker_visible) == len(world.robot.marker_s) and len(got.base_T_camera) == 16


def test_shape_points_equal_plain_hermite(world):
    """Shape.points_at memoises its segment search and basis per query set: repeated and mixed
    queries give the plain cubic Hermite formula's points bit for bit, and a query off the
    backbone is still refused."""
    shape = world.solve(bend_to_q(world.robot, np.radians(40), 1.0))
    s = shape.s
    for sq in (np.asarray(world.robot.marker_s, float), np.linspace(0, shape.length, 41),
               np.array([0.0, shape.length, s[3], 0.5 * (s[3] + s[4])])):
        for _ in range(2):                                   # a miss, then a hit of the memo
            got = shape.points_at(sq)
            k = np.clip(np.searchsorted(s, sq, side="right") - 1, 0, len(s) - 2)
            h = (s[k + 1] - s[k])[:, None]
            t = ((sq - s[k]) / (s[k + 1] - s[k]))[:, None]
            m0, m1 = shape.R[k, :, 2] * h, shape.R[k + 1, :, 2] * h
            t2, t3 = t * t, t * t * t
            want = ((2 * t3 - 3 * t2 + 1) * shape.p[k] + (t3 - 2 * t2 + t) * m0
                    + (-2 * t3 + 3 * t2) * shape.p[k + 1] + (t3 - t2) * m1)
            assert np.array_equal(got, want)
    with pytest.raises(ValueError, match="outside"):
        shape.points_at([shape.length + 1e-3])


def test_turning_points_equal_the_array_formulation():
    """The compiled turning-point pass keeps exactly the samples of the plain array version
    (direction of each tendon's last move, carried forward, against its next move)."""
    from sim.world import turning_points

    def plain(q_prev, seq):
        d = np.sign(np.diff(np.vstack([q_prev[None], seq]), axis=0))
        last = np.maximum.accumulate(np.where(d != 0, np.arange(len(d))[:, None], 0), axis=0)
        d_ff = np.take_along_axis(d, last, axis=0)
        keep = np.zeros(len(seq), bool)
        keep[:-1] = (d_ff[:-1] * d[1:] < 0).any(axis=1)
        keep[-1] = True
        return seq[keep]

    rng = np.random.default_rng(9)
    for trial in range(200):
        n = int(rng.integers(1, 30))
        steps = rng.choice([-1.0, 0.0, 0.0, 1.0], size=(n, 4)) * rng.uniform(0, 1e-4, (n, 4))
        q_prev = rng.uniform(-1e-3, 1e-3, 4)
        seq = q_prev + np.cumsum(steps, axis=0)
        assert np.array_equal(turning_points(q_prev, seq), plain(q_prev, seq))
