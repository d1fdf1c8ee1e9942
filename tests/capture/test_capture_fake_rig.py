"""The daemon on the real fake devices and drivers: FakeD435 (librealsense software_device) under
RealSenseCamera, FakeController (pty firmware emulator) under SerialController, both on one clock
with a real sim MotorBank, so the frame sync is checked against the true motor state."""


import numpy as np
import pytest

from capture.daemon import SessionConfig, record
from capture.pacing import PacedClock
from capture.sim_rig import make_fake_rig
from tdcr import messages as M
from tdcr.clock import HostClock
from tdcr.recording import scan

from fixtures.capture_standins import MotorWorld

CPM = 200_000.0


def _session(tmp, clock, **kw):
    cfg = SessionConfig(program="programs/smoke.yaml", out_dir=str(tmp), min_free_mb=1.0, status=False,
                        fast=clock.factor > 1, **kw)
    world = MotorWorld(clock)
    rig = make_fake_rig(cfg, clock, world=world)
    summary = record(cfg, rig)
    summary.rig = rig
    return summary, world


@pytest.fixture(scope="module")
def fast(tmp_path_factory):
    s, world = _session(tmp_path_factory.mktemp("fast"), PacedClock(3.0))
    return s, world, *scan(s.path)


def test_fast_session_counts(fast):
    s, world, rec, msgs = fast
    assert s.clock_factor == 3.0
    # the paced clock waits for the renderer and the daemon: every frame exposed in the window
    # is written, none lost
    assert s.dropped_frames == 0 and s.frame_gaps == 0, s
    assert abs(s.frames - s.duration_s * 30) <= 1
    drops = sum(int(m.proto.message.split()[2]) if "camera lost" in m.proto.message else 1
                for m in msgs if m.topic == M.TOPIC_EVENTS and m.proto.name == "frame_drop")
    assert drops == s.dropped_frames
    assert rec.counts[M.TOPIC_FRAME_SYNC] == rec.counts[M.TOPIC_COLOR] == s.frames
    assert rec.counts[M.TOPIC_SIM_TRUTH] == s.frames
    assert 450 < s.encoder_rate_hz < 550
    # the simulated devices' own threads are measured apart from the daemon's
    assert set(s.sim_thread_cpu_s) == {"fake-d435", "fake-controller"}
    assert all(v > 0 for v in s.sim_thread_cpu_s.values())
    assert not set(s.sim_thread_cpu_s) & set(s.thread_cpu_s)
    by_topic = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m.log_time)
    assert all(all(b > a for a, b in zip(ts, ts[1:])) for ts in by_topic.values())


def _sync_errors(fast, at_true_mid: bool):
    """Per frame |q_sync - q_true| and the 0.5 ms-of-motion bound (+ 2 encoder counts for
    quantisation and noise). q_true: the motors at the frame's true mid-exposure (the fake
    camera's truth), or at the frame's timestamp as the camera driver estimated it."""
    s, world, rec, msgs = fast
    fake_cam = s.rig.sim.camera
    errs, bounds, moving = [], [], 0
    for m in msgs:
        if m.topic != M.TOPIC_FRAME_SYNC:
            continue
        fs = m.proto
        ft = fake_cam.frame_truth(fs.frame_number)
        if ft is None or fs.flags & ~M.SYNC_FLAGS["FRAME_DROP_BEFORE"]:
            continue                    # flagged frames say their q is not trustworthy
        t = ft.host_mid_ns if at_true_mid else fs.timestamp
        q_true = world.motors.position_at(t)
        if at_true_mid:
            assert np.allclose(q_true, ft.truth["q_motor"], atol=1e-12)
        speed = np.abs(world.motors.position_at(t + 250_000) - world.motors.position_at(t - 250_000)) / 0.5e-3
        moving += bool(speed.max() > 1e-3)
        errs.append(np.abs(np.array(fs.q) - q_true))
        bounds.append(0.5e-3 * speed + 2.0 / CPM)
    assert len(errs) >= 0.95 * s.frames and moving > len(errs) / 4   # (almost) no frame flagged
    return np.array(errs), np.array(bounds)


def _worst(errs, bounds):
    over = (errs - bounds).max(axis=1)
    i = int(np.argmax(over))
    return f"{int(np.sum(over > 0))} of {len(over)} frames over; worst #{i}: err {errs[i]} bound {bounds[i]}"


def test_interpolated_state_matches_motor_state_at_frame_time(fast):
    """Encoder side: controller clock mapping + bracketing interpolation at the frame's time."""
    errs, bounds = _sync_errors(fast, at_true_mid=False)
    assert np.all(errs <= bounds), _worst(errs, bounds)


def test_interpolated_state_matches_true_motor_state_at_true_mid_exposure(fast):
    """Both sides: the camera's mid-exposure estimate and the encoder mapping, against the truth
    the pipeline did not see (the fake camera's true mid-exposure, the motors' true state)."""
    errs, bounds = _sync_errors(fast, at_true_mid=True)
    assert np.all(errs <= bounds), _worst(errs, bounds)


def test_real_time_30fps_drops_no_frame(tmp_path):
    s, _ = _session(tmp_path, HostClock())
    assert s.dropped_frames == 0 and s.frame_gaps == 0, (s.dropped_camera, s.dropped_queue,
                                                         s.rig.sim.camera.stats, s.rig.camera.stats)
    assert abs(s.frames - s.duration_s * 30) <= 4


def test_commands_are_logged_with_the_controllers_answer(fast):
    s, world, rec, msgs = fast
    cmds = [m.proto for m in msgs if m.topic == M.TOPIC_TENDON_COMMAND]
    moves = [c for c in cmds if c.kind == "position"]
    assert len(moves) == s.commands and moves
    # the firmware emulator acknowledges every Move it takes; none was refused or unanswered
    assert all(c.acked and not c.error for c in moves), [c for c in moves if not c.acked][:3]
    assert len({c.seq for c in moves}) == len(moves)
    assert cmds[-1].kind == "stop" and cmds[-1].seq and cmds[-1].acked


def test_session_leaves_the_heap_it_started_with_out_of_its_collections(tmp_path):
    """A full collection visits every tracked object with all threads paused (~0.1-0.4 s in a
    process that has imported torch): the objects alive before the session are frozen while it
    runs, and given back to the collector after."""
    import gc
    cfg = SessionConfig(program="programs/smoke.yaml", out_dir=str(tmp_path), min_free_mb=1.0, status=False,
                        fast=True, duration_s=1.0)
    clock = PacedClock(3.0)
    rig = make_fake_rig(cfg, clock, world=MotorWorld(clock))
    seen = []
    rig.on_open.append(lambda: seen.append(gc.get_freeze_count()))
    record(cfg, rig)
    assert seen and seen[0] > 10_000
    assert gc.get_freeze_count() == 0
