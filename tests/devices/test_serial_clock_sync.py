"""Clock fit on synthetic ping/pong exchanges with asymmetric, heavy-tailed link delays."""

from __future__ import annotations

import numpy as np

from capture.motors.clock_sync import ClockSync, ClockSyncConfig


def _exchanges(rng, n, rate_hz, drift_ppm, offset_us, host0=1_765_000_000_000_000_000):
    """Host pings; MCU stamps reception. Delays: 60-200 us base, 10% outliers up to 20 ms."""
    k = 1 + drift_ppm * 1e-6
    for i in range(n):
        send = host0 + int(i * 1e9 / rate_hz)
        up = 60_000 + rng.exponential(40_000) + (rng.random() < 0.1) * rng.uniform(0, 20e6)
        down = 60_000 + rng.exponential(40_000) + (rng.random() < 0.1) * rng.uniform(0, 20e6)
        at_mcu = send + up
        mcu_us = int(offset_us + (at_mcu - host0) * k / 1000 + rng.normal(0, 3))
        yield send, int(at_mcu + down), mcu_us


def test_fit_recovers_offset_and_drift():
    rng = np.random.default_rng(1)
    sync = ClockSync()
    drift, offset = 80.0, 5_000_000
    for row in _exchanges(rng, 300, 10.0, drift, offset):
        model = sync.add(*row)
    true_a = 1 / (1 + drift * 1e-6)
    host0 = 1_765_000_000_000_000_000
    for mcu_us in (offset, offset + 15_000_000, offset + 30_000_000):
        true_host = host0 + (mcu_us - offset) * 1000 * true_a
        assert abs(model.to_host_ns(mcu_us) - true_host) < 50_000      # 50 us
    assert abs(model.drift_ppm - (true_a - 1) * 1e6) < 5
    assert model.n_samples < 300 and model.residual_ns < 50_000


def test_few_samples_offset_only_and_reset_on_clock_restart():
    sync = ClockSync(ClockSyncConfig(min_samples=6))
    m = sync.add(1000, 1200, 0)
    assert m.a == 1.0 and m.n_samples == 1 and abs(m.to_host_ns(0) - 1100) <= 1
    sync.add(2_000_000_000, 2_000_000_200, 2_000_000)
    assert len(sync) == 2
    sync.add(3_000_000_000, 3_000_000_200, 5)       # MCU rebooted: its clock went backwards
    assert len(sync) == 1
    sync.add(4_000_000_000, 4_100_000_000, 1_000_005)   # 100 ms round trip: ignored
    assert len(sync) == 1


def _reference_fit(rows: list[tuple[int, int, int, int]], cfg: ClockSyncConfig) -> tuple[float, float, int]:
    """The fit as first written (a sort per time bin, np.polyfit, np.median): (a, b, n kept)."""
    r = np.array(rows, dtype=np.int64)
    steady = r[r[:, 3] == 0]
    if len(steady) >= cfg.min_samples and (steady[-1, 2] - steady[0, 2]) * 1e-6 >= cfg.min_span_s:
        r = steady
    send, rtt, mcu = r[:, 0], r[:, 1] - r[:, 0], r[:, 2]
    host_ref, mcu_ref = int(send[0]), int(mcu[0]) * 1000
    y = (send - host_ref) + rtt / 2.0
    x = (mcu * 1000 - mcu_ref).astype(float)
    if len(r) < cfg.min_samples or (x[-1] - x[0]) * 1e-9 < cfg.min_span_s:
        recent = np.flatnonzero(x >= x[-1] - 0.5e9)
        i = int(recent[np.argmin(rtt[recent])])
        a, c, n = 1.0, float(y[i] - x[i]), 1
    else:
        edges = np.linspace(x[0], x[-1], cfg.bins + 1)
        which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, cfg.bins - 1)
        parts = []
        for b in range(cfg.bins):
            idx = np.flatnonzero(which == b)
            if idx.size:
                parts.append(idx[np.argsort(rtt[idx], kind="stable")[:max(1, int(round(idx.size * cfg.keep_fraction)))]])
        keep = np.sort(np.concatenate(parts))
        for _ in range(3):
            w = 1.0 / (rtt[keep] + max(1.0, float(rtt[keep].min()))).astype(float)
            a, c = np.polyfit(x[keep], y[keep], 1, w=w)
            res = y[keep] - (a * x[keep] + c)
            ok = np.abs(res) <= max(cfg.reject_sigma * 1.4826 * np.median(np.abs(res - np.median(res))), 2_000.0)
            if ok.all() or ok.sum() < 3:
                break
            keep = keep[ok]
        n = len(keep)
        assert abs(a - 1.0) * 1e6 <= cfg.max_drift_ppm      # these exchanges never trip it
    return float(a), float(host_ref - mcu_ref) + (c + (1.0 - a) * mcu_ref), n


def test_fit_matches_the_reference_fit_exchange_by_exchange():
    """The vectorised fit (one sort for all bins, closed-form weighted line, a window kept in a
    buffer) picks the same exchanges and maps MCU time within a nanosecond of the reference,
    across the connect burst, the window sliding (and its buffer wrapping) and odd/even sizes."""
    cfg = ClockSyncConfig(window=90)
    rng = np.random.default_rng(7)
    sync, rows = ClockSync(cfg), []
    for i, (send, recv, mcu_us) in enumerate(_exchanges(rng, 400, 10.0, 55.0, 3_000_000)):
        burst = i < 24
        model = sync.add(send, recv, mcu_us, burst=burst)
        rows = (rows + [(send, recv, mcu_us, int(burst))])[-cfg.window:]
        a, b, n = _reference_fit(rows, cfg)
        assert model.n_samples == n, i
        assert abs(model.a - a) < 1e-12, i
        for m in (mcu_us - 10_000_000, mcu_us):
            assert abs(model.to_host_ns(m) - (a * m * 1000.0 + b)) <= 1.0, i
    assert len(sync) == cfg.window
