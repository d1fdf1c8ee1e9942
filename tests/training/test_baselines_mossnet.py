"""The MoSSNet-style baseline: the weighted quartic fit, the 5-channel input, training, run folder."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch

from fixtures.baseline_datasets import LENGTH_M, MARKER_S, write_dataset

from training import dataset_format as F
from training.baselines import esn, mossnet
from training.baselines.mossnet_model import (MoSSNet, coordinate_channels, eval_polynomial,
                                              fit_polynomial)
from training.data import ShapeDataset
from training.runs import RunFolder, load_predictor

TINY = "4,4,8,8,8"


def _quartic(B: int, N: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    coeffs = torch.randn(B, 5, 3, generator=g, dtype=torch.float64)
    s = torch.rand(B, N, generator=g, dtype=torch.float64)
    return coeffs, s, eval_polynomial(coeffs, s)


def test_weighted_fit_recovers_a_known_quartic_with_uniform_weights():
    coeffs, s, pts = _quartic(3, 200, 0)
    got = fit_polynomial(pts, s, torch.ones_like(s), reg=0.0)
    np.testing.assert_allclose(got.numpy(), coeffs.numpy(), atol=1e-8)
    s_new = torch.linspace(0, 1, 7, dtype=torch.float64)
    np.testing.assert_allclose(eval_polynomial(got, s_new).numpy(), eval_polynomial(coeffs, s_new).numpy(), atol=1e-8)
    # the default regularisation only nudges it (points of order one)
    near = fit_polynomial(pts, s, torch.ones_like(s))
    assert (eval_polynomial(near, s_new) - eval_polynomial(coeffs, s_new)).abs().max() < 1e-3


def test_weighted_fit_ignores_zero_weight_pixels():
    coeffs, s, pts = _quartic(2, 100, 1)
    g = torch.Generator().manual_seed(2)
    junk_s = torch.rand(2, 300, generator=g, dtype=torch.float64)
    junk_p = 10 * torch.randn(2, 300, 3, generator=g, dtype=torch.float64)
    all_s, all_p = torch.cat([s, junk_s], 1), torch.cat([pts, junk_p], 1)
    w = torch.cat([torch.ones_like(s), torch.zeros_like(junk_s)], 1)
    got = fit_polynomial(all_p, all_s, w, reg=0.0)
    np.testing.assert_allclose(got.numpy(), coeffs.numpy(), atol=1e-8)
    # with weight the junk pulls the fit away (the weights are what removes it)
    pulled = fit_polynomial(all_p, all_s, w + 0.5, reg=0.0)
    assert (pulled - coeffs).abs().max() > 0.1
    # and the fit is differentiable in points, s and w
    p = pts.clone().requires_grad_(True)
    ww = torch.ones_like(s).requires_grad_(True)
    fit_polynomial(p, s, ww).sum().backward()
    assert p.grad is not None and ww.grad is not None


def test_coordinate_channels_locate_the_crop_in_the_full_frame():
    # the top-right quadrant of a 640x480 frame, resized to 4x4
    c = coordinate_channels((320, 0, 320, 240), (640, 480), (4, 4)).numpy()
    np.testing.assert_allclose(c[0, 0], [0.125, 0.375, 0.625, 0.875], atol=1e-6)     # u along a row
    np.testing.assert_allclose(c[1, :, 0], [0.875, 0.625, 0.375, 0.125], atol=1e-6)  # -v down a column
    assert np.all(c[0] == c[0, :1]) and np.all(c[1] == c[1, :, :1])
    full = coordinate_channels((0, 0, 640, 480), (640, 480), (480, 640)).numpy()
    assert -1 < full[0].min() < -0.99 and 0.99 < full[0].max() < 1 and full[1, 0, 0] > 0.99


def test_the_5_channel_input_of_a_dataset(tmp_path):
    crop = (100, 40, 200, 200)
    root = write_dataset(tmp_path / "ds", sessions=1, frames=30, T=2, hw=(16, 16), crop=crop)
    m = F.read_manifest(root)
    coords = mossnet.coordinate_table(m, root)
    ds = ShapeDataset(root, "train", fields=("image", "session"))
    batch = ds[[0, 1]]
    x = mossnet.make_input(batch["image"], coords[batch["session"]])
    assert x.shape == (2, 5, 16, 16)
    # pixel (i, j) centre in the frame: x = 100 + (j + .5) * 200 / 16, y = 40 + (i + .5) * 200 / 16
    j, i = 5, 11
    assert x[0, 0, i, j].item() == pytest.approx(2 * (100 + (j + 0.5) * 12.5) / 640 - 1, abs=1e-6)
    assert x[0, 1, i, j].item() == pytest.approx(-(2 * (40 + (i + 0.5) * 12.5) / 480 - 1), abs=1e-6)
    np.testing.assert_allclose(x[:, 2:].numpy(), batch["image"].numpy() / 255.0, atol=1e-7)


def test_arc_lengths_come_from_the_manifest(tmp_path):
    root = write_dataset(tmp_path / "ds", sessions=1, frames=30, T=2, hw=(16, 16), markers=(2, 5), images=False)
    m = F.read_manifest(root)
    s, L = mossnet.arc_lengths(m, root)
    assert L == LENGTH_M
    np.testing.assert_allclose(s, [MARKER_S[1] / LENGTH_M, MARKER_S[4] / LENGTH_M])
    m["sources"][0]["robot"] = None
    with pytest.raises(F.DatasetError, match="marker_s"):
        mossnet.arc_lengths(m, root)


def _args(root: Path, **kw) -> argparse.Namespace:
    # a higher lr than the paper's 1e-4 (max 2e-4), so that a few steps overfit
    base = dict(dataset=str(root), profile="cpu", seed=0, epochs=40, batch_size=4, mossnet_widths=TINY,
                lr=3e-3, mossnet_max_lr=1e-2, progress=False, device="cpu")
    base.update(kw)
    return argparse.Namespace(**base)


def test_mossnet_overfits_a_tiny_dataset_and_writes_its_run(tmp_path):
    torch.set_num_threads(1)
    root = write_dataset(tmp_path / "ds", sessions=2, frames=8, T=1, hw=(16, 16), test_fraction=0.25,
                         test_names=("test", "test_b"))
    m = F.read_manifest(root)
    assert F.check_dataset(root) == [] and m["splits"] == ["train", "test", "test_b"]
    run = RunFolder.create(tmp_path / "run")
    mossnet.train_run(_args(root), run)
    tr = np.asarray(F.open_split(root, "train", m)["targets"], np.float64)
    spread = np.sqrt(np.mean(np.sum((tr - tr.mean(0)) ** 2, -1))) * 1e3     # predicting the mean, mm
    epochs = [r for r in run.metrics() if r["kind"] == "epoch"]
    assert len(epochs) == 40
    assert epochs[-1]["train_rmse_mm"] < 0.3 * spread < 0.1 * epochs[0]["train_rmse_mm"], \
        (epochs[0]["train_rmse_mm"], epochs[-1]["train_rmse_mm"], spread)
    info = run.info()
    assert info["model"] == "mossnet" and info["config"]["widths"] == [4, 4, 8, 8, 8]
    assert info["config"]["weight_decay"] == 5e-5 and info["config"]["jitter"] is False   # a simulated rig
    # one predictions file per test split, and the predictor gives what the run wrote
    assert run.prediction_splits() == ["test", "test_b"]
    pred = load_predictor(run.path)
    for name in ("test", "test_b"):
        got = run.load_predictions(name)
        images = np.asarray(F.open_split(root, name, m)["images"])
        assert got["points"].shape == (len(images), 3, 3) and got["tip"].shape == (len(images), 3)
        np.testing.assert_array_equal(got["index"], np.arange(len(images)))
        np.testing.assert_allclose(pred.predict(None, images), got["points"], atol=1e-5)
        np.testing.assert_allclose(pred.last_tip, got["tip"], atol=1e-5)
    assert (run.path / "checkpoints" / "best.pt").is_file() and (run.path / "checkpoints" / "last.pt").is_file()


def test_esn_writes_a_prediction_file_per_test_split(tmp_path):
    root = write_dataset(tmp_path / "ds", sessions=2, frames=200, images=False, test_names=("test", "test_b"))
    run = RunFolder.create(tmp_path / "run")
    esn.train_run(argparse.Namespace(dataset=str(root), profile="cpu", seed=0, esn_trials=1, esn_seeds=1,
                                     esn_units="30", progress=False), run)
    m = F.read_manifest(root)
    assert run.prediction_splits() == ["test", "test_b"]
    for name in ("test", "test_b"):
        assert len(run.load_predictions(name)["index"]) == m["counts"][name]["total"]


def test_network_shapes_and_profiles():
    net = MoSSNet((4, 4, 8, 8, 8))
    with torch.no_grad():
        p, s, w = net(torch.zeros(2, 5, 32, 48))
    assert p.shape == (2, 3, 32, 48) and s.shape == w.shape == (2, 1, 32, 48)
    assert float(s.min()) > 0 and float(w.max()) < 1
    n_paper = sum(q.numel() for q in MoSSNet().parameters())
    n_cpu = sum(q.numel() for q in MoSSNet(mossnet.PROFILES["cpu"]).parameters())
    assert n_cpu < n_paper / 10


def test_mossnet_resume_continues_from_last(tmp_path, monkeypatch):
    torch.set_num_threads(1)
    root = write_dataset(tmp_path / "ds", sessions=1, frames=8, T=1, hw=(16, 16))
    full = RunFolder.create(tmp_path / "full")
    mossnet.train_run(_args(root, epochs=4), full)

    part = RunFolder.create(tmp_path / "part")
    save = RunFolder.save_checkpoint

    def killed_after_epoch_2(self, name, state):
        out = save(self, name, state)
        if name == "last" and state["epoch"] == 2:
            raise KeyboardInterrupt
        return out

    monkeypatch.setattr(RunFolder, "save_checkpoint", killed_after_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        mossnet.train_run(_args(root, epochs=4), part)
    monkeypatch.setattr(RunFolder, "save_checkpoint", save)
    assert [r["epoch"] for r in part.metrics()] == [1, 2]
    mossnet.train_run(_args(root, epochs=4, resume=True), RunFolder.create(part.path, resume=True))
    loss = {n: [r["train_loss"] for r in run.metrics() if r["kind"] == "epoch"] for n, run in
            (("full", full), ("part", part))}
    assert len(loss["part"]) == 4
    np.testing.assert_allclose(loss["part"], loss["full"], rtol=1e-4)


def test_colour_jitter_only_on_real_rig_data(tmp_path):
    root = write_dataset(tmp_path / "ds", sessions=2, frames=20, T=1, hw=(16, 16), images=False)
    m = F.read_manifest(root)
    assert mossnet._config(_args(root), m).jitter is False                  # simulated sessions
    m["sources"][1]["metadata"]["rig_kind"] = "real"
    assert mossnet._config(_args(root), m).jitter is True
    assert mossnet._config(_args(root, mossnet_jitter="off"), m).jitter is False
    g = torch.Generator().manual_seed(0)
    rgb = torch.rand(4, 3, 8, 8, generator=g)
    out = mossnet.colour_jitter(rgb, 0.2, g)
    assert out.shape == rgb.shape and 0 <= float(out.min()) and float(out.max()) <= 1
    assert not torch.allclose(out, rgb)
