"""ClockSync's fit, written with fewer numpy calls, gives the models of its plain numpy form
(kept here as the reference) bit for bit, over streams of exchanges with bursts, slow round
trips, drift and a clock restart."""

from __future__ import annotations

import numpy as np
import pytest

from capture.motors.base import ClockModel
from capture.motors.clock_sync import ClockSync, ClockSyncConfig


class _ReferenceSync(ClockSync):
    """The fit as it was written before (np.linspace, np.clip, np.sort, np.mean)."""

    def _fit(self) -> ClockModel:
        rows = self._buf[self._lo:self._hi]
        steady = rows[rows[:, 3] == 0]
        if len(steady) >= self.cfg.min_samples and \
                (steady[-1, 2] - steady[0, 2]) * 1e-6 >= self.cfg.min_span_s:
            rows = steady
        send, recv, mcu_us = rows[:, 0], rows[:, 1], rows[:, 2]
        rtt = recv - send
        host_ref, mcu_ref = int(send[0]), int(mcu_us[0]) * 1000
        y = ((send - host_ref) + rtt / 2.0)
        x = (mcu_us * 1000 - mcu_ref).astype(float)
        span_s = (x[-1] - x[0]) * 1e-9
        if len(rows) < self.cfg.min_samples or span_s < self.cfg.min_span_s:
            a, c, keep = self._offset_only(x, y, rtt)
        else:
            keep = self._select_ref(x, rtt)
            a, c, keep = self._robust_line(x, y, rtt, keep)
            if abs(a - 1.0) * 1e6 > self.cfg.max_drift_ppm:
                a, c, keep = self._offset_only(x, y, rtt)
        resid = y[keep] - (a * x[keep] + c)
        b = float(host_ref - mcu_ref) + (c + (1.0 - a) * mcu_ref)
        return ClockModel(a=float(a), b=float(b), residual_ns=float(np.sqrt(np.mean(resid ** 2))),
                          n_samples=int(len(keep)))

    def _select_ref(self, x: np.ndarray, rtt: np.ndarray) -> np.ndarray:
        bins = self.cfg.bins
        edges = np.linspace(x[0], x[-1], bins + 1)
        which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, bins - 1)
        order = np.lexsort((rtt, which))
        count = np.bincount(which, minlength=bins)
        start = np.cumsum(count) - count
        take = np.maximum(1, np.rint(count * self.cfg.keep_fraction).astype(np.int64))
        b = which[order]
        rank = np.arange(len(order)) - start[b]
        return np.sort(order[rank < take[b]])


def _stream(seed: int, n: int):
    rng = np.random.default_rng(seed)
    t, drift = 1_765_000_000_000_000_000, 1 + rng.uniform(-80e-6, 80e-6)
    mcu0 = int(rng.integers(1_000_000, 10**10))
    out = []
    for i in range(n):
        burst = i < 24
        t += int(rng.integers(500_000, 2_000_000)) if burst else int(rng.normal(100_000_000, 3_000_000))
        rtt = int(rng.exponential(120_000)) + 60_000
        if rng.random() < 0.05:
            rtt += int(rng.integers(1_000_000, 30_000_000))       # a slow exchange
        if i == n // 2 and seed % 3 == 0:
            mcu0 -= 5_000_000                                    # the MCU clock restarts
        mcu = mcu0 + int((t - 1_765_000_000_000_000_000 + rtt // 2) * drift / 1000) + int(rng.normal(0, 3))
        out.append((t, t + rtt, mcu, burst))
    return out


@pytest.mark.parametrize("seed", range(8))
def test_fit_equals_the_plain_numpy_fit(seed):
    cfg = ClockSyncConfig(window=200 if seed % 2 else 600)
    ours, ref = ClockSync(cfg), _ReferenceSync(cfg)
    for ex in _stream(seed, 450):
        a = ours.add(*ex[:3], burst=ex[3])
        b = ref.add(*ex[:3], burst=ex[3])
        assert (a.a, a.b, a.n_samples) == (b.a, b.b, b.n_samples)
        assert a.residual_ns == b.residual_ns or (np.isnan(a.residual_ns) and np.isnan(b.residual_ns))
    assert ours.model.n_samples > 6                               # the drift fit was reached
