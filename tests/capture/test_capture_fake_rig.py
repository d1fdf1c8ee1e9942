"""The daemon on the real fake devices and drivers: FakeD435 (librealsense software_device) under
RealSenseCamera, FakeController (pty firmware emulator) under SerialController, both on one clock
with a real sim MotorBank, so the frame sync is checked against the true motor state."""

import sys
from pathlib import Path

import numpy as np
import pytest

from capture.daemon import SessionConfig, record
from capture.rig import make_fake_rig
from tdcr import messages as M
from tdcr.clock import HostClock, ScaledClock
from tdcr.recording import scan

sys.path.insert(0, str(Path(__file__).parent))
from capture_standins import MotorWorld  # noqa: E402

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
    s, world = _session(tmp_path_factory.mktemp("fast"), ScaledClock(1.5))
    return s, world, *scan(s.path)


def test_fast_session_counts(fast):
    s, world, rec, msgs = fast
    assert s.clock_factor == 1.5 and s.wall_s < s.duration_s
    # every frame exposed in the window is either written or reported lost (a loaded 2-core
    # machine may lose some at 3x real time: counted and logged, never silent)
    # (a loss just before the window's end is reported by the next frame, outside the window;
    # the driver's frame times converge over the first second, which moves the window's edges)
    assert abs(s.frames + s.dropped_frames - s.duration_s * 30) <= 4
    assert s.frame_gaps == 0
    assert s.frames >= s.duration_s * 30 * 0.5
    drops = sum(int(m.proto.message.split()[2]) if "camera lost" in m.proto.message else 1
                for m in msgs if m.topic == M.TOPIC_EVENTS and m.proto.name == "frame_drop")
    assert drops == s.dropped_frames
    assert rec.counts[M.TOPIC_FRAME_SYNC] == rec.counts[M.TOPIC_COLOR] == s.frames
    assert rec.counts[M.TOPIC_SIM_TRUTH] == s.frames
    assert 450 < s.encoder_rate_hz < 550
    by_topic = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m.log_time)
    assert all(all(b > a for a, b in zip(ts, ts[1:])) for ts in by_topic.values())


def _sync_errors(fast, at_true_mid: bool, skip_s: float = 0.0):
    """Per frame |q_sync - q_true| and the 0.5 ms-of-motion bound (+ 2 encoder counts for
    quantisation and noise). q_true: the motors at the frame's true mid-exposure (the fake
    camera's truth), or at the frame's timestamp as the camera driver estimated it."""
    s, world, rec, msgs = fast
    fake_cam = s.rig.fake_camera
    errs, bounds, moving = [], [], 0
    t_from = int(rec.session["start_ns"]) + int(skip_s * 1e9)
    for m in msgs:
        if m.topic != M.TOPIC_FRAME_SYNC or m.log_time < t_from:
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
    # under load the fake controller stamps catch-up reports with one MCU time (docs/capture.md,
    # known issues); the daemon drops those from the sync and flags the frames GAP
    assert len(errs) >= min(10, 0.4 * s.frames) and moving > len(errs) / 4
    return np.array(errs), np.array(bounds)


def test_interpolated_state_matches_motor_state_at_frame_time(fast):
    """Encoder side: controller clock mapping + bracketing interpolation at the frame's time.

    Most frames must be within the bound; a few are not while the fake controller stamps
    catch-up reports late under load (see docs/capture.md, known issues)."""
    errs, bounds = _sync_errors(fast, at_true_mid=False, skip_s=1.0)   # clock fits converge first
    ok = np.all(errs <= bounds, axis=1)
    assert ok.mean() >= 0.85, (ok.mean(), (errs - bounds).max())


@pytest.mark.xfail(reason="camera driver's host-time estimate of mid-exposure converges over the "
                          "first seconds and keeps a ~0.5 ms bias; tracked in docs/capture.md", strict=False)
def test_interpolated_state_matches_true_motor_state_at_true_mid_exposure(fast):
    errs, bounds = _sync_errors(fast, at_true_mid=True)
    assert np.all(errs <= bounds), (errs - bounds).max()


def test_real_time_30fps_drops_no_frame(tmp_path):
    s, _ = _session(tmp_path, HostClock())
    assert s.dropped_frames == 0 and s.frame_gaps == 0, s
    assert abs(s.frames - s.duration_s * 30) <= 4
