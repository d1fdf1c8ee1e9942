"""`tdcr bench train`: scores against the labels and the export's truth array; the baselines' rows."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import train as bench
from fixtures.eval_runs import LABEL_OFFSET, write_run, write_tiny_dataset
from training import dataset_format as F
from training.runs import RunFolder


def exact(n: int, k: int) -> np.ndarray:
    return np.zeros((n, k, 3))


@pytest.mark.parametrize("markers", [None, [4, 5]])
def test_score_reads_the_true_backbone_at_the_markers(tmp_path, markers):
    ds = write_tiny_dataset(tmp_path / "ds")
    manifest = F.read_manifest(ds)
    # predictions exactly on the true backbone: 0 against the truth, the labels' offset against the labels
    run = RunFolder.open(write_run(tmp_path / "run", ds, "stnet", exact, markers=markers,
                                   base="truth_backbone_at_markers"))
    got = bench.score(run, ds, manifest)
    assert got["test_rmse_truth_mm"] == pytest.approx(0.0, abs=1e-4)
    assert got["test_rmse_mm"] == pytest.approx(1e3 * np.linalg.norm(LABEL_OFFSET), rel=1e-3)
    assert got["test_n_truth"] == got["test_n"] == manifest["counts"]["test"]["total"]
    # and not the marker surface points (3 mm off the backbone), which have the same shape
    run = RunFolder.open(write_run(tmp_path / "run2", ds, "stnet", exact, markers=markers, base="truth_markers"))
    assert bench.score(run, ds, manifest)["test_rmse_truth_mm"] == pytest.approx(3.0, rel=1e-3)


def test_no_truth_arrays_no_truth_rmse(tmp_path):
    ds = write_tiny_dataset(tmp_path / "ds", truth=False)
    run = RunFolder.open(write_run(tmp_path / "run", ds, "stnet", exact))
    got = bench.score(run, ds, F.read_manifest(ds))
    assert "test_rmse_truth_mm" not in got and got["test_rmse_mm"] == pytest.approx(0.0, abs=1e-4)


def test_the_baseline_row_is_its_bench_rows_scored_like_the_others(tmp_path, capsys):
    import json

    from fixtures.baseline_datasets import write_dataset
    ds = write_dataset(tmp_path / "ds", sessions=1, frames=300, images=False)
    assert bench.main(["--dataset", str(ds), "--dir", str(tmp_path / "w"), "--models", "esn",
                       "--threads", "1", "--paper-iters", "1"]) == 0
    esn = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["models"]["esn"]
    for key in ("params", "infer_hz_1core", "train_s", "test_rmse_mm"):
        assert np.isfinite(esn[key]) and esn[key] > 0, key
    assert esn["model"] == "esn" and "chosen" in esn          # the baseline's own fields
    assert esn["test_n"] == F.read_manifest(ds)["counts"]["test"]["total"]   # scored over the whole test split
