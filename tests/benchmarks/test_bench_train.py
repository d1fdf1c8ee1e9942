"""`tdcr bench train` on a given tiny dataset: one JSON object with every figure it promises."""

from __future__ import annotations

import json

import numpy as np

from benchmarks import train as bench


def test_bench_train_json(tmp_path, tiny_dataset, capsys):
    rc = bench.main(["--dataset", str(tiny_dataset), "--dir", str(tmp_path), "--epochs", "2",
                     "--pretrain-epochs", "1", "--pretrain-samples", "16", "--models", "stnet,tfe,esn",
                     "--threads", "1", "--paper-iters", "1",
                     "--train-args", "--image-size 16 --widths 4,8 --perceptual-weight 0"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("sfe_pretrain_s_per_epoch", "train_s_per_epoch", "train_s_per_epoch_e2e", "paper_profile"):
        assert key in out, key
    assert out["paper_profile"]["params"] > 1e7 and out["paper_profile"]["infer_hz_1core"] > 0
    for model in ("stnet", "tfe"):
        row = out["models"][model]
        for key in ("params", "infer_hz_1core", "train_s", "test_rmse_mm"):
            assert np.isfinite(row[key]) and row[key] > 0, (model, key)
        assert "test_rmse_truth_mm" not in row           # the tiny dataset carries no truth arrays
    assert out["models"]["stnet"]["params"] > out["models"]["tfe"]["params"]
    esn = out["models"]["esn"]                         # a row when the baseline is in this build
    assert "skipped" in esn or "error" in esn or np.isfinite(esn["test_rmse_mm"])
