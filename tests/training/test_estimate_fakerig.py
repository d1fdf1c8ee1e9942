"""Estimation on the simulated rig: the daemon's recording offline, and a live session.

Offline: the session recorded by the capture daemon (labels from /sim/truth), exported, and the
stand-in model's offline estimates compared with its outputs on the exported samples. Live: a
short `tdcr estimate --rig fake --record` session; its estimates are of the recording's frames
with the recording's frame-sync history.
"""

from __future__ import annotations

import numpy as np
import pytest

from fixtures import estimate_standins as S
from tdcr import messages as M
from tdcr.recording import scan
from training import dataset_format as F
from training import export as E
from tdcr_cli.estimate import capture_rig
from training.estimate.live import LiveConfig, run_live
from training.estimate.model import load_model
from training.estimate.offline import estimate_recording
from training.runs import RunFolder
from training.splits import SplitPolicy

pytestmark = pytest.mark.slow
T = 4


@pytest.fixture(autouse=True)
def standins(monkeypatch):
    S.register(monkeypatch)
    S.install_bezier(monkeypatch)


@pytest.fixture(scope="module")
def fakerig_dataset(recorded, tmp_path_factory):
    raw, _ = recorded
    out = tmp_path_factory.mktemp("est_fr") / "ds"
    rec, msgs = scan(raw, [M.TOPIC_TF])
    E.export_dataset([raw], out, E.ExportOptions(history=T, image_size=(48, 48), progress=False, jobs=1,
                                                  crop=None if msgs else (120, 40, 400, 400),
                                                  split=SplitPolicy(kind="random", seed=0)))
    return out


def test_offline_estimates_of_a_daemon_recording_equal_predictions(recorded, fakerig_dataset, tmp_path):
    raw, truth = recorded
    run = S.make_run(tmp_path / "run", fakerig_dataset)
    summary = estimate_recording(raw, load_model(run), tmp_path / "e.estimate.mcap", progress=False)
    est = {m.proto.timestamp: np.array(m.proto.points_base).reshape(-1, 3)
           for m in scan(tmp_path / "e.estimate.mcap", [M.TOPIC_ESTIMATE])[1]}
    ref = S.load_standin(RunFolder.open(run))
    manifest = F.read_manifest(fakerig_dataset)
    n = 0
    for split in manifest["splits"]:
        arr = {k: np.load(F.array_path(fakerig_dataset, split, k)) for k in ("tendon_history", "images", "frame_time_ns")}
        want = ref.predict(arr["tendon_history"], arr["images"])
        for k, t in enumerate(arr["frame_time_ns"].tolist()):
            np.testing.assert_allclose(est[t], want[k], rtol=0, atol=1e-7)
            n += 1
    assert n > 0 and summary["estimates"] >= n
    assert summary["rmse_truth_mm"] is not None          # the recording's /sim/truth was read


def test_live_session_on_the_fake_rig(fakerig_dataset, tmp_path):
    run = S.make_run(tmp_path / "run", fakerig_dataset)
    model = load_model(run)
    s = run_live(LiveConfig(rig="fake", load="fe1", duration_s=2.0, record=True, out_dir=str(tmp_path / "rec"),
                            viewer="none", status=False), model, capture_rig)
    if s["capture_frames"] < 2 * T:
        pytest.skip(f"the fake rig delivered only {s['capture_frames']} frames on this machine")
    rec_path, side = s["recording"], s["sidecar"]
    sync = {m.proto.timestamp: m.proto for m in scan(rec_path, [M.TOPIC_FRAME_SYNC])[1]}
    srec, msgs = scan(side, [M.TOPIC_ESTIMATE])
    assert not srec.truncated and srec.metadata["estimate"]["mode"] == "live"
    assert len(msgs) == s["estimates"] > 0
    assert s["estimates"] + s["skipped_frames"] + s["frames_without_history"] == s["frames"]
    assert s["live_rmse_truth_mm"] is not None and s["latency_p50_ms"] > 0
    # every estimate is of a recorded frame; the image part differs from offline only by the JPEG
    assert all(m.proto.timestamp in sync for m in msgs)
    off = tmp_path / "off.estimate.mcap"
    estimate_recording(rec_path, model, off, progress=False)
    offline = {m.proto.timestamp: np.array(m.proto.points_base) for m in scan(off, [M.TOPIC_ESTIMATE])[1]}
    common = [m for m in msgs if m.proto.timestamp in offline]
    assert len(common) >= len(msgs) - 1
    for m in common:
        np.testing.assert_allclose(np.array(m.proto.points_base), offline[m.proto.timestamp], rtol=0, atol=2e-4)


def test_bench_estimate_reports_its_figures(recorded, fakerig_dataset, tmp_path, capsys):
    import json

    from benchmarks import estimate as bench
    from training.data import ShapeDataset

    raw, _ = recorded
    run = S.make_run(tmp_path / "run", fakerig_dataset)
    ds = ShapeDataset(fakerig_dataset, "test", fields=("history", "image"))
    b = ds[np.arange(len(ds))]
    pred = S.load_standin(RunFolder.open(run)).predict(b["history"].numpy(), b["image"].movedim(-3, -1).numpy())
    RunFolder.open(run).save_predictions("test", np.arange(len(ds)), pred, ds.markers)
    assert bench.main(["--json", "--run", str(run), "--recording", str(raw), "--load", "fe1",
                       "--live-duration", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    if out["live_frames"] < 2 * T:
        pytest.skip(f"the fake rig delivered only {out['live_frames']} frames on this machine")
    for key in ("estimate_hz", "latency_p50_ms", "latency_p95_ms", "live_rmse_truth_mm", "frames_per_s",
                "offline_test_rmse_truth_mm", "offline_test_rmse_label_mm", "live_vs_offline_rmse"):
        assert isinstance(out[key], float) and out[key] > 0, key
    assert out["skipped_frames"] >= 0 and set(out["goals"]) == {"skipped_frames_0", "latency_p95_le_50ms",
                                                                "live_rmse_within_10pct"}
