"""Live estimation: newest frame first with skipped frames counted, gaps, and the session wiring.

The worker is driven here by a frame source in a thread (camera rate) and, for the session
wiring, by a stand-in for capture.daemon.record that plays a recorded session through the same
per-frame hook the daemon calls.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fixtures import estimate_standins as S
from tdcr.recording.synthetic import write_synthetic_session
from tdcr import messages as M
from tdcr.recording import scan
from training import export as E
from training.estimate.history import HistoryPolicy
from training.estimate.live import LiveConfig, run_live
from training.estimate.loop import LatestSlot, LiveEstimator
from training.estimate.model import EstimateError, load_model
from training.estimate.offline import estimate_recording
from training.estimate.source import iter_colour, read_session
from training.splits import SplitPolicy

T = 4


@pytest.fixture(autouse=True)
def standins(monkeypatch):
    S.register(monkeypatch)
    S.install_bezier(monkeypatch)


def _feed(est: LiveEstimator, n: int, fps: float, jump_at: int | None = None) -> None:
    period = 1.0 / fps
    t0 = time.monotonic()
    for k in range(n):
        time.sleep(max(0.0, t0 + k * period - time.monotonic()))
        number = k + (5 if jump_at is not None and k >= jump_at else 0)
        est.on_frame(time.monotonic_ns(), number, np.full(4, 1e-3 * k), 0, np.zeros((8, 8, 3), np.uint8))


def _worker(delay_s: float, done: list):
    def make():
        def estimate(frame):
            time.sleep(delay_s)
            done.append(frame.frame_number)
            p = np.tile(frame.history[-1, :3].astype(float), (2, 1))
            return p, np.zeros((5, 3)), np.zeros((3, 3)), np.linspace(0, 1, 3)
        return estimate
    return make


def test_latest_slot_replaces_and_counts():
    slot = LatestSlot()
    assert slot.put(1) and not slot.put(2) and not slot.put(3)
    assert slot.take(0.01) == (3, 2)
    assert slot.take(0.01) is None
    slot.close()
    assert slot.take(None) is None and slot.replaced == 2


def test_a_slow_model_skips_frames_and_counts_them_never_queues():
    events: list[tuple[str, str, str]] = []
    done: list[int] = []
    est = LiveEstimator(HistoryPolicy(T), [1, 2], _worker(0.1, done), time.monotonic_ns,
                        event=lambda *e: events.append(e), event_interval_s=0.2)
    published = []
    est.sinks.append(lambda e, f: published.append(e))
    est.start()
    n = 45                                          # 1.5 s at 30 fps, the model manages ~10 fps
    _feed(est, n, 30.0)
    est.stop()
    st = est.stats
    assert st.frames == n and st.no_history == T - 1
    assert st.estimates + st.skipped == n - (T - 1)         # every frame with a history: estimated or counted
    assert st.skipped >= 10 and st.estimates <= 25
    assert sum(e.skipped_before for e in published) == st.skipped
    assert done == sorted(done)                              # newest first, never an older frame later
    # never queued: each estimate is of a frame at most a model call (plus a frame) old when taken
    lat = np.array([e.latency_ns for e in published]) * 1e-9
    assert np.percentile(lat, 90) < 0.6, lat                # a queue would reach ~3 s by the end
    assert any(name == "estimate_skipped" for _, name, _ in events)


def test_a_gap_restarts_the_history_and_is_reported():
    events: list[tuple[str, str, str]] = []
    done: list[int] = []
    est = LiveEstimator(HistoryPolicy(T), [1, 2], _worker(0.0, done), time.monotonic_ns,
                        event=lambda *e: events.append(e))
    est.start()
    _feed(est, 20, 60.0, jump_at=10)
    est.stop()
    assert est.stats.gaps == 1 and est.stats.skipped == 0
    assert [e for e in events if e[1] == "estimate_gap"]
    # frames 15..17 (after the jump to 15) have no full window; 18 (the 4th after it) has
    assert not {15, 16, 17} & set(done) and 18 in done
    assert est.stats.no_history == 2 * (T - 1)


# -- the session wiring, with the daemon's per-frame hook played from a recording ---------------

@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("est_live")
    raw = write_synthetic_session(d / "src.mcap", size=(160, 120), cycles=1, cycle_s=1.0, seed=4)
    ds = d / "ds"
    E.export_dataset([raw], ds, E.ExportOptions(history=T, image_size=(32, 24), progress=False, jobs=1,
                                                 split=SplitPolicy(kind="random", seed=1)))
    return raw, ds


def _fake_rig(raw: Path, calibration_id: str | None = None):
    sess = read_session(raw)
    import json
    cam = sess.camera
    intr = SimpleNamespace(width=cam.width, height=cam.height, fx=cam.K[0, 0], fy=cam.K[1, 1], cx=cam.K[0, 2],
                           cy=cam.K[1, 2], coeffs=tuple(cam.D))
    return SimpleNamespace(rig_id=sess.rig_id, calibration_id=calibration_id or sess.calibration_id,
                           robot=json.loads(sess.robot_json), clock=SimpleNamespace(now_ns=time.monotonic_ns),
                           intrinsics=lambda: intr, base_T_camera=np.linalg.inv(cam.camera_T_base),
                           closed=[], close=None), sess


def _player(raw: Path, rig, sess, out_name: str, stop_after: int | None = None, interrupt: bool = False):
    """A stand-in for capture.daemon.open_session: record() plays each recorded frame through
    on_frame, one at a time."""
    seen = {}

    def open_rig(settings):
        seen.update(settings)
        return rig, record

    def record(on_frame):
        est = on_frame.__self__
        frames = {f.t_ns: f for f in sess.frames}
        events = []
        path = Path(seen["out_dir"]) / f"{out_name}.mcap"
        path.write_bytes(raw.read_bytes())             # what the daemon would have recorded
        for k, (t, rgb) in enumerate(iter_colour(raw)):
            if stop_after is not None and k == stop_after:
                if interrupt:
                    raise KeyboardInterrupt
                break
            f = frames[t]
            sync = SimpleNamespace(timestamp=t, frame_number=f.frame_number, q=f.q, flags=f.flags)
            on_frame(SimpleNamespace(color=rgb), sync, None, lambda *e: events.append(e))
            while est.slot._item is not None:           # let the worker take it: no skips here
                time.sleep(0.001)
        return SimpleNamespace(path=str(path), stop_reason="signal SIGINT" if stop_after else "duration reached",
                               frames=len(frames), dropped_frames=0, duration_s=1.0)
    return open_rig


def test_live_session_records_the_sidecar_equal_to_offline(recorded, tmp_path):
    raw, ds = recorded
    model = load_model(S.make_run(tmp_path / "run", ds))
    rig, sess = _fake_rig(raw)
    out = tmp_path / "rec"
    summary = run_live(LiveConfig(record=True, out_dir=str(out), viewer="none", status=False), model,
                       _player(raw, rig, sess, "live"))
    side = out / "live.estimate.mcap"
    assert summary["sidecar"] == str(side) and side.is_file()
    assert not list(out.glob(".*tmp"))
    rec, msgs = scan(side, [M.TOPIC_ESTIMATE])
    assert rec.metadata["estimate"]["mode"] == "live" and not rec.truncated
    live = {m.proto.timestamp: np.array(m.proto.points_base) for m in msgs}
    ref_out = tmp_path / "off.estimate.mcap"
    estimate_recording(raw, model, ref_out, progress=False)
    offline = {m.proto.timestamp: np.array(m.proto.points_base) for m in scan(ref_out, [M.TOPIC_ESTIMATE])[1]}
    assert live.keys() == offline.keys() and len(live) > 10
    for t in live:
        np.testing.assert_allclose(live[t], offline[t], rtol=0, atol=1e-12)
    assert summary["skipped_frames"] == 0 and summary["estimates"] == len(live)


def test_live_ctrl_c_leaves_a_valid_sidecar(recorded, tmp_path):
    raw, ds = recorded
    model = load_model(S.make_run(tmp_path / "run", ds))
    rig, sess = _fake_rig(raw)
    out = tmp_path / "rec"
    # the daemon ends the session on SIGINT and returns; a second Ctrl-C interrupts it outright
    s = run_live(LiveConfig(record=True, out_dir=str(out), viewer="none", status=False), model,
                 _player(raw, rig, sess, "a", stop_after=12))
    assert s["stop_reason"] == "signal SIGINT"
    n = len(scan(out / "a.estimate.mcap", [M.TOPIC_ESTIMATE])[1])
    assert n == 12 - (T - 1)
    with pytest.raises(KeyboardInterrupt):
        run_live(LiveConfig(record=True, out_dir=str(out), viewer="none", status=False), model,
                 _player(raw, rig, sess, "b", stop_after=12, interrupt=True))
    rec, msgs = scan(out / "b.estimate.mcap", [M.TOPIC_ESTIMATE])
    assert not rec.truncated and len(msgs) == 12 - (T - 1)
    assert not list(out.glob(".*tmp"))


def test_live_refuses_a_model_of_another_calibration(recorded, tmp_path):
    raw, ds = recorded
    model = load_model(S.make_run(tmp_path / "run", ds))
    rig, _ = _fake_rig(raw, calibration_id="sim-truth")
    rig.close = lambda: rig.closed.append(True)

    def never(on_frame):
        raise AssertionError("the rig must not start")
    with pytest.raises(EstimateError, match="calibration 'sim-truth'.*--allow-calibration-mismatch"):
        run_live(LiveConfig(record=False, viewer="none", status=False), model, lambda settings: (rig, never))
    assert rig.closed == [True]            # the refused rig is closed (a fake's pty folder goes)


def test_live_view_logs_frame_curve_truth_and_events(tmp_path):
    import subprocess
    import sys

    from training.estimate.live_view import LiveView, project
    from training.estimate.loop import LiveFrame
    from training.estimate.sidecar import Estimate

    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    cTb = np.eye(4)
    cTb[:3, 3] = [0, 0, 0.3]
    np.testing.assert_allclose(project(K, None, cTb, np.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0]])),
                               [[320, 240], [380, 240]])
    rrd = tmp_path / "live.rrd"
    view = LiveView("none", str(rrd), camera=(K, np.zeros(5), cTb))
    pts = np.array([[0.0, 0.0, 0.05], [0.0, 0.0, 0.1]])
    truth = SimpleNamespace(backbone_at_markers_base=[0, 0, 0.01, 0, 0, 0.05, 0.001, 0, 0.1],
                            backbone_base=np.linspace(0, 0.1, 30).repeat(3).tolist())
    for k in range(3):
        est = Estimate(10**9 + k * 33_000_000, k, [2, 3], pts, np.zeros((5, 3)), np.linspace([0, 0, 0], [0, 0, 0.1], 5),
                       np.linspace(0, 1, 5), 0, 20_000_000, skipped_before=k)
        view(est, LiveFrame(est.t_ns, k, np.zeros((T, 4), np.float32), 0, np.zeros((48, 64, 3), np.uint8), truth))
    view.event("warning", "estimate_gap", "history restarted")
    view.close()
    out = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "print", str(rrd)],
                         capture_output=True, text=True, check=True).stdout
    for entity in ("/camera/color ", "/camera/color/estimate/curve", "/world/estimate/curve", "/world/truth/backbone",
                   "/plots/estimate_error/rmse_mm", "/events"):
        assert entity in out, entity


def test_live_mode_needs_the_capture_layer(recorded, tmp_path, capsys):
    from training.estimate.cli import main

    raw, ds = recorded
    run = S.make_run(tmp_path / "run", ds)
    assert main(["--rig", "fake", "--model", str(run), "--viewer", "none"]) == 2
    assert "tdcr_cli.estimate" in capsys.readouterr().err


def test_a_worker_that_cannot_start_is_reported_and_leaves_the_capture_alone():
    events = []

    def broken():
        raise EstimateError("no crop for this camera")
    est = LiveEstimator(HistoryPolicy(T), [1, 2], broken, time.monotonic_ns, event=lambda *e: events.append(e))
    est.start()
    _feed(est, 12, 120.0)
    est.stop()
    assert isinstance(est.error, EstimateError) and est.stats.estimates == 0
    assert [e for e in events if e[1] == "estimate_failed" and "no crop" in e[2]]
