"""Training ST-Net end to end on a tiny dataset: overfitting, the run folder, resume, predictor."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest
import torch

from training import train as train_cli
from training.runs import RunFolder, load_predictor

TINY = ["--image-size", "16", "--widths", "4,8", "--perceptual-weight", "0"]


def run_train(tmp_path, dataset, name, *extra, model="stnet"):
    out = tmp_path / name
    rc = train_cli.main(["--model", model, "--dataset", str(dataset), "--out", str(out), *TINY, *extra])
    return rc, out


def test_tiny_dataset_is_overfit_and_the_run_folder_is_complete(tmp_path, tiny_dataset):
    rc, out = run_train(tmp_path, tiny_dataset, "run", "--epochs", "60", "--patience", "60",
                        "--pretrain-epochs", "2", "--lr", "3e-3")
    assert rc == 0
    rows = [r for r in RunFolder.open(out).metrics() if r["stage"] == "train"]
    assert rows[-1]["train_loss"] <= rows[0]["train_loss"] / 10, (rows[0]["train_loss"], rows[-1]["train_loss"])
    info = json.loads((out / "run.json").read_text())
    for key in ("model", "profile", "config", "dataset", "markers", "history_T", "image_hw", "seed", "device",
                "software_version", "started", "ended", "train_s", "normalisation", "calibration_ids", "rig_ids"):
        assert key in info, key
    assert info["markers"] == [3, 4, 5] and info["history_T"] == 6 and info["config"]["model"]["widths"] == [4, 8]
    assert info["config"]["train"]["finetune_sfe"] is False and info["results"]["sfe_frozen"] is True
    assert info["results"]["sfe"]["perceptual"].startswith("perceptual term off")
    assert info["config"]["perceptual_term"] == info["results"]["sfe"]["perceptual"]
    for f in ("loss_curve.png", "reconstructions.png", "checkpoints/best.pt", "checkpoints/last.pt",
              "checkpoints/sfe_pretrain.pt", "predictions_test.npz"):
        assert (out / f).is_file(), f
    # the best checkpoint is the epoch of the lowest validation loss, never a test figure
    best = min(rows, key=lambda r: r["val_loss"])
    assert info["results"]["best_epoch"] == best["epoch"]
    pred = RunFolder.open(out).load_predictions("test")
    n_test = json.loads((tiny_dataset / "manifest.json").read_text())["counts"]["test"]["total"]
    assert pred["points"].shape == (n_test, 3, 3) and list(pred["markers"]) == [3, 4, 5]
    np.testing.assert_array_equal(pred["index"], np.arange(n_test))
    # the predictor reproduces the saved predictions from dataset units
    p = load_predictor(out)
    hist = np.load(tiny_dataset / "test" / "tendon_history.npy")
    imgs = np.load(tiny_dataset / "test" / "images.npy")
    np.testing.assert_allclose(p.predict(hist, imgs), pred["points"], atol=1e-6)
    truth = np.load(tiny_dataset / "test" / "targets.npy")
    rmse = np.sqrt(np.mean(np.sum((pred["points"] - truth) ** 2, -1)))
    assert info["results"]["test"]["test"]["rmse_mm"] == pytest.approx(1e3 * rmse, rel=1e-3)


@pytest.mark.parametrize("model", ["tfe", "sfe", "ff"])
def test_ablations_train(tmp_path, tiny_dataset, model):
    rc, out = run_train(tmp_path, tiny_dataset, model, "--epochs", "3", "--pretrain-epochs", "1", model=model)
    assert rc == 0
    info = RunFolder.open(out).info()
    assert info["model"] == model and (out / "predictions_test.npz").is_file()
    assert ("sfe" in info["results"]) == (model != "tfe")


def _interrupt_at(monkeypatch, points):
    """Send ourselves SIGINT when the metrics row of (stage, epoch) is written: Ctrl-C mid-run."""
    orig = RunFolder.append_metrics

    def spy(self, row):
        orig(self, row)
        if (row["stage"], row["epoch"]) in points:
            os.kill(os.getpid(), signal.SIGINT)
    monkeypatch.setattr(RunFolder, "append_metrics", spy)


def test_resume_after_ctrl_c_equals_the_uninterrupted_run(tmp_path, tiny_dataset, monkeypatch):
    args = ("--epochs", "6", "--pretrain-epochs", "3", "--seed", "3")
    rc, full = run_train(tmp_path, tiny_dataset, "full", *args)
    assert rc == 0
    _interrupt_at(monkeypatch, {("pretrain", 0), ("train", 2)})
    rc, part = run_train(tmp_path, tiny_dataset, "part", *args)
    assert rc == 130                                    # stopped after pretraining epoch 1
    assert [r["epoch"] for r in RunFolder.open(part).metrics()] == [0]
    rc, _ = run_train(tmp_path, tiny_dataset, "part", *args, "--resume")
    assert rc == 130                                    # stopped after training epoch 3
    rc, _ = run_train(tmp_path, tiny_dataset, "part", *args, "--resume")
    assert rc == 0
    a, b = RunFolder.open(full), RunFolder.open(part)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "epoch_s"} for r in rows]
    assert strip(a.metrics()) == strip(b.metrics())
    np.testing.assert_array_equal(a.load_predictions()["points"], b.load_predictions()["points"])
    sa, sb = a.load_checkpoint("best")["model"], b.load_checkpoint("best")["model"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_validation_split_of_the_dataset_is_used(tmp_path, tiny_dataset_val):
    rc, out = run_train(tmp_path, tiny_dataset_val, "val", "--epochs", "2", model="tfe")
    assert rc == 0
    v = RunFolder.open(out).info()["results"]["validation"]
    n_val = json.loads((tiny_dataset_val / "manifest.json").read_text())["counts"]["val"]["total"]
    assert v == {"source": "split val", "n": n_val}
