"""Tendon hysteresis: loops exist, vanish at zero, rate independent, backlash dead band."""

import numpy as np
import pytest

from sim import checks
from sim.hysteresis import HysteresisConfig, TendonHysteresis


def test_zero_hysteresis_is_identity():
    h = TendonHysteresis(HysteresisConfig.zero())
    rng = np.random.default_rng(0)
    for q in rng.normal(0, 3e-3, size=(50, 4)):
        np.testing.assert_array_equal(h.update(q), q)


def test_up_down_tip_loop_exists_and_vanishes_without_hysteresis():
    loop = checks.hysteresis_loop(n=11, n_segments=16)
    assert loop["gap"].max() > 1e-3                         # a few mm by default
    # down sweep is more bent than up at the same encoder reading (the tendon lags the motor)
    mid = len(loop["theta"]) // 2
    assert loop["tip_down"][mid, 0] > loop["tip_up"][mid, 0]
    flat = checks.hysteresis_loop(hyst=HysteresisConfig.zero(), n=11, n_segments=16)
    assert flat["gap"].max() < 1e-9


def test_rate_independent():
    """Resampling the same motor path more finely (same turning points) changes nothing."""
    knots = np.array([0.0, 4e-3, 1e-3, 2.5e-3, -2e-3, 0.0])
    coarse = np.repeat(knots[:, None], 4, axis=1) * [1, 0.5, -1, -0.5]
    fine = [coarse[0]]
    idx = [0]
    for a, b in zip(coarse[:-1], coarse[1:]):
        for t in np.linspace(0, 1, 17)[1:]:
            fine.append(a + t * (b - a))
        idx.append(len(fine) - 1)
    h1, h2 = TendonHysteresis(), TendonHysteresis()
    out1 = np.array([h1.update(q) for q in coarse])
    out2 = np.array([h2.update(q) for q in fine])[idx]
    np.testing.assert_allclose(out1, out2, atol=1e-15)


def test_backlash_dead_band_and_lag():
    cfg = HysteresisConfig(backlash_m=(0.4e-3,) * 4, friction_m=(0.0,) * 4)
    h = TendonHysteresis(cfg)
    up = h.update(np.full(4, 2e-3))
    np.testing.assert_allclose(up, 2e-3 - 0.2e-3)            # lags by half the dead band
    still = h.update(np.full(4, 1.7e-3))                     # reversal inside the band
    np.testing.assert_allclose(still, up)
    down = h.update(np.full(4, 1.0e-3))
    np.testing.assert_allclose(down, 1.0e-3 + 0.2e-3)


def test_reset_and_copy():
    h = TendonHysteresis()
    h.update(np.full(4, 3e-3))
    c = h.copy()
    h.reset(np.array([1e-3, 0, -1e-3, 0]))
    np.testing.assert_allclose(h.q_eff, [1e-3, 0, -1e-3, 0])
    assert c.q_eff[0] < 3e-3 and c.q_eff[0] > 2.5e-3        # the copy kept its own state
    with pytest.raises(ValueError, match="q_motor"):
        h.update([0.0, 1.0])


def test_update_many_matches_sample_by_sample():
    rng = np.random.default_rng(3)
    seq = np.cumsum(rng.normal(0, 2e-4, size=(60, 4)), axis=0)
    a, b = TendonHysteresis(), TendonHysteresis()
    np.testing.assert_array_equal(a.update_many(seq), np.array([b.update(q) for q in seq]))
    with pytest.raises(ValueError, match="q_motor_seq"):
        a.update_many(np.zeros((3, 5)))


def test_feed_equals_update_bit_for_bit():
    """`feed` (one compiled pass, what the world uses) must leave the state `update` row by row
    leaves, bit for bit, signed zeros included, for default, partly-zero and odd configurations."""
    rng = np.random.default_rng(1)
    cfgs = [HysteresisConfig(), HysteresisConfig(backlash_m=(0.0, 2e-4, 0.0, 1e-4), friction_m=(0.0, 3e-4, 1e-4, 0.0),
                                                 friction_elements=5),
            HysteresisConfig(friction_elements=1), HysteresisConfig.zero()]
    for trial in range(120):
        cfg = cfgs[trial % len(cfgs)]
        a, b = TendonHysteresis(cfg), TendonHysteresis(cfg)
        seq = np.cumsum(rng.normal(0, 2e-4, (int(rng.integers(1, 40)), 4)), axis=0)
        if trial % 5 == 0:
            seq[:, 1] = 0.0
            seq[::2, 2] = -0.0
        for q in seq:
            a.update(q)
        b.feed(seq)
        for x, y in ((a._fric, b._fric), (a.q_eff, b.q_eff), (a.q_motor, b.q_motor)):
            assert np.array_equal(x, y) and np.array_equal(np.signbit(x), np.signbit(y)), trial
    with pytest.raises(ValueError):
        TendonHysteresis().feed([[0.0, np.nan, 0.0, 0.0]])
