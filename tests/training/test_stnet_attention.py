"""ST-Net's predictor shows the FF module's spatial attention, as `tdcr evaluate` plots it."""

from __future__ import annotations

import numpy as np
import pytest

from training import train as train_cli
from training.evaluate import EvalConfig, evaluate
from training.runs import load_predictor

TINY = ["--image-size", "16", "--widths", "4,8", "--perceptual-weight", "0", "--epochs", "2",
        "--pretrain-epochs", "1"]


def _train(tmp_path, dataset, model):
    out = tmp_path / model
    assert train_cli.main(["--model", model, "--dataset", str(dataset), "--out", str(out), *TINY]) == 0
    return out


def test_attention_is_the_map_the_model_applies(tmp_path, tiny_dataset):
    out = _train(tmp_path, tiny_dataset, "stnet")
    p = load_predictor(out)
    hist = np.load(tiny_dataset / "test" / "tendon_history.npy")[:5]
    imgs = np.load(tiny_dataset / "test" / "images.npy")[:5]
    m = p.attention(hist, imgs)
    _, h, w = p.model.feature_shape()
    assert m.shape == (5, h, w) and m.dtype == np.float32
    assert np.all((m >= 0) & (m <= 1))
    # the same M the fusion module multiplies into the features during a prediction
    p.predict(hist, imgs)
    np.testing.assert_allclose(m, p.model.fusion.last_map[:, 0].numpy(), atol=1e-6)
    # and it depends on the image: another frame's map differs
    assert not np.allclose(m[0], p.attention(hist[:1], imgs[-1:])[0])
    with pytest.raises(ValueError, match="histories"):
        p.attention(hist[:2], imgs[:3])
    # tdcr evaluate finds the method and writes the attention plot
    report = evaluate([out], tmp_path / "report", EvalConfig())
    assert (tmp_path / "report" / "attention_stnet.png").stat().st_size > 1000
    assert not any("attention" in n for n in report["notes"])


def test_a_model_without_attention_says_so(tmp_path, tiny_dataset):
    p = load_predictor(_train(tmp_path, tiny_dataset, "ff"))
    hist = np.load(tiny_dataset / "test" / "tendon_history.npy")[:2]
    imgs = np.load(tiny_dataset / "test" / "images.npy")[:2]
    with pytest.raises(ValueError, match="no spatial attention"):
        p.attention(hist, imgs)
