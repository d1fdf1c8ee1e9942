"""Camera clock -> host clock: lower-envelope line fit and counter unwrapping, against known truth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from capture.cameras.realsense import WRAP_US, CameraClockModel, lower_envelope, unwrap


def synthetic(n=900, fps=30.0, drift_ppm=40.0, offset_ns=1_765_000_000_000_000_000, latency_ns=4_000_000,
              jitter_ns=1_500_000, seed=1):
    """Camera mid-exposure times and host arrivals of a camera running drift_ppm fast."""
    rng = np.random.default_rng(seed)
    cam = (np.arange(n) * 1e9 / fps + 12_345_678).astype(np.int64)
    true_host = offset_ns + np.round(cam / (1 + drift_ppm * 1e-6)).astype(np.int64)
    arrival = true_host + latency_ns + rng.exponential(jitter_ns, n).astype(np.int64)
    return cam, true_host, arrival


def test_lower_envelope_is_below_all_points_and_touches_two():
    rng = np.random.default_rng(0)
    x = np.sort(rng.uniform(0, 10, 200))
    y = 0.5 * x + 2 + rng.exponential(0.3, 200)
    a, b = lower_envelope(x, y)
    gap = y - (a * x + b)
    assert gap.min() >= -1e-9
    assert np.sum(gap < 1e-9) >= 2
    assert a == pytest.approx(0.5, abs=0.02) and b == pytest.approx(2.0, abs=0.05)


def test_clock_model_recovers_offset_and_drift_not_arrival_time():
    cam, true_host, arrival = synthetic()
    m = CameraClockModel(window=900)
    for c, a in zip(cam, arrival):
        m.add(int(c), int(a))
    pred = np.array([m.to_host(int(c)) for c in cam]) - 4_000_000      # minus the known minimum latency
    err = pred - true_host
    assert np.abs(err).max() < 300_000                                 # 0.3 ms, while arrivals jitter 1.5 ms
    assert np.std(arrival - true_host) > 1_000_000
    assert m.drift_ppm() == pytest.approx(-40.0 / (1 + 40e-6), abs=3.0)  # host runs slow vs camera


def test_clock_model_tracks_online_from_few_samples():
    cam, true_host, arrival = synthetic(n=120, jitter_ns=500_000)
    m = CameraClockModel(window=900)
    errs = []
    for c, a, t in zip(cam, arrival, true_host):
        m.add(int(c), int(a))
        errs.append(m.to_host(int(c)) - 4_000_000 - t)
    errs = np.abs(np.array(errs[30:]))
    assert errs.max() < 1_000_000


def test_clock_model_ignores_absurd_slopes():
    m = CameraClockModel()
    for i in range(20):           # two clusters far apart vertically over a short span
        m.add(i * 33_000_000, 10**18 + i * 33_000_000 + (50_000_000 if i >= 10 else 0))
    assert abs(m.drift_ppm()) <= CameraClockModel.MAX_DRIFT * 1e6


@settings(max_examples=200, deadline=None)
@given(start=st.integers(0, 10 * WRAP_US), steps=st.lists(st.integers(0, WRAP_US // 3), min_size=1, max_size=20))
def test_unwrap_follows_a_32bit_counter(start, steps):
    prev = None
    true = start
    for s in steps:
        true += s
        got = unwrap(prev, true % WRAP_US) if prev is not None else true
        assert got == true
        prev = got


def test_unwrap_first_value_is_raw():
    assert unwrap(None, 17) == 17
    assert unwrap(WRAP_US - 10, 5) == WRAP_US + 5
    assert unwrap(WRAP_US + 5, WRAP_US - 10) == WRAP_US - 10


def test_clock_model_survives_a_start_up_transient_of_late_frames():
    """A renderer warming up delivers the first second late; the floor after it sets the line."""
    cam, true_host, arrival = synthetic(n=300, jitter_ns=300_000)
    late = np.clip(150_000_000 - np.arange(300) * 5_000_000, 0, None)     # 150 ms -> 0 over 1 s
    m = CameraClockModel(window=900)
    errs = []
    for c, a, t, extra in zip(cam, arrival, true_host, late):
        m.add(int(c), int(a + extra))
        errs.append(m.to_host(int(c)) - 4_000_000 - t)
    errs = np.abs(np.array(errs))
    assert errs[-100:].max() < 500_000
    assert m.good and m.drift_ppm() == pytest.approx(-40.0, abs=10.0)


def _monotone_chain_envelope(x, y):
    """The point-by-point lower hull (Andrew's monotone chain) the fast version replaced."""
    order = np.argsort(x, kind="stable")
    xs, ys = x[order], y[order]
    hull: list[int] = []
    for i in range(len(xs)):
        while len(hull) >= 2:
            i0, i1 = hull[-2], hull[-1]
            if (xs[i1] - xs[i0]) * (ys[i] - ys[i0]) - (ys[i1] - ys[i0]) * (xs[i] - xs[i0]) <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    if len(hull) == 1 or xs[hull[-1]] == xs[hull[0]]:
        return 1.0, float(np.min(y - x))
    xm = float(np.mean(x))
    for i0, i1 in zip(hull[:-1], hull[1:]):
        if xs[i1] >= xm:
            break
    a = float((ys[i1] - ys[i0]) / (xs[i1] - xs[i0]))
    return a, float(ys[i0] - a * xs[i0])


def test_lower_envelope_equals_the_monotone_chain():
    from capture.cameras.realsense import lower_envelope

    rng = np.random.default_rng(7)
    for trial in range(300):
        n = int(rng.integers(1, 900))
        x = np.cumsum(rng.uniform(3.0e7, 3.4e7, n)) + rng.uniform(0, 1e10)
        y = x * (1 + rng.uniform(-1e-4, 1e-4)) + rng.exponential(rng.choice([1e5, 1e6]), n)
        if trial % 3 == 0:
            y = np.round(y / 1e4) * 1e4          # ties and collinear runs
        assert lower_envelope(x, y) == _monotone_chain_envelope(x, y), trial
