"""D435 depth model: noise RMS vs z^2 * 0.08 / (f * B), spatial correlation, holes, fattening."""

import numpy as np
import pytest

from sim import depth_noise as dn
from sim.depth_noise import DepthNoiseConfig, DepthNoiseError

F = 612.0


def _frames(z: np.ndarray, cfg: DepthNoiseConfig, n: int, seed: int = 0, unit=1e-4, bias=0.0):
    rng = np.random.default_rng(seed)
    return np.stack([dn.decode(dn.apply(z, F, unit, bias, cfg, rng), unit) for _ in range(n)])


@pytest.mark.parametrize("z0", [0.30, 0.50, 0.90])
def test_noise_rms_matches_model(z0):
    z = np.full((120, 160), z0, np.float32)
    cfg = DepthNoiseConfig()
    d = _frames(z, cfg, 40)[:, 10:-10, 10:-10]
    model = float(dn.depth_rms(z0, F, cfg))
    assert model == pytest.approx(z0 ** 2 * 0.08 / (F * 0.050))
    temporal = np.sqrt(np.mean(np.var(d, axis=0, ddof=1)))          # per pixel over time
    spatial = np.mean([np.std(f) for f in d])                         # over one flat frame
    q = 1e-4 / np.sqrt(12)                                            # quantisation adds in quadrature
    expect = np.hypot(model, q)
    assert temporal == pytest.approx(expect, rel=0.20)
    assert spatial == pytest.approx(expect, rel=0.20)
    assert np.mean(d) == pytest.approx(z0, abs=3 * model / np.sqrt(d.size / 50))


def test_noise_is_spatially_correlated():
    """Averaging a 5x5 patch barely helps: the error is correlated over the matching window."""
    z = np.full((120, 160), 0.5, np.float32)
    d = _frames(z, DepthNoiseConfig(), 20)
    err = d - 0.5
    pix = err.std()
    h, w = err.shape[1:]
    patches = err[:, : h // 5 * 5, : w // 5 * 5].reshape(err.shape[0], h // 5, 5, w // 5, 5).mean(axis=(2, 4))
    assert patches.std() > 0.5 * pix                  # white noise would give 0.2
    white = _frames(z, DepthNoiseConfig(corr_px=0.0), 20) - 0.5
    wp = white[:, : h // 5 * 5, : w // 5 * 5].reshape(white.shape[0], h // 5, 5, w // 5, 5).mean(axis=(2, 4))
    assert wp.std() == pytest.approx(white.std() / 5, rel=0.25)   # the same check sees white noise


def test_quantisation_and_bias():
    z = np.full((20, 30), 0.4567, np.float32)
    off = DepthNoiseConfig(enabled=False)
    rng = np.random.default_rng(0)
    assert np.all(dn.apply(z, F, 1e-3, 0.0, off, rng) == 457)
    assert np.all(dn.apply(z, F, 1e-4, 0.0, off, rng) == 4567)
    assert np.all(dn.apply(z, F, 1e-4, 0.002, off, rng) == 4587)
    d = _frames(z, DepthNoiseConfig(), 30, bias=0.003)
    assert np.nanmean(d) == pytest.approx(0.4597, abs=1e-4)
    # out of range reads invalid
    assert np.all(dn.apply(np.full((4, 4), 0.05, np.float32), F, 1e-4, 0.0, off, rng) == 0)
    assert np.all(dn.apply(np.full((4, 4), 7.0, np.float32), F, 1e-3, 0.0, off, rng) == 0)
    assert np.all(dn.apply(np.full((4, 4), np.inf, np.float32), F, 1e-4, 0.0, off, rng) == 0)


def test_holes_beside_foreground_and_edge_fattening():
    """Step scene: a near block over a far wall. The band left of the block (as wide as the
    disparity jump) is invisible to the second imager; the block grows by fatten_px on the right."""
    h, w = 60, 200
    z = np.full((h, w), 0.60, np.float32)
    z[20:40, 100:140] = 0.30
    cfg = DepthNoiseConfig(subpixel=0.0, edge_dropout=0.0)
    d = dn.decode(dn.apply(z, F, 1e-4, 0.0, cfg, np.random.default_rng(0)), 1e-4)
    band = F * 0.050 * (1 / 0.30 - 1 / 0.60)                      # disparity jump, px
    row = d[30]
    holes = np.flatnonzero(np.isnan(row))
    assert holes.max() < 100 and holes.min() >= 100 - band - 2 - 1
    assert len(holes) == pytest.approx(band - 1, abs=2.5)         # one column went to fattening
    assert row[140] == pytest.approx(0.30, abs=1e-4)               # fattened foreground
    assert row[141] == pytest.approx(0.60, abs=1e-4)
    assert np.all(np.abs(d[25:35, 101:139] - 0.30) < 1e-4)         # interior intact
    # right-side model mirrors it
    dr = dn.decode(dn.apply(z, F, 1e-4, 0.0, DepthNoiseConfig(subpixel=0.0, edge_dropout=0.0, shadow_side="right"),
                            np.random.default_rng(0)), 1e-4)
    assert np.isnan(dr[30, 145]) and not np.isnan(dr[30, 95])
    # random dropout only at edges
    dd = dn.decode(dn.apply(z, F, 1e-4, 0.0, DepthNoiseConfig(subpixel=0.0, shadow=False, edge_dropout=1.0),
                            np.random.default_rng(0)), 1e-4)
    miss = np.isnan(dd)
    assert miss[30, 98:102].any() and miss[30, 139:143].any()
    assert not miss[5, :].any() and not miss[30, 110:130].any()


def test_deterministic_with_seed():
    z = np.full((50, 60), 0.4, np.float32)
    z[10:30, 20:30] = 0.3
    cfg = DepthNoiseConfig()
    a = dn.apply(z, F, 1e-4, 0.0, cfg, np.random.default_rng(7))
    b = dn.apply(z, F, 1e-4, 0.0, cfg, np.random.default_rng(7))
    c = dn.apply(z, F, 1e-4, 0.0, cfg, np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize("kw, field", [({"subpixel": -1}, "subpixel"), ({"edge_dropout": 2}, "edge_dropout"),
                                       ({"shadow_side": "up"}, "shadow_side"), ({"fatten_px": 1.5}, "fatten_px"),
                                       ({"baseline_m": 0}, "baseline_m")])
def test_bad_config_is_named(kw, field):
    with pytest.raises(DepthNoiseError, match=field):
        DepthNoiseConfig(**kw)


@pytest.mark.parametrize("cfg", [DepthNoiseConfig(), DepthNoiseConfig(fatten_px=2), DepthNoiseConfig(fatten_px=0),
                                 DepthNoiseConfig(edge_dropout=0.0), DepthNoiseConfig(enabled=False)])
def test_update_region_equals_full_fattening(cfg):
    """Redoing fattening and edges in a changed box (at the image border too, with holes of no
    depth) gives what `fatten_and_edges` gives on the whole new map, bit for bit."""
    rng = np.random.default_rng(3)
    h, w = 60, 80
    base = rng.uniform(0.3, 0.9, (h, w)).astype(np.float32)
    base[rng.random((h, w)) < 0.1] = 0.0                      # holes: nothing there
    base[:6, :9] = np.inf
    zf, edge = dn.fatten_and_edges(dn.prepare(base), cfg)
    for box in [(0, 0, 10, 7), (30, 20, 44, 35), (70, 50, 79, 59), (5, 40, 5, 40), (0, 0, 79, 59)]:
        new = base.copy()
        u0, v0, u1, v1 = box
        patch = rng.uniform(0.25, 0.5, (v1 - v0 + 1, u1 - u0 + 1)).astype(np.float32)
        patch[rng.random(patch.shape) < 0.2] = np.nan
        new[v0:v1 + 1, u0:u1 + 1] = patch
        new[v0:min(v0 + 3, v1 + 1), u0:min(u0 + 3, u1 + 1)] = 0.0    # a hole (at a corner: OpenCV's border)
        a, b = zf.copy(), edge.copy()
        changed = dn.update_region(a, b, new, box, cfg)
        want_zf, want_edge = dn.fatten_and_edges(dn.prepare(new), cfg)
        assert np.array_equal(a, want_zf) and np.array_equal(b, want_edge), box
        a0, b0, a1, b1 = changed
        outside = np.ones((h, w), bool)
        outside[b0:b1 + 1, a0:a1 + 1] = False
        assert np.array_equal(a[outside], zf[outside])     # nothing outside the returned box moved
    assert want_edge.any() == (cfg.enabled and cfg.edge_dropout > 0)
