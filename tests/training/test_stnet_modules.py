"""ST-Net's parts one by one: shapes, the attention map, and which parts each ablation has."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.stnet.config import ABLATIONS, PROFILES, model_config
from training.stnet.fusion import Fusion, SpatialAttention, tile
from training.stnet.head import Head
from training.stnet.model import STNet, count_params, prepare_images
from training.stnet.sfe import AutoEncoder, Decoder, Encoder
from training.stnet.tfe import TFE


def test_encoder_and_decoder_shapes():
    enc = Encoder((4, 8, 16), norm="batch")
    x = torch.randn(2, 3, 32, 32)
    z = enc(x)
    assert z.shape == (2, 16, 8, 8) and enc.out_shape(32) == (16, 8, 8)
    y = Decoder((4, 8, 16))(z).detach()
    assert y.shape == (2, 3, 32, 32) and float(y.min()) >= 0 and float(y.max()) <= 1
    assert AutoEncoder(enc, Decoder((4, 8, 16)))(x).shape == x.shape
    with pytest.raises(ValueError, match="multiple of 4"):
        enc.out_shape(30)


def test_decoder_has_no_skip_path():
    """The reconstruction depends on the encoder's output only (the pretraining's premise)."""
    ae = AutoEncoder(Encoder((4, 8), norm="none"), Decoder((4, 8), norm="none")).eval()
    a, b = torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 16)
    z = ae.encoder(a)
    torch.testing.assert_close(ae.decoder(z), ae(a))
    assert not torch.allclose(ae(a), ae(b))


def test_paper_profile_encoder_is_64_to_1024_with_four_pools():
    cfg = PROFILES["paper"].model
    assert cfg.widths == (64, 128, 256, 512, 1024) and cfg.image_size == 256
    assert Encoder(cfg.widths).out_shape(256) == (1024, 16, 16)


def test_tfe_is_two_lstm_layers_of_100():
    tfe = TFE()
    assert tfe.lstm.num_layers == 2 and tfe.lstm.hidden_size == 100
    assert tfe(torch.randn(3, 10, 4)).shape == (3, 100)


def test_tile_fusion_and_attention_map():
    f, h = torch.randn(2, 16, 5, 7), torch.randn(2, 100)
    t = tile(h, 5, 7)
    assert t.shape == (2, 100, 5, 7) and torch.equal(t[:, :, 3, 4], h)
    fused = Fusion(attention=False)(f, h)
    assert fused.shape == (2, 116, 5, 7)
    att = SpatialAttention()
    assert att.conv.kernel_size == (7, 7) and att.conv.in_channels == 2
    m = att(fused * 50).detach()                       # large inputs: the map saturates but stays in [0, 1]
    assert m.shape == (2, 1, 5, 7) and float(m.min()) >= 0 and float(m.max()) <= 1
    fu = Fusion(attention=True)
    out = fu(f, h)
    torch.testing.assert_close(out, fu.last_map * fused)


def test_attention_uses_channel_mean_and_max():
    att = SpatialAttention()
    with torch.no_grad():
        att.conv.weight.zero_()
        att.conv.bias.zero_()
        att.conv.weight[0, 1, 3, 3] = 1.0      # the centre tap on the max channel
    f = torch.zeros(1, 3, 4, 4)
    f[0, 2, 1, 2] = 2.0
    with torch.no_grad():
        m = att(f)
    assert m[0, 0, 1, 2] == pytest.approx(torch.sigmoid(torch.tensor(2.0)).item())
    assert m[0, 0, 0, 0] == pytest.approx(0.5)


def test_head_dropout_mask_and_shape():
    head = Head(12, 3)
    x = torch.randn(4, 12)
    assert head(x).shape == (4, 3, 3)
    keep = torch.ones(4, 12, dtype=torch.bool)
    head.train()
    torch.testing.assert_close(head(x, keep), head.fc(x * 2).view(4, 3, 3))
    head.eval()
    torch.testing.assert_close(head(x), head.fc(x).view(4, 3, 3))


@pytest.mark.parametrize("kind", list(ABLATIONS))
def test_each_ablation_has_exactly_its_parts(kind):
    cfg = model_config(kind, "cpu", image_size=16, widths=(4, 8), n_points=3, history_T=5)
    m = STNet(cfg)
    parts = ABLATIONS[kind]
    assert (m.sfe is not None) == parts["sfe"]
    assert (m.tfe is not None) == parts["tfe"]
    assert (m.fusion is not None) == (parts["sfe"] and parts["tfe"])
    assert (m.fusion is not None and m.fusion.attention is not None) == parts["attention"]
    names = {n.split(".")[0] for n, _ in m.named_parameters()}
    assert names == {p for p, on in (("sfe", parts["sfe"]), ("tfe", parts["tfe"]),
                                     ("fusion", parts["attention"]), ("head", True)) if on}
    c = 8 if parts["sfe"] else 0
    hw = 64 if parts["sfe"] else 1
    assert m.head.fc.in_features == (c + (100 if parts["tfe"] else 0)) * hw
    img = torch.randint(0, 255, (2, 3, 16, 16), dtype=torch.uint8)
    out = m(history=torch.randn(2, 5, 4), image=img)
    assert out.shape == (2, 3, 3)
    if parts["sfe"]:
        m.eval()
        h = torch.randn(2, 5, 4)
        torch.testing.assert_close(m(history=h, features=m.encode(img)), m(history=h, image=img))
    assert count_params(m) > 0


def test_ablations_differ_only_in_parts():
    a = STNet(model_config("stnet", "cpu", image_size=16, widths=(4, 8)))
    b = STNet(model_config("ff", "cpu", image_size=16, widths=(4, 8)))
    assert count_params(a) - count_params(b) == count_params(a.fusion.attention)


def test_prepare_images_resizes_and_checks():
    imgs = np.random.default_rng(0).integers(0, 255, (3, 40, 40, 3), dtype=np.uint8)
    out = prepare_images(imgs, 20)
    assert out.shape == (3, 3, 20, 20) and out.dtype == np.uint8
    same = prepare_images(imgs, 40)
    np.testing.assert_array_equal(same, imgs.transpose(0, 3, 1, 2))
    with pytest.raises(ValueError, match="uint8"):
        prepare_images(imgs.astype(np.float32), 20)
