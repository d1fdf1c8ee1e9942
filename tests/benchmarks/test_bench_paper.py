"""tdcr bench paper's plumbing: export -> train (a stand-in trainer) -> evaluate -> JSON, and reuse.

Calibrating, recording and labelling fake-rig sessions take minutes, so these tests hand the
bench synthetic labelled sessions with /sim/truth in their place; the trainer is a stand-in that
writes a run folder whose predictions are the test labels plus a known error per model.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks import paper
from tdcr.recording.synthetic import T0_NS, write_synthetic_session
from fixtures.eval_runs import alternating, write_run

SCALE = {"stnet": 1.0, "ff": 2.0, "sfe": 4.0, "tfe": 3.0, "esn": 5.0, "mossnet": 6.0}
A = np.full((3, 3), 0.0002)


@pytest.fixture()
def bench(tmp_path, monkeypatch):
    sessions = [write_synthetic_session(tmp_path / "rec" / f"{load}.mcap", size=(96, 72), cycles=3, cycle_s=0.6,
                                        load=load, seed=i, t0_ns=T0_NS + i * 10**12, truth=True)
                for i, load in enumerate(paper.LOADS)]
    calls: list[list[str]] = []

    def fake_train(argv, quiet):
        calls.append(list(argv))
        ap = argparse.ArgumentParser()
        ap.add_argument("--model")
        ap.add_argument("--dataset")
        ap.add_argument("--out")
        ap.add_argument("--pretrain-sfe", action="store_true")
        a, _ = ap.parse_known_args(argv)
        if a.pretrain_sfe:
            Path(a.out).mkdir(parents=True, exist_ok=True)
            (Path(a.out) / "run.json").write_text(json.dumps({"format": "tdcr-run", "ended": "x"}))
            return 0, ""
        if a.model == "mossnet":
            return 1, "mossnet: out of memory"           # a model that fails is reported, not fatal
        run = write_run(Path(a.out), Path(a.dataset), a.model, alternating(SCALE[a.model] * A))
        info = json.loads((run / "run.json").read_text())
        (run / "run.json").write_text(json.dumps({**info, "ended": "now"}))
        return 0, ""

    monkeypatch.setattr(paper, "stage_calibrate", lambda work, args, st: None)
    monkeypatch.setattr(paper, "stage_record", lambda work, args, cal, st: sessions)
    monkeypatch.setattr(paper, "stage_label", lambda paths, args, st: {"rmse_m": 0.0})
    monkeypatch.setattr(paper, "train_model", fake_train)
    monkeypatch.setattr(paper, "_importable", lambda module: None)
    return tmp_path, calls


def test_bench_json_has_the_issue_keys_and_the_known_figures(bench, capsys):
    tmp, calls = bench
    argv = ["--json", "--quiet", "--work", str(tmp / "work"), "--calibration", "truth", "--epochs", "1",
            "--history", "3", "--image-size", "32", "--jobs", "1"]
    assert paper.main(argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("rmse_label_mm", "rmse_truth_mm", "table2", "max_error_mm", "backbone_error_mean_mm",
                "tip_error_mm", "stage_s", "orderings"):
        assert key in out
    assert set(out["rmse_label_mm"]) == {"stnet", "ff", "sfe", "tfe", "esn"}
    assert "mossnet@blocked" in out["skipped"] and "out of memory" in out["skipped"]["mossnet@blocked"]
    a = 0.2                                              # mm, every coordinate
    for m, v in out["rmse_label_mm"].items():
        assert v == pytest.approx(SCALE[m] * a, rel=1e-3)
        assert set(out["table2"][m]) == set(paper.LOADS)
        assert out["table2"][m]["fe2"]["label"] == pytest.approx(SCALE[m] * a, rel=1e-3)
        assert out["backbone_error_mean_mm"][m] > 0
    assert out["orderings"]["stnet_lt_ff"] and out["orderings"]["ff_lt_tfe"] and out["orderings"]["ff_lt_sfe"]
    assert out["orderings"]["stnet_lt_esn_all_loads"]
    assert "stnet_lt_mossnet_all_loads" not in out["orderings"]      # mossnet did not train
    assert out["orderings_truth"]["stnet_lt_ff"] is True
    assert out["dataset"]["markers"] == [3, 4, 5]
    # the SFE is pretrained once and handed to the image models
    pre = [c for c in calls if "--pretrain-sfe" in c]
    assert len(pre) == 1
    sfe_from = [c for c in calls if "--sfe-from" in c]
    assert sorted(c[c.index("--model") + 1] for c in sfe_from) == ["ff", "sfe", "stnet"]
    assert (tmp / "work" / "report" / "report.md").is_file()
    # a second run reuses every run folder and the dataset
    n = len(calls)
    assert paper.main(argv) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(calls) - n == 1                           # only the failed mossnet is tried again
    assert again["rmse_label_mm"] == out["rmse_label_mm"]


def test_bench_without_model_code_says_so(bench, capsys, monkeypatch):
    tmp, calls = bench
    monkeypatch.setattr(paper, "_importable", lambda module: f"{module} not importable (test)")
    assert paper.main(["--json", "--quiet", "--work", str(tmp / "w2"), "--calibration", "truth",
                       "--history", "3", "--image-size", "32", "--jobs", "1"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert not calls
    assert set(out["skipped"]) == set(paper.MODELS)
    assert out["rmse_label_mm"] == {} and any("no model trained" in n for n in out["notes"])
    assert out["stage_s"]["export"] >= 0
