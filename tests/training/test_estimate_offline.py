"""`tdcr estimate --recording`: offline estimates equal the model's outputs on the exported dataset.

A synthetic labelled session (with a dropped frame and a sync-flagged frame) is exported, a stand-in
model gets a run folder on that dataset, and the offline sidecar is compared sample by sample with
the model's predictions on the dataset's own histories and images.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fixtures import estimate_standins as S
from tdcr.recording.synthetic import write_synthetic_session
from tdcr import messages as M
from tdcr.recording import scan
from training import dataset_format as F
from training import export as E
from training.estimate import main as estimate_main
from training.estimate.model import EstimateError, load_model
from training.estimate.offline import estimate_recording
from training.estimate.sidecar import estimate_path, from_message
from training.runs import RunFolder
from training.splits import SplitPolicy

T = 4
DROP = 30                                     # frame never written: the next carries FRAME_DROP_BEFORE
FLAGGED = 50                                  # EXTRAPOLATED: excluded by the dataset's default QC


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("est_rec")
    return write_synthetic_session(d / "s.mcap", size=(160, 120), cycles=2, cycle_s=1.0, load="free", seed=3,
                                   drop_frames=(DROP,), sync_flags={FLAGGED: M.SYNC_FLAGS["EXTRAPOLATED"]})


@pytest.fixture(scope="module")
def dataset(session, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("est_ds") / "ds"
    E.export_dataset([session], out, E.ExportOptions(history=T, image_size=(32, 24), progress=False, jobs=1,
                                                      split=SplitPolicy(kind="random", seed=1)))
    return out


@pytest.fixture(autouse=True)
def standins(monkeypatch):
    S.register(monkeypatch)
    S.install_bezier(monkeypatch)


def _sidecar(path: Path) -> dict[int, object]:
    rec, msgs = scan(path, [M.TOPIC_ESTIMATE])
    assert not rec.truncated
    return {int(m.proto.timestamp): m.proto for m in msgs}, rec


def test_offline_estimates_equal_predictions_on_the_dataset(session, dataset, tmp_path):
    run = S.make_run(tmp_path / "run", dataset)
    model = load_model(run)
    summary = estimate_recording(session, model, tmp_path / "s.estimate.mcap", progress=False)
    est, rec = _sidecar(tmp_path / "s.estimate.mcap")
    meta = rec.metadata["estimate"]
    assert meta["mode"] == "offline" and meta["source_sha256"] == F.sha256_file(session)
    assert summary["estimates"] == len(est) > 0
    manifest = F.read_manifest(dataset)
    reference = S.load_standin(RunFolder.open(run))
    seen = set()
    for split in manifest["splits"]:
        arr = {k: np.load(F.array_path(dataset, split, k)) for k in ("tendon_history", "images", "frame_time_ns")}
        want = reference.predict(arr["tendon_history"], arr["images"])
        for k, t in enumerate(arr["frame_time_ns"].tolist()):
            assert t in est, f"no estimate for dataset sample at {t}"
            got = np.array(est[t].points_base).reshape(-1, 3)
            np.testing.assert_allclose(got, want[k], rtol=0, atol=1e-7)
            seen.add(t)
    # every frame with a clean full window is a dataset sample here (all labels valid), and only those
    assert set(est) == seen
    fs = {int(m.proto.frame_number): int(m.proto.timestamp) for m in scan(session, [M.TOPIC_FRAME_SYNC])[1]}
    for n in range(DROP + 1, DROP + T):                      # windows across the dropped frame
        assert fs[n] not in est
    for n in range(FLAGGED, FLAGGED + T):                    # windows holding the flagged frame
        assert fs[n] not in est
    assert fs[DROP + T] in est and fs[FLAGGED + T] in est    # history rebuilt, estimates resumed
    assert summary["history_restarts"] == 2
    # the shape: base point fixed at the origin, curve sampled from base to tip
    e = from_message(next(iter(est.values())))
    np.testing.assert_allclose(e.control[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(e.curve[0], 0.0, atol=1e-12)
    assert e.curve_s[0] == 0.0 and e.curve_s[-1] == 1.0 and e.markers == manifest["markers"]
    times = sorted(est)
    assert list(est) == times                                # written in time order


def test_cli_writes_sidecar_beside_the_recording_and_refuses_to_overwrite(session, dataset, tmp_path, capsys):
    run = S.make_run(tmp_path / "run", dataset)
    local = tmp_path / "rec.mcap"
    local.write_bytes(session.read_bytes())
    assert estimate_main(["--recording", str(local), "--model", str(run), "--no-progress"]) == 0
    assert capsys.readouterr().out.strip() == str(estimate_path(local))
    assert estimate_path(local).name == "rec.estimate.mcap"
    assert estimate_main(["--recording", str(local), "--model", str(run), "--no-progress"]) == 1
    assert "exists" in capsys.readouterr().err
    assert estimate_main(["--recording", str(estimate_path(local)), "--model", str(run), "--overwrite"]) == 1
    assert "sidecar" in capsys.readouterr().err


def test_model_of_another_calibration_is_refused_unless_allowed(session, dataset, tmp_path, capsys):
    run = S.make_run(tmp_path / "run", dataset, calibration_ids=["another-calibration"])
    model = load_model(run)
    with pytest.raises(EstimateError, match="another-calibration.*--allow-calibration-mismatch"):
        estimate_recording(session, model, tmp_path / "x.estimate.mcap", progress=False)
    assert not (tmp_path / "x.estimate.mcap").exists()
    assert estimate_main(["--recording", str(session), "--model", str(run), "--out", str(tmp_path / "y.mcap")]) == 1
    assert "--allow-calibration-mismatch" in capsys.readouterr().err
    # allowed: the crop is recomputed from the recording's camera (here the same camera: same crop)
    s = estimate_recording(session, model, tmp_path / "x.estimate.mcap", allow_mismatch=True, progress=False)
    ref = estimate_recording(session, load_model(S.make_run(tmp_path / "ok", dataset)), tmp_path / "r.estimate.mcap",
                             progress=False)
    assert s["estimates"] == ref["estimates"] > 0
    rig_run = S.make_run(tmp_path / "rig", dataset, rig_ids=["another-rig"])
    with pytest.raises(EstimateError, match="rig 'sim-rig'"):
        estimate_recording(session, load_model(rig_run), tmp_path / "z.estimate.mcap", progress=False)


def test_a_re_exported_dataset_is_refused(dataset, tmp_path):
    run = S.make_run(tmp_path / "run", dataset)
    info = json.loads((run / "run.json").read_text())
    info["dataset"]["manifest_sha256"] = "0" * 64
    (run / "run.json").write_text(json.dumps(info))
    with pytest.raises(EstimateError, match="re-exported"):
        load_model(run)


def test_ctrl_c_leaves_no_partial_sidecar(session, dataset, tmp_path, child_env):
    run = S.make_run(tmp_path / "run", dataset, delay_s=0.05)
    out = tmp_path / "slow.estimate.mcap"
    code = ("import sys; from fixtures import estimate_standins as S; S.register(); S.install_bezier(); "
            "from training.estimate import main; sys.exit(main(sys.argv[1:]))")
    env = child_env
    p = subprocess.Popen([sys.executable, "-c", code, "--recording", str(session), "--model", str(run),
                          "--out", str(out), "--no-progress"], env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and p.poll() is None and not list(tmp_path.glob(".slow.estimate.mcap.*")):
        time.sleep(0.05)
    time.sleep(0.5)                                     # some estimates written into the temporary file
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert not out.exists()
    assert not list(tmp_path.glob(".slow.estimate.mcap.*"))          # the temporary file is removed
