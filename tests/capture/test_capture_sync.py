import numpy as np

from capture.motors.base import EncoderSample
from capture.sync import CameraClockFit, EncoderHistory
from tdcr.messages import SYNC_FLAGS

T0 = 1_800_000_000_000_000_000


def sample(k, t_ns, q):
    q = np.asarray(q, float)
    return EncoderSample(seq=k, mcu_time_us=k * 2000, host_ns=t_ns, arrival_ns=t_ns, counts=np.zeros(4, int), q=q)


def linear_history(n=50, period=2_000_000, v=0.01):
    h = EncoderHistory()
    for k in range(n):
        t = T0 + k * period
        h.add(sample(k, t, [v * k * period * 1e-9, 0, -v * k * period * 1e-9, 0]))
    return h


def test_interpolates_between_bracketing_samples():
    h = linear_history()
    t = T0 + 21_300_000                     # between samples 10 and 11
    r = h.resolve(t, now_ns=t, max_wait_ns=10**8)
    assert (r.before_seq, r.after_seq) == (10, 11)
    assert r.flags == 0
    assert abs(r.q[0] - 0.01 * 21.3e-3) < 1e-12 and abs(r.q[2] + 0.01 * 21.3e-3) < 1e-12


def test_waits_for_a_later_sample_then_extrapolates_at_most_one_period():
    h = linear_history(n=10)
    last = T0 + 9 * 2_000_000
    t = last + 5_000_000
    assert h.resolve(t, now_ns=t + 1_000_000, max_wait_ns=50_000_000) is None
    r = h.resolve(t, now_ns=t + 60_000_000, max_wait_ns=50_000_000)
    assert r.flags & SYNC_FLAGS["EXTRAPOLATED"]
    assert not r.flags & SYNC_FLAGS["NO_ENCODER"]
    # clamped: one period of velocity beyond the last sample, not 5 ms
    assert abs(r.q[0] - 0.01 * (9 * 2e-3 + 2e-3)) < 1e-12


def test_gap_and_no_encoder_flags():
    h = EncoderHistory()
    h.add(sample(0, T0, [0, 0, 0, 0]))
    for k in range(1, 12):
        h.add(sample(k, T0 + k * 2_000_000, [0, 0, 0, 0]))
    h.add(sample(12, T0 + 200_000_000, [0, 0, 0, 0]))          # 178 ms silence
    r = h.resolve(T0 + 100_000_000, now_ns=T0 + 300_000_000, max_wait_ns=10**7)
    assert r.flags & SYNC_FLAGS["GAP"]
    r = h.resolve(T0 + 500_000_000, now_ns=T0 + 900_000_000, max_wait_ns=10**7)
    assert r.flags & SYNC_FLAGS["NO_ENCODER"] and r.flags & SYNC_FLAGS["EXTRAPOLATED"]
    empty = EncoderHistory()
    assert empty.resolve(T0, T0, 10**7) is None
    assert empty.resolve(T0, T0 + 10**8, 10**7).flags == SYNC_FLAGS["NO_ENCODER"]


def test_history_forces_increasing_time_and_trims():
    h = EncoderHistory()
    assert h.add(sample(0, T0 + 10, [0] * 4))
    assert not h.add(sample(1, T0 + 5, [0] * 4))              # a clock-model refit step back
    assert h.reordered == 1 and h.latest_ns() == T0 + 10
    # a burst stamped alike: none of its stamps is trusted, the one kept before goes too
    assert h.add(sample(2, T0 + 20, [0] * 4))
    assert not h.add(sample(3, T0 + 20, [1] * 4))
    assert not h.add(sample(4, T0 + 20, [2] * 4))
    assert h.latest_ns() == T0 + 10 and h.reordered == 4 and h.count == 5
    assert h.add(sample(5, T0 + 30, [0] * 4))
    for k in range(6, 100):
        h.add(sample(k, T0 + k * 1000, [0] * 4))
    h.trim_before(T0 + 50_000)
    r = h.resolve(T0 + 60_500, T0 + 60_500, 10)
    assert (r.before_seq, r.after_seq) == (60, 61)


def test_camera_clock_fit_residual():
    fit = CameraClockFit()
    rng = np.random.default_rng(1)
    res = []
    for n in range(200):
        cam = 5_000_000_000 + n * 33_333_333
        host = T0 + int(cam * (1 + 50e-6)) + int(rng.normal(0, 20_000))
        res.append(fit.residual_ns(cam, host))
    assert np.std(res[20:]) < 40_000
    step = fit.residual_ns(5_000_000_000 + 200 * 33_333_333, T0 + int((5_000_000_000 + 200 * 33_333_333) * (1 + 50e-6)) + 3_000_000)
    assert abs(step - 3_000_000) < 100_000
