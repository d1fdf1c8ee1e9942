import time

import pytest

from tdcr.clock import HostClock, ManualClock, ScaledClock


def test_host_clock_is_epoch_like_and_monotonic():
    c = HostClock()
    a = c.now_ns()
    assert abs(a - time.time_ns()) < 5_000_000_000
    assert c.now_ns() >= a
    assert HostClock().now_ns() >= a  # one anchor per process


def test_scaled_clock_runs_faster():
    c = ScaledClock(factor=20.0)
    a = c.now_ns()
    time.sleep(0.05)
    dt = (c.now_ns() - a) * 1e-9
    assert 0.8 < dt < 5.0  # ~1 s of simulated time in 0.05 s of wall time
    t0 = time.monotonic()
    c.sleep(0.4)  # simulated seconds
    assert time.monotonic() - t0 < 0.2
    with pytest.raises(ValueError):
        ScaledClock(factor=0)


def test_manual_clock_moves_only_when_told():
    c = ManualClock(t0=5)
    assert c.now_ns() == 5
    c.sleep(1e-6)
    assert c.now_ns() == 1005
    c.sleep_until_ns(10)
    assert c.now_ns() == 1005
    assert c.advance(1e-9) == 1006
