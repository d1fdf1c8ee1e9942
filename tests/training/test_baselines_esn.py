"""The deep ESN baseline: memory beats a memoryless map, state carried and reset, run folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from fixtures.baseline_datasets import write_dataset

from training import dataset_format as F
from training.baselines import esn
from training.baselines.common import rmse_mm
from training.export_stream import load_stream
from training.runs import RunFolder, load_predictor


def _args(root: Path, **kw) -> argparse.Namespace:
    base = dict(dataset=str(root), profile="cpu", seed=0, esn_trials=3, esn_seeds=1, esn_units="60:120",
                progress=False)
    base.update(kw)
    return argparse.Namespace(**base)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("esn")
    root = write_dataset(d / "ds", sessions=2, frames=600, images=False)
    assert F.check_dataset(root) == []
    run = RunFolder.create(d / "run")
    out = esn.train_run(_args(root), run)
    return root, run, out


def _ridge(X, Y, lam):
    mu, ym = X.mean(0), Y.mean(0)
    W = np.linalg.solve((X - mu).T @ (X - mu) + lam * np.eye(X.shape[1]), (X - mu).T @ (Y - ym))
    return lambda Z: (Z - mu) @ W + ym


def test_memory_beats_a_memoryless_ridge(trained):
    """Targets follow the tendons through backlash and a delay; the ESN has to remember."""
    root, run, _ = trained
    m = F.read_manifest(root)
    tr, te = F.open_split(root, "train", m), F.open_split(root, "test", m)
    Y = np.asarray(tr["targets"], np.float64).reshape(len(tr["targets"]), -1)
    mean, std = esn._norm(m)
    rng = np.random.default_rng(0)
    Win, b = rng.uniform(-1, 1, (240, 4)), rng.uniform(-1, 1, 240)

    def quad(h):
        q = np.asarray(h[:, -1], np.float64)
        return np.concatenate([q, q ** 2, q[:, :2] * q[:, 2:]], 1)

    def rand_features(h):            # as many tanh units as the ESN's, fed only the current state
        u = (np.asarray(h[:, -1], np.float64) - mean) / std
        return np.concatenate([u, np.tanh(u @ Win.T + b)], 1)

    memoryless = []
    for feats in (quad, rand_features):
        for lam in 10.0 ** np.arange(-8, 2):     # each comparator at its best ridge on the test set
            f = _ridge(feats(tr["tendon_history"]), Y, lam)
            memoryless.append(rmse_mm(f(feats(te["tendon_history"])).reshape(te["targets"].shape), te["targets"]))
    got = run.load_predictions("test")
    ours = rmse_mm(got["points"], np.asarray(te["targets"])[got["index"]])
    assert ours < 0.6 * min(memoryless), (ours, min(memoryless))


def _histories(q: np.ndarray, T: int) -> np.ndarray:
    idx = np.arange(T - 1, len(q))[:, None] - np.arange(T - 1, -1, -1)[None, :]
    return q[idx]


def test_state_carries_across_frames_and_resets_per_session(trained):
    root, run, _ = trained
    m = F.read_manifest(root)
    T = m["dims"]["T"]
    te = F.open_split(root, "test", m)
    got = run.load_predictions("test")
    pred = load_predictor(run.path)
    assert pred.markers == m["markers"]
    sess = np.asarray(te["session"])[got["index"]]
    ft = np.asarray(te["frame_time_ns"])[got["index"]]
    outs = []
    for i in range(2):
        st = load_stream(root, m, i)
        q, t = np.asarray(st["frame_q"]), np.asarray(st["frame_time_ns"])
        hist = _histories(q, T)                           # frame T-1 onwards
        pred.reset()
        live = np.concatenate([pred.predict(hist[k:k + 1], None) for k in range(len(hist))])
        at = np.searchsorted(t[T - 1:], ft[sess == i])
        # one frame per call, state carried: the training run's states at the test frames
        np.testing.assert_allclose(live[at], got["points"][sess == i], atol=1e-6)
        outs.append(live)
        # a batch of consecutive frames is the same as one call per frame
        pred.reset()
        batched = np.concatenate([pred.predict(hist[k:k + 50], None) for k in range(0, len(hist), 50)])
        np.testing.assert_allclose(batched, live, atol=1e-6)
    # without reset, session 1 starts from session 0's final state: different outputs at first
    st1 = load_stream(root, m, 1)
    hist1 = _histories(np.asarray(st1["frame_q"]), T)
    pred.reset()
    pred.predict(_histories(np.asarray(load_stream(root, m, 0)["frame_q"]), T), None)   # all of session 0
    carried = np.concatenate([pred.predict(hist1[k:k + 1], None) for k in range(20)])
    assert np.abs(carried - outs[1][:20]).max() > 1e-5


def test_search_and_choice_are_recorded(trained):
    root, run, out = trained
    info = run.info()
    for key in ("model", "profile", "config", "dataset", "markers", "history_T", "image_hw", "seed", "device",
                "software_version", "started", "ended", "train_s", "normalisation", "calibration_ids", "rig_ids"):
        assert key in info, key
    assert info["model"] == "esn" and info["chosen"] == out["config"]
    rows = run.metrics()
    trials = [r for r in rows if r["kind"] == "search"]
    assert len(trials) == 1 + 3                               # the default configuration + 3 draws
    best = min(trials, key=lambda r: r["val_rmse_mm"])
    assert best["config"] == info["chosen"] and info["chosen_val_rmse_mm"] == best["val_rmse_mm"]
    assert info["config"]["validation"].endswith("training blocks")   # no val split: carved blocks
    assert run.prediction_splits() == ["test"]
    assert (run.path / "checkpoints" / "best.pt").is_file()
    json.dumps(info)


def test_search_uses_the_val_split_and_never_test_labels(tmp_path):
    root = write_dataset(tmp_path / "ds", sessions=1, frames=400, images=False, val_fraction=0.2)
    m = F.read_manifest(root)
    assert m["splits"] == ["train", "test", "val"] and F.check_dataset(root) == []
    runs = []
    for k, scale in enumerate((1.0, 100.0)):           # scrambling the test labels changes nothing
        path = F.array_path(root, "test", "targets")
        t = np.load(path)
        np.save(path, (t * scale).astype(np.float32))
        run = RunFolder.create(tmp_path / f"run{k}")
        esn.train_run(_args(root, esn_trials=2), run)
        runs.append(run)
    a, b = (r.info()["chosen"] for r in runs)
    assert a == b and runs[0].info()["config"]["validation"] == "val split"
    pa, pb = (r.load_predictions("test")["points"] for r in runs)
    np.testing.assert_array_equal(pa, pb)


def test_model_flags_coexist_on_one_parser():
    from training.baselines import mossnet
    ap = argparse.ArgumentParser()
    for flag in ("--model", "--dataset", "--out", "--profile", "--epochs", "--batch-size", "--lr", "--device"):
        ap.add_argument(flag)
    esn.add_args(ap)
    mossnet.add_args(ap)
    args = ap.parse_args(["--esn-trials", "5", "--esn-units", "40:80", "--mossnet-widths", "8,8,16,16,16"])
    assert args.esn_trials == 5 and esn._units(args, esn.PROFILES["cpu"]) == (40, 80)
    assert args.mossnet_jitter == "auto" and args.esn_warmup == 30
    with pytest.raises(ValueError, match="--esn-units"):
        esn._units(argparse.Namespace(esn_units="80:40"), esn.PROFILES["cpu"])
