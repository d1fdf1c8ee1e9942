"""Simulated motor bank: limits respected, targets reached, history consistent and thread safe."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from sim.motors import MotorBank, MotorConfig, MotorError, MotorHistoryError
from tdcr.clock import ManualClock


def _trace(bank: MotorBank, clock: ManualClock, seconds: float, dt_ns: int = 1_000_000):
    ts = clock.t + np.arange(0, int(seconds * 1e9), dt_ns)
    return ts, np.array([bank.position_at(int(t)) for t in ts])


@pytest.mark.parametrize("dynamics", ["trapezoid", "first_order", "second_order"])
def test_reaches_target_within_speed_and_accel_limits(dynamics):
    clock = ManualClock()
    cfg = MotorConfig(dynamics=dynamics, max_speed=0.01, max_accel=0.2)
    bank = MotorBank(cfg, clock)
    target = np.array([0.004, -0.003, 0.0, 0.0015])
    bank.command(target)
    ts, q = _trace(bank, clock, 2.0)
    v = np.diff(q, axis=0) / 1e-3
    a = np.diff(v, axis=0) / 1e-3
    assert np.abs(q[-1] - target).max() < 1e-6
    assert np.abs(v).max() <= cfg.max_speed * (1 + 1e-9)
    assert np.percentile(np.abs(a), 99.5) <= cfg.max_accel * 1.05
    # the longest move is speed-limited: time to cover 4 mm at 10 mm/s, plus the ramps
    moving = np.flatnonzero(np.abs(q[:, 0] - target[0]) > 1e-6)
    assert 0.38 < moving[-1] * 1e-3 < 0.8


def test_position_interpolates_and_history_brackets():
    clock = ManualClock()
    bank = MotorBank(MotorConfig(), clock)
    bank.command([0.01, 0, 0, 0])
    t0 = clock.t
    times, q = bank.history_between(t0 + 100_000_000, t0 + 200_000_000)
    assert times[0] <= t0 + 100_000_000 and times[-1] >= t0 + 200_000_000
    assert np.all(np.diff(times) == 1_000_000)
    mid = bank.position_at(t0 + 150_500_000)
    i = np.searchsorted(times, t0 + 150_500_000)
    np.testing.assert_allclose(mid, 0.5 * (q[i - 1] + q[i]), atol=1e-12)
    # asking again, or asking in another order, gives the same answer
    np.testing.assert_array_equal(bank.position_at(t0 + 120_000_000), q[20])


def test_halt_and_stop():
    clock = ManualClock()
    bank = MotorBank(MotorConfig(max_speed=0.02, max_accel=0.5), clock)
    bank.command([0.02, 0, 0, 0])
    clock.t += 300_000_000
    here = bank.position_at(clock.t)
    bank.halt()
    clock.t += 200_000_000
    np.testing.assert_allclose(bank.position_at(clock.t), here, atol=1e-9)
    bank.command([0.02, 0, 0, 0])
    clock.t += 100_000_000
    bank.stop()
    q_stop = bank.position_at(clock.t)[0]
    clock.t += 500_000_000
    q_end = bank.position_at(clock.t)[0]
    assert q_stop < q_end < 0.02 and not bank.moving()


def test_bad_input_and_old_history():
    clock = ManualClock()
    bank = MotorBank(MotorConfig(history_s=0.5), clock)
    with pytest.raises(MotorError, match="target"):
        bank.command([0.0, 1.0, np.nan, 0.0])
    with pytest.raises(MotorError, match="target"):
        bank.command([0.0, 1.0])
    with pytest.raises(MotorError, match="dynamics"):
        MotorBank(MotorConfig(dynamics="magic"), clock)
    start = clock.t
    clock.t += 2_000_000_000
    bank.position_at(clock.t)
    with pytest.raises(MotorHistoryError, match="history"):
        bank.position_at(start + 10_000_000)


def test_hard_stops_clip_targets():
    clock = ManualClock()
    bank = MotorBank(MotorConfig(min_q=-0.01, max_q=0.01), clock)
    bank.command([0.5, -0.5, 0, 0])
    clock.t += 3_000_000_000
    np.testing.assert_allclose(bank.position_at(clock.t)[:2], [0.01, -0.01])


def test_thread_safe_readers_and_writer():
    clock = ManualClock()
    bank = MotorBank(MotorConfig(), clock)
    errors = []

    def reader():
        try:
            for k in range(300):
                t = clock.t
                q = bank.position_at(t)
                assert q.shape == (4,) and np.all(np.isfinite(q))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=reader) for _ in range(3)]
    for th in threads:
        th.start()
    for k in range(300):
        clock.t += 1_000_000
        bank.command([0.001 * (k % 5), 0, 0, 0])
    for th in threads:
        th.join()
    assert not errors
