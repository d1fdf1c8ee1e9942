"""The daemon's pipeline on stand-in devices (analytic truth), in fast mode."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import capture.daemon as daemon
import capture.status
from capture.daemon import SessionConfig, record
from tdcr import messages as M
from tdcr.clock import ScaledClock
from tdcr.recording import read_info, scan

from fixtures.capture_standins import CPM, q_true, stub_rig

RERUN = Path(sys.executable).parent / "rerun"


def _cfg(tmp, **kw):
    base = dict(program="programs/smoke.yaml", out_dir=str(tmp), fast=True, min_free_mb=1.0,
                status=False, operator="tester", note="unit", settle_s=0.0)   # stand-ins' clocks are exact
    base.update(kw)
    return SessionConfig(**base)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    rig = stub_rig(ScaledClock(4.0))
    summary = record(_cfg(tmp), rig)
    rec, msgs = scan(summary.path)
    return summary, rec, msgs, rig


def test_frame_count_and_no_drops(session):
    s, rec, msgs, rig = session
    expected = s.duration_s * 30
    assert abs(s.frames - expected) <= 1.5, (s.frames, expected)
    assert s.dropped_frames == 0 and s.frame_gaps == 0
    assert s.stop_reason == "duration reached"
    assert 450 < s.encoder_rate_hz < 550
    assert rec.counts[M.TOPIC_COLOR] == rec.counts[M.TOPIC_DEPTH] == rec.counts[M.TOPIC_FRAME_SYNC] == s.frames
    assert rec.counts[M.TOPIC_SIM_TRUTH] == s.frames
    assert not rec.truncated


def test_timestamps_strictly_increase_per_topic(session):
    _, _, msgs, _ = session
    by_topic = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m.log_time)
    for topic, ts in by_topic.items():
        assert all(b > a for a, b in zip(ts, ts[1:])), topic
    for m in msgs:      # the message's own timestamp is its log time
        if m.topic in (M.TOPIC_FRAME_SYNC, M.TOPIC_TENDON_STATE, M.TOPIC_TENDON_COMMAND):
            assert m.proto.timestamp == m.log_time


def test_frame_sync_for_every_frame_matches_truth(session):
    _, _, msgs, rig = session
    frames = {m.log_time for m in msgs if m.topic == M.TOPIC_COLOR}
    syncs = [m.proto for m in msgs if m.topic == M.TOPIC_FRAME_SYNC]
    assert {s.timestamp for s in syncs} == frames
    errs, bounds = [], []
    for s in syncs:
        assert s.flags == 0, M.flag_names(s.flags, M.SYNC_FLAGS)
        assert s.before_ns <= s.timestamp <= s.after_ns and s.after_ns - s.before_ns <= 2_100_000
        truth = q_true(s.timestamp, rig.t0)
        speed = np.abs(q_true(s.timestamp + 500_000, rig.t0) - q_true(s.timestamp - 500_000, rig.t0)) / 1e-3
        errs.append(np.abs(np.array(s.q) - truth))
        bounds.append(0.5e-3 * speed + 0.5 / CPM + 1e-8)     # 0.5 ms of motion + half a count
    assert np.all(np.array(errs) <= np.array(bounds))
    assert {s.cycle for s in syncs} <= {0, 1}


def test_metadata_attachments_calibration_tf(session):
    s, rec, msgs, rig = session
    meta = rec.metadata["session"]
    for key in ("rig_id", "load", "program", "program_sha256", "calibration_id", "software_version",
                "operator", "note", "start_ns", "fps", "color_format", "depth_scale_m"):
        assert key in meta, key
    assert meta["program"] == "smoke" and meta["operator"] == "tester" and meta["load"] == "free"
    assert rec.metadata["session_end"]["stop_reason"] == "duration reached"
    assert Path("programs/smoke.yaml").read_bytes() == rec.attachments["smoke.yaml"]
    assert json.loads(rec.attachments["robot.json"])["tendon_offset"] == 0.006
    tf = [m.proto for m in msgs if m.topic == M.TOPIC_TF][0]
    assert (tf.parent_frame_id, tf.child_frame_id) == (M.FRAME_CAMERA, M.FRAME_BASE)
    # the transform is camera_T_base: maps the base origin to where it is seen from the camera
    T = rig.base_T_camera
    cam_T_base = np.linalg.inv(T)
    x, y, z, w = tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(R, cam_T_base[:3, :3], atol=1e-9)
    assert np.allclose([tf.translation.x, tf.translation.y, tf.translation.z], cam_T_base[:3, 3])
    cal = [m.proto for m in msgs if m.topic == M.TOPIC_CAMERA_CALIBRATION][0]
    assert (cal.width, cal.height, cal.K[0]) == (64, 48, 60.0)
    cmds = [m.proto for m in msgs if m.topic == M.TOPIC_TENDON_COMMAND]
    assert len(cmds) > 50 and cmds[-1].kind == "stop"


def test_opens_in_rerun_unchanged(session, tmp_path):
    s, *_ = session
    chk = subprocess.run([str(RERUN), "mcap", "check", s.path], capture_output=True, text=True, timeout=60)
    assert chk.returncode == 0, chk.stdout + chk.stderr
    rrd = tmp_path / "s.rrd"
    conv = subprocess.run([str(RERUN), "mcap", "convert", s.path, "-o", str(rrd)],
                          capture_output=True, text=True, timeout=60)
    assert conv.returncode == 0, conv.stderr
    out = subprocess.run([str(RERUN), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60).stdout
    assert any("/camera/color" in l and "EncodedImage:blob" in l for l in out.splitlines())
    assert any("/camera/depth" in l and "Image:buffer" in l for l in out.splitlines())


def test_raw_colour_and_reported_drops(tmp_path):
    rig = stub_rig(ScaledClock(4.0))
    rig.camera.drop_frames = set(range(30, 33))
    s = record(_cfg(tmp_path, color_format="raw", duration_s=2.0), rig)
    rec, msgs = scan(s.path)
    assert rec.topics[M.TOPIC_COLOR] == "foxglove.RawImage"
    assert s.dropped_camera == 3 and s.frame_gaps == 0
    events = [m.proto for m in msgs if m.topic == M.TOPIC_EVENTS]
    assert any(e.name == "frame_drop" and "lost 3 frame" in e.message for e in events)
    flagged = [m.proto.frame_number for m in msgs if m.topic == M.TOPIC_FRAME_SYNC
               and m.proto.flags & M.SYNC_FLAGS["FRAME_DROP_BEFORE"]]
    assert flagged == [33]
    img = [m.proto for m in msgs if m.topic == M.TOPIC_COLOR][0]
    assert img.encoding == "rgb8" and len(img.data) == 64 * 48 * 3


def test_device_gaps_are_events_and_the_session_goes_on(tmp_path):
    clock = ScaledClock(4.0)
    rig = stub_rig(clock)
    t0 = rig.t0
    rig.camera.unplug_windows = [(t0 + 1_000_000_000, t0 + 1_800_000_000)]
    rig.controller.pause_windows = [(t0 + 2_200_000_000, t0 + 3_100_000_000)]
    s = record(_cfg(tmp_path, duration_s=4.0, gap_after_s=0.3), rig)
    rec, msgs = scan(s.path)
    names = [m.proto.name for m in msgs if m.topic == M.TOPIC_EVENTS]
    for n in ("camera_gap", "camera_back", "serial_gap", "serial_back"):
        assert n in names, names
    assert s.stop_reason == "duration reached"
    syncs = [m.proto for m in msgs if m.topic == M.TOPIC_FRAME_SYNC]
    in_pause = [x for x in syncs if t0 + 2_204_000_000 <= x.timestamp < t0 + 3_096_000_000]
    assert in_pause and all(x.flags & (M.SYNC_FLAGS["GAP"] | M.SYNC_FLAGS["EXTRAPOLATED"]) for x in in_pause)


def test_device_timeout_ends_cleanly(tmp_path):
    rig = stub_rig(ScaledClock(4.0))
    t0 = rig.t0
    rig.camera.unplug_windows = [(t0 + 800_000_000, t0 + 100_000_000_000)]
    s = record(_cfg(tmp_path, duration_s=30.0, device_timeout_s=1.0), rig)
    assert s.stop_reason == "camera lost"
    info = read_info(s.path)
    assert not info.truncated and info.metadata["session_end"]["stop_reason"] == "camera lost"
    # the frames of the last second (no frame came) are counted as lost, as a replug's gap is
    assert s.dropped_camera >= 25
    assert abs(s.frames + s.dropped_frames - s.duration_s * 30) <= 2, (s.frames, s.dropped_frames, s.duration_s)


def test_disk_nearly_full_stops_cleanly(tmp_path, monkeypatch):
    calls = {"n": 0}

    def fake_free(path):
        calls["n"] += 1
        return 10**12 if calls["n"] < 8 else 10**6
    monkeypatch.setattr(capture.status, "disk_free_bytes", fake_free)
    s = record(_cfg(tmp_path, duration_s=30.0, min_free_mb=100.0), stub_rig(ScaledClock(4.0)))
    assert s.stop_reason.startswith("disk nearly full")
    assert s.duration_s < 10
    rec, msgs = scan(s.path)
    assert not rec.truncated
    assert any(m.proto.name == "disk_full" for m in msgs if m.topic == M.TOPIC_EVENTS)


def test_refuses_to_start_without_space_or_with_a_bad_program(tmp_path, monkeypatch):
    from capture.program import ProgramError
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nsteps:\n  - {bend_deg: 90, speed_deg_s: 10}\n")
    rig = stub_rig(ScaledClock(4.0))
    with pytest.raises(ProgramError, match="bend_deg 90"):
        record(_cfg(tmp_path, program=str(bad)), rig)
    assert rig.controller.commands == [] and not list(tmp_path.glob("*.mcap*"))
    monkeypatch.setattr(capture.status, "disk_free_bytes", lambda p: 5 * 10**6)
    with pytest.raises(daemon.CaptureError, match="MB free"):
        record(_cfg(tmp_path, min_free_mb=100.0), rig)


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_a_signal_while_the_rig_is_built_ends_the_session_cleanly(tmp_path, monkeypatch, signame):
    # building the simulated rig on a cold numba cache compiles for a minute: a Ctrl-C or a
    # SIGTERM then must not kill the process (it used to: no handler was installed yet)
    import signal
    real_load = daemon.load_program

    def load_and_signal(path):
        signal.raise_signal(getattr(signal, signame))
        return real_load(path)
    monkeypatch.setattr(daemon, "load_program", load_and_signal)
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    s = record(_cfg(tmp_path, duration_s=30.0), stub_rig(ScaledClock(4.0)), handle_signals=True)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
    assert s.stop_reason == f"signal {signame}" and s.frames == 0
    info = read_info(s.path)
    assert not info.truncated and info.metadata["session_end"]["stop_reason"] == f"signal {signame}"


def test_write_error_ends_the_session_with_a_clear_error(tmp_path, monkeypatch):
    import errno

    from capture import writer as W
    real_write = W.RecordingWriter.write
    calls = {"n": 0}

    def failing_write(self, topic, msg, t_ns):
        calls["n"] += 1
        if calls["n"] > 400:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(self, topic, msg, t_ns)
    monkeypatch.setattr(W.RecordingWriter, "write", failing_write)
    with pytest.raises(daemon.CaptureError, match="No space left on device") as ei:
        record(_cfg(tmp_path, duration_s=30.0), stub_rig(ScaledClock(4.0)))
    assert "writer thread" in str(ei.value)
    files = list(tmp_path.glob("*.mcap"))
    assert len(files) == 1                       # finished with what was written before the error
    info = read_info(files[0])
    assert not info.truncated and info.counts[M.TOPIC_TENDON_STATE] > 0


def test_losses_at_the_end_of_the_window_are_counted(tmp_path):
    rig = stub_rig(ScaledClock(4.0))
    # drop from 1.9 s after the rig's start to 1 s past it: the 2 s window, which opens once the
    # session has started (~0.1 s here, more on a loaded machine), ends inside that run
    s0 = 1.9
    rig.camera.drop_frames = set(range(int(s0 * 30), int(s0 * 30) + 33))
    s = record(_cfg(tmp_path, duration_s=2.0), rig)
    assert s.dropped_camera >= 1
    assert abs(s.frames + s.dropped_frames - s.duration_s * 30) <= 1.5
    names = [m.proto.message for m in scan(s.path)[1] if m.topic == M.TOPIC_EVENTS]
    assert any("at the end of the session" in n for n in names)


def test_refused_and_unanswered_commands_say_so(tmp_path):
    """/tendons/command carries each command's fate: acked, the controller's refusal code, or
    'no acknowledgement' when the answer never came."""
    from types import SimpleNamespace

    rig = stub_rig(ScaledClock(4.0))
    ctrl = rig.controller

    def wait_ack(seq, timeout_s=1.0):
        if seq % 3 == 0:
            return SimpleNamespace(ok=False, code_name="ERR_LIMIT")
        if seq % 3 == 1:
            return SimpleNamespace(ok=True, code_name="OK")
        ctrl.clock.sleep(timeout_s)
        return None

    ctrl.wait_ack = wait_ack
    s = record(_cfg(tmp_path, duration_s=1.5), rig)
    _, msgs = scan(s.path)
    moves = [m.proto for m in msgs if m.topic == M.TOPIC_TENDON_COMMAND and m.proto.kind == "position"]
    assert len(moves) == s.commands > 10
    for c in moves:
        if c.seq % 3 == 0:
            assert not c.acked and c.error == "ERR_LIMIT"
        elif c.seq % 3 == 1:
            assert c.acked and c.error == ""
        else:
            assert not c.acked and "no acknowledgement" in c.error
    times = [m.log_time for m in msgs if m.topic == M.TOPIC_TENDON_COMMAND]
    assert all(b > a for a, b in zip(times, times[1:]))
