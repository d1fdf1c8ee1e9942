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
