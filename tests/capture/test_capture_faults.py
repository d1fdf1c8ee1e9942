"""Devices disappearing mid-session on the real fakes: the gap is in /rig/events, the session goes on."""

import threading

from capture.daemon import SessionConfig, record
from capture.sim_rig import make_fake_rig
from tdcr import messages as M
from tdcr.clock import ScaledClock
from tdcr.recording import scan

from fixtures.capture_standins import MotorWorld


def test_camera_and_controller_unplugged_and_back(tmp_path):
    clock = ScaledClock(1.5)
    cfg = SessionConfig(program="programs/smoke.yaml", out_dir=str(tmp_path), min_free_mb=1.0, status=False,
                        fast=True, duration_s=5.0, gap_after_s=0.3,
                        settle_s=0.0, settle_max_s=0.0)   # the faults are timed from the devices' opening
    rig = make_fake_rig(cfg, clock, world=MotorWorld(clock))

    def faults():
        clock.sleep(1.2)
        rig.sim.camera.disappear(0.8)
        clock.sleep(1.6)
        rig.sim.controller.unplug(0.6)
    t = threading.Thread(target=faults, daemon=True)
    rig.on_open.append(t.start)
    s = record(cfg, rig)
    assert s.stop_reason == "duration reached"
    rec, msgs = scan(s.path)
    assert not rec.truncated
    names = [m.proto.name for m in msgs if m.topic == M.TOPIC_EVENTS]
    assert "camera_gap" in names and "camera_back" in names, names
    assert "controller_disconnected" in names and "controller_reconnected" in names, names
    assert names.index("camera_gap") < names.index("camera_back")
    # frames on both sides of the camera gap, frame sync for each
    frames = [m.log_time for m in msgs if m.topic == M.TOPIC_COLOR]
    gaps = [(b - a) / 1e9 for a, b in zip(frames, frames[1:])]
    assert max(gaps) > 0.5 and frames[-1] - frames[0] > 4.0e9
    assert rec.counts[M.TOPIC_FRAME_SYNC] == len(frames)


def test_fast_session_whose_controller_is_gone_for_good_ends_at_once(tmp_path, monkeypatch):
    """Stopping releases every wait: the fake camera's paced clock no longer waits for a daemon
    that stopped reading, and frames no longer wait for encoder reports that cannot come; the
    writer is closed only once the threads that write to it have ended."""
    import time

    from capture import writer as W
    from capture.pacing import PacedClock

    alive_at_close = []
    real_close = W.RecordingWriter.close

    def close(self):
        alive_at_close.extend(t.name for t in threading.enumerate() if t.name.startswith("cap-"))
        return real_close(self)
    monkeypatch.setattr(W.RecordingWriter, "close", close)
    clock = PacedClock(8.0)
    cfg = SessionConfig(program="programs/smoke.yaml", out_dir=str(tmp_path), min_free_mb=1.0, status=False,
                        fast=True, duration_s=30.0, device_timeout_s=2.0, settle_s=0.0, settle_max_s=0.0)
    rig = make_fake_rig(cfg, clock, world=MotorWorld(clock))
    unplugged = []

    def unplug_for_good():
        clock.sleep(1.0)
        unplugged.append(time.monotonic())
        rig.sim.controller.disconnect()
    rig.on_open.append(lambda: threading.Thread(target=unplug_for_good, daemon=True).start())
    s = record(cfg, rig)
    ended = time.monotonic()
    assert s.stop_reason == "controller lost"
    # 2 s of simulated time at up to 8x to notice, then the threads end; it took 36-40 s when
    # the clock stood at the fake camera's undelivered frames
    assert ended - unplugged[0] < 6.0, ended - unplugged[0]
    assert alive_at_close == []
    rec, msgs = scan(s.path)
    assert not rec.truncated and rec.counts[M.TOPIC_FRAME_SYNC] == s.frames > 0


def test_a_session_whose_controller_is_in_estop_ends_with_that_reason(tmp_path):
    from capture.cli import EARLY

    clock = ScaledClock(1.5)
    cfg = SessionConfig(program="programs/smoke.yaml", out_dir=str(tmp_path), min_free_mb=1.0, status=False,
                        fast=True, duration_s=5.0, settle_s=0.0, settle_max_s=0.0)
    rig = make_fake_rig(cfg, clock, world=MotorWorld(clock))

    def estop():
        clock.sleep(1.0)
        rig.sim.controller.press_estop()
    rig.on_open.append(lambda: threading.Thread(target=estop, daemon=True).start())
    s = record(cfg, rig)
    assert s.stop_reason == "controller in e-stop" and s.stop_reason.startswith(EARLY)  # exit 3
    assert s.duration_s < 3.0
    rec, msgs = scan(s.path)
    assert not rec.truncated
    assert "controller_estop" in [m.proto.name for m in msgs if m.topic == M.TOPIC_EVENTS]


def test_repeated_refusals_are_counted_not_logged_one_by_one():
    from types import SimpleNamespace

    from capture.session.serial_sink import SerialSink
    from tdcr.clock import ManualClock

    clock = ManualClock()
    events = []
    sess = SimpleNamespace(serial_open=True, clock=clock, event=lambda *e: events.append(e))
    sink = SerialSink(sess)
    for i in range(240):                   # 50 refused targets a second for 4.8 s
        sink.on_controller_event(("nack", clock.now_ns(), i, "position", "ERR_ESTOP"))
        clock.sleep(0.02)
    sink.flush()
    nacks = [e for e in events if e[1] == "controller_nack"]
    assert 5 <= len(nacks) <= 12, nacks    # about one a second, the rest counted
    said = sum(int(e[2].split(" x ")[0].split()[-1]) if "more refused" in e[2] else 1 for e in nacks)
    assert said == 240
