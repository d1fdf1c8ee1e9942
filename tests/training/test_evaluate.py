"""tdcr evaluate on synthetic run folders with known errors against a tiny dataset."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from fixtures.eval_runs import LABEL_OFFSET, alternating, write_run, write_tiny_dataset
from training import dataset_format as F
from training import evaluate as EV
from training import runs as R
from training.report import tables as TB

A = np.array([[0.0001, 0.0002, 0.0003], [0.0004, 0.0005, 0.0006], [0.0007, 0.0008, 0.0009],
              [0.0010, 0.0011, 0.0012], [0.0013, 0.0014, 0.0015]])          # m, per marker and axis


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("eval") / "ds", loads=("free", "fe1"))


def _cfg(**kw) -> EV.EvalConfig:
    kw.setdefault("attention", False)
    return EV.EvalConfig(**kw)


def test_table_one_and_two_have_the_known_errors(ds, tmp_path):
    run = write_run(tmp_path / "runs" / "st", ds, "stnet", alternating(A))
    report = EV.evaluate([run], tmp_path / "rep", _cfg())
    e = report["main"][0]
    t1 = e["table1"]
    assert t1["subset"] == "free" and t1["label"]["n"] == 8       # the free-space frames only
    for k, m in enumerate(range(1, 6)):
        for c, axis in enumerate("xyz"):
            got = t1["label"]["per_coord"][f"{axis}{m}"]
            assert got["rmse_mm"] == pytest.approx(A[k, c] * 1000, rel=1e-4)
            assert got["max_mm"] == pytest.approx(A[k, c] * 1000, rel=1e-4)
            # against the truth the labels' 0.1 mm x offset adds: +-a + b
            gt = t1["truth"]["per_coord"][f"{axis}{m}"]
            b = LABEL_OFFSET[c]
            assert gt["rmse_mm"] == pytest.approx(math.hypot(A[k, c], b) * 1000, rel=1e-3)
            assert gt["max_mm"] == pytest.approx((A[k, c] + abs(b)) * 1000, rel=1e-3)
    overall = math.sqrt(np.mean(A ** 2)) * 1000
    assert t1["label"]["overall"]["rmse_mm"] == pytest.approx(overall, rel=1e-4)
    assert t1["label"]["overall"]["max_mm"] == pytest.approx(1.5, rel=1e-4)
    for load in ("free", "fe1"):
        assert e["table2"]["label"][load]["rmse_mm"] == pytest.approx(overall, rel=1e-4)
        assert e["table2"]["label"][load]["n"] == 8
    # the labels' own error against the truth is the offset
    assert e["labels_vs_truth"]["overall"]["max_mm"] == pytest.approx(0.1, rel=1e-3)


def test_paper_overall_rmse_is_the_rms_of_its_coordinates():
    """Our 'Overall' definition reproduces the paper's own Overall column from its rows."""
    for model in TB.TABLE1_MODELS:
        rows = [TB.PAPER_TABLE1[c][model][0] for c in TB.PAPER_TABLE1 if c != "overall"]
        assert math.sqrt(np.mean(np.square(rows))) == pytest.approx(TB.PAPER_TABLE1["overall"][model][0], abs=0.006)
        assert max(TB.PAPER_TABLE1[c][model][1] for c in TB.PAPER_TABLE1 if c != "overall") == \
            TB.PAPER_TABLE1["overall"][model][1]


def test_exact_predictions_have_no_backbone_error(ds, tmp_path):
    run = write_run(tmp_path / "runs" / "exact", ds, "tfe", np.zeros((16, 5, 3)), base="truth_backbone_at_markers")
    e = EV.evaluate([run], tmp_path / "rep", _cfg())["main"][0]
    assert e["table1"]["truth"]["overall"]["rmse_mm"] < 1e-4
    b = e["backbone"]
    assert b["n"] == 16 and b["max_mm"] < 1e-3 and b["tip_mean_mm"] < 1e-3
    assert len(b["profile"]["mean_mm"]) == 21 and b["profile"]["s_m"][-1] == pytest.approx(0.1)
    # a prediction 1 mm off in y everywhere gives ~1 mm along the whole backbone but at the fixed base
    run2 = write_run(tmp_path / "runs" / "shift", ds, "tfe", np.broadcast_to([0, 0.001, 0], (16, 5, 3)),
                     base="truth_backbone_at_markers")
    b2 = EV.evaluate([run2], tmp_path / "rep2", _cfg())["main"][0]["backbone"]
    assert b2["profile"]["mean_mm"][0] < 1e-6                        # the base point is fixed
    assert b2["profile"]["mean_mm"][-1] == pytest.approx(1.0, abs=0.01)


def test_report_files_and_terminal_tables(ds, tmp_path, capsys):
    runs = [write_run(tmp_path / "runs" / m, ds, m, alternating(A * (i + 1))) for i, m in
            enumerate(("stnet", "ff", "esn"))]
    out = tmp_path / "reports" / "r"
    assert EV.main([*map(str, runs), "--out", str(out), "--no-attention"]) == 0
    text = capsys.readouterr().out
    assert "Table I" in text and "Table II" in text and "0.08" in text     # the paper's ST-Net RMSE
    files = sorted(p.name for p in out.iterdir())
    assert {"report.md", "report.json", "backbone_error.png", "shapes_free.png", "shapes_fe1.png",
            "error_over_time.png"} <= set(files)
    assert not list(out.parent.glob(".r.tmp-*"))
    rep = json.loads((out / "report.json").read_text())
    assert rep["format"] == "tdcr-report" and [e["model"] for e in rep["main"]] == ["stnet", "ff", "esn"]
    assert rep["orderings"]["stnet_lt_ff"] is True
    assert rep["orderings"]["stnet_lt_esn_all_loads"] is True
    assert rep["orderings_truth"] == {"stnet_lt_ff": True, "stnet_lt_esn_all_loads": True}
    md = (out / "report.md").read_text()
    assert "Table II" in md and "![backbone_error.png](backbone_error.png)" in md
    for name in ("backbone_error.png", "shapes_free.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    EV.print_tables(out / "report.json")
    assert "Overall" in capsys.readouterr().out
    # an existing report is kept unless --overwrite
    assert EV.main([str(runs[0]), "--out", str(out), "--no-attention"]) == 1
    assert "exists" in capsys.readouterr().err
    assert EV.main([str(runs[0]), "--out", str(out), "--no-attention", "--overwrite", "--quiet"]) == 0
    assert [e["model"] for e in json.loads((out / "report.json").read_text())["main"]] == ["stnet"]


def test_unseen_load_and_random_split_tables(tmp_path):
    blocked = write_tiny_dataset(tmp_path / "blocked", loads=("free", "fe1", "fe2"))
    loo = write_tiny_dataset(tmp_path / "loo", loads=("free", "fe1", "fe2"), split_kind="leave-one-load-out",
                             test_load="fe2", seed=1)
    rnd = write_tiny_dataset(tmp_path / "rnd", loads=("free", "fe1", "fe2"), split_kind="random", seed=2)
    r_b = write_run(tmp_path / "runs" / "b", blocked, "stnet", alternating(A))
    r_l = write_run(tmp_path / "runs" / "l", loo, "stnet", alternating(3 * A))
    r_r = write_run(tmp_path / "runs" / "r", rnd, "stnet", alternating(0.5 * A))
    rep = EV.evaluate([r_b, r_l, r_r], tmp_path / "rep", _cfg())
    overall = math.sqrt(np.mean(A ** 2)) * 1000
    assert [e["name"] for e in rep["main"]] == ["b"]
    (u,) = rep["unseen_load"]
    assert u["load"] == "fe2" and u["rmse_label_mm"] == pytest.approx(3 * overall, rel=1e-4)
    assert u["seen_rmse_label_mm"] == pytest.approx(overall, rel=1e-4)
    (c,) = rep["split_comparison"]
    assert c["random_rmse_mm"] == pytest.approx(0.5 * overall, rel=1e-4)
    assert c["blocked_rmse_mm"] == pytest.approx(overall, rel=1e-4)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "never seen in training" in md and "Random vs blocked" in md


def test_split_option_and_per_load_splits(tmp_path):
    ds = write_tiny_dataset(tmp_path / "pl", loads=("free", "fe1"), split_kind="per-load",
                            per_split={"train_free": 4, "test_free": 6, "test_fe1": 4})
    run = R.RunFolder(write_run(tmp_path / "runs" / "p", ds, "sfe", alternating(A), split="test_free"))
    # the same run also predicted test_fe1, with twice the error
    arr = F.open_split(ds, "test_fe1")
    run.save_predictions("test_fe1", np.arange(len(arr["targets"])),
                         np.asarray(arr["targets"]) + alternating(2 * A)(len(arr["targets"]), 5), [1, 2, 3, 4, 5])
    overall = math.sqrt(np.mean(A ** 2)) * 1000
    e = EV.evaluate([run.path], tmp_path / "all", _cfg())["main"][0]
    assert e["splits"] == ["test_fe1", "test_free"]
    assert e["table2"]["label"]["free"]["rmse_mm"] == pytest.approx(overall, rel=1e-4)
    assert e["table2"]["label"]["fe1"]["rmse_mm"] == pytest.approx(2 * overall, rel=1e-4)
    e = EV.evaluate([run.path], tmp_path / "one", _cfg(splits=("test_fe1",)))["main"][0]
    assert e["splits"] == ["test_fe1"] and list(e["table2"]["label"]) == ["fe1"]
    assert e["table1"]["subset"] == "all"                               # no free-space frames in it


def test_attention_maps_from_a_predictor_that_has_them(ds, tmp_path, monkeypatch):
    run = write_run(tmp_path / "runs" / "st", ds, "stnet", alternating(A))
    monkeypatch.setitem(R.PREDICTORS, "stnet", "fixtures.eval_runs:load_fake_predictor")
    rep = EV.evaluate([run], tmp_path / "rep", _cfg(attention=True))
    assert "attention_st.png" in rep["plots"]
    assert (tmp_path / "rep" / "attention_st.png").read_bytes()[:4] == b"\x89PNG"
    monkeypatch.setitem(R.PREDICTORS, "stnet", "no_such_module_here:load")
    rep = EV.evaluate([run], tmp_path / "rep2", _cfg(attention=True))
    assert "attention_st.png" not in rep["plots"]
    assert any("no attention maps" in n for n in rep["notes"])


def test_real_rig_dataset_without_truth(tmp_path):
    ds = write_tiny_dataset(tmp_path / "real", truth=False)
    run = write_run(tmp_path / "runs" / "x", ds, "mossnet", alternating(A))
    e = EV.evaluate([run], tmp_path / "rep", _cfg())["main"][0]
    assert e["table1"]["truth"] is None and e["backbone"] is None
    assert e["table1"]["label"]["overall"]["rmse_mm"] == pytest.approx(math.sqrt(np.mean(A ** 2)) * 1000, rel=1e-4)
    assert "backbone_error.png" not in json.loads((tmp_path / "rep" / "report.json").read_text())["plots"]


def test_bad_runs_give_one_clear_error_and_no_report(ds, tmp_path, capsys):
    out = tmp_path / "rep"
    assert EV.main([str(tmp_path / "nothing"), "--out", str(out)]) == 1
    assert "not a run folder" in capsys.readouterr().err
    run = write_run(tmp_path / "runs" / "a", ds, "stnet", alternating(A))
    info = json.loads((run / "run.json").read_text())
    info["dataset"]["manifest_sha256"] = "f" * 64
    (run / "run.json").write_text(json.dumps(info))
    assert EV.main([str(run), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "manifest.json" in err and "differs" in err
    assert EV.main([str(run), "--out", str(out), "--allow-dataset-mismatch", "--no-attention", "--quiet"]) == 0
    run2 = write_run(tmp_path / "runs" / "b", ds, "stnet", alternating(A))
    assert EV.main([str(run2), "--out", str(tmp_path / "rep3"), "--split", "val"]) == 1
    assert "no predictions for split" in capsys.readouterr().err
    assert not (tmp_path / "rep3").exists() and not list(tmp_path.glob(".rep3.tmp-*"))


def test_robot_description_from_the_sources_when_the_manifest_has_none(tmp_path):
    ds = write_tiny_dataset(tmp_path / "ds")
    m = json.loads((ds / F.MANIFEST).read_text())
    robot = m.pop("robot")
    for src in m["sources"]:
        src["robot"] = {"length": robot["length"], "marker_s": robot["marker_s"]}
    (ds / F.MANIFEST).write_text(json.dumps(m))
    run = write_run(tmp_path / "runs" / "x", ds, "tfe", np.zeros((16, 5, 3)), base="truth_backbone_at_markers")
    e = EV.evaluate([run], tmp_path / "rep", _cfg())["main"][0]
    assert e["backbone"]["max_mm"] < 1e-3
    m["sources"][1]["robot"]["length"] = 0.2                       # sources that disagree: no shape errors
    (ds / F.MANIFEST).write_text(json.dumps(m))
    run = write_run(tmp_path / "runs" / "y", ds, "tfe", np.zeros((16, 5, 3)), base="truth_backbone_at_markers")
    e = EV.evaluate([run], tmp_path / "rep2", _cfg())["main"][0]
    assert e["backbone"] is None and any("marker_s" in n for n in e["notes"])


def test_a_run_trained_on_one_load_of_a_per_load_dataset_is_unseen_on_the_others(tmp_path):
    ds = write_tiny_dataset(tmp_path / "pl", loads=("free", "fe1"), split_kind="per-load",
                            per_split={"train_free": 4, "train_fe1": 4, "test_free": 6, "test_fe1": 4})
    run = R.RunFolder(write_run(tmp_path / "runs" / "p", ds, "tfe", alternating(A), split="test_fe1"))
    run.update_info(train_splits=["train_free"])
    both = R.RunFolder(write_run(tmp_path / "runs" / "q", ds, "tfe", alternating(2 * A), split="test_fe1"))
    rep = EV.evaluate([run.path, both.path], tmp_path / "rep", _cfg())
    overall = math.sqrt(np.mean(A ** 2)) * 1000
    (u,) = rep["unseen_load"]
    assert (u["name"], u["load"]) == ("p", "fe1")
    assert u["rmse_label_mm"] == pytest.approx(overall, rel=1e-4)
    assert u["seen_run"] == "q" and u["seen_rmse_label_mm"] == pytest.approx(2 * overall, rel=1e-4)
