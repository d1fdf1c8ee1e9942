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


class _StepwiseBank(MotorBank):
    """The per-step numpy integrator the kernel replaced, kept here as the reference."""

    hits = 0                             # steps where a moving motor ran into a hard stop

    def advance_to(self, t_ns: int) -> None:
        with self._lock:
            need = -(-(int(t_ns) - self._t0) // self._step_ns)
            while self._k < need:
                self._step_reference()
                self._k += 1
                self._q_hist[self._k % self._cap] = self._x

    def _step_reference(self) -> None:
        cfg, dt = self.cfg, self._dt
        x, v = self._x, self._v
        e = self._target - x
        amax, vmax = cfg.max_accel, self._speed
        if cfg.dynamics == "trapezoid":
            v_des = np.sign(e) * np.minimum(vmax, np.sqrt(2.0 * amax * np.abs(e)))
            v_new = v + np.clip(v_des - v, -amax * dt, amax * dt)
        elif cfg.dynamics == "first_order":
            v_des = np.clip(e / cfg.tau_s, -vmax, vmax)
            v_new = v + np.clip(v_des - v, -amax * dt, amax * dt)
        else:
            wn = 2.0 * np.pi * cfg.natural_hz
            acc = np.clip(wn * wn * e - 2.0 * cfg.damping * wn * v, -amax, amax)
            v_new = np.clip(v + acc * dt, -vmax, vmax)
        x_new = x + 0.5 * (v + v_new) * dt
        settle = (np.abs(self._target - x_new) < amax * dt * dt) & (np.abs(v_new) < amax * dt)
        x_new = np.where(settle, self._target, x_new)
        v_new = np.where(settle, 0.0, v_new)
        hit = (x_new <= cfg.min_q) | (x_new >= cfg.max_q)
        self.hits += int(np.count_nonzero(hit & (v_new != 0.0)))
        self._x = np.clip(x_new, cfg.min_q, cfg.max_q)
        self._v = np.where(hit, 0.0, v_new)


def _script(seed: int, n_cmds: int = 40):
    """A random command sequence: targets (some beyond the hard stops), speed caps, stop/halt."""
    rng = np.random.default_rng(seed)
    script = []
    for _ in range(n_cmds):
        wait_ns = int(rng.integers(1, 400)) * 1_000_000 + int(rng.integers(0, 1_000_000))
        kind = rng.choice(["move", "move", "move", "move_capped", "stop", "halt"])
        target = rng.uniform(-0.04, 0.04, 4)            # beyond +-0.03: clipped, lands on the stop
        target[rng.random(4) < 0.2] = rng.choice([-0.03, 0.03])
        near = rng.random(4) < 0.3                      # just inside a stop: overshoot runs into it
        target[near] = rng.choice([-0.0297, 0.0297], size=int(near.sum()))
        script.append((wait_ns, str(kind), target, float(rng.uniform(0.002, 0.03))))
    return script


def _run_script(bank: MotorBank, clock: ManualClock, script) -> np.ndarray:
    for wait_ns, kind, target, speed in script:
        clock.t += wait_ns
        if kind == "move":
            bank.command(target)
        elif kind == "move_capped":
            bank.command(target, max_speed=speed)
        elif kind == "stop":
            bank.stop()
        else:
            bank.halt()
        # readers at odd instants between commands (interpolation, partial advances)
        bank.position_at(clock.t - wait_ns // 3)
    clock.t += 1_000_000_000
    bank.position_at(clock.t)
    return bank.history_between(bank.oldest_ns(), clock.t)[1]


@pytest.mark.parametrize("dynamics", ["trapezoid", "first_order", "second_order"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_batched_kernel_matches_the_stepwise_integrator(dynamics, seed):
    # second_order underdamped and fast, so it overshoots into the hard stops
    extra = {"damping": 0.1, "natural_hz": 5.0, "max_accel": 5.0} if dynamics == "second_order" else {}
    cfg = MotorConfig(dynamics=dynamics, history_s=30.0, initial=(0.01, -0.029, 0.0, 0.03), **extra)
    script = _script(seed)
    runs, banks = [], []
    for cls in (MotorBank, _StepwiseBank):
        clock = ManualClock()
        banks.append(cls(cfg, clock, start_ns=clock.t))
        runs.append(_run_script(banks[-1], clock, script))
    fast, ref = runs
    assert fast.shape == ref.shape and len(ref) > 5000
    assert np.abs(ref).max() <= 0.03 and np.any(np.abs(ref) == 0.03)      # the stops were reached
    if dynamics == "second_order":
        assert banks[1].hits > 0         # and run into at speed (the others brake in time)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12)


def test_command_at_a_past_instant_takes_effect_there_unless_already_integrated():
    clock = ManualClock()
    late, now_ = MotorBank(MotorConfig(), clock), MotorBank(MotorConfig(), clock)
    t0 = clock.t
    clock.t += 100_000_000                      # a control tick due at t0 + 20 ms, handled at +100 ms
    late.command([0.005, 0, 0, 0], at_ns=t0 + 20_000_000)
    ref = MotorBank(MotorConfig(), clock, start_ns=t0)
    ref.position_at(t0 + 20_000_000)
    clock.t = t0 + 20_000_000
    ref.command([0.005, 0, 0, 0])
    clock.t = t0 + 100_000_000
    now_.command([0.005, 0, 0, 0])
    end = t0 + 500_000_000
    np.testing.assert_array_equal(late.history_between(t0, end)[1], ref.history_between(t0, end)[1])
    # history already integrated past at_ns is not rewritten: the target applies from there
    bank = MotorBank(MotorConfig(), clock, start_ns=t0)
    bank.position_at(t0 + 60_000_000)
    bank.command([0.005, 0, 0, 0], at_ns=t0 + 20_000_000)
    q = bank.history_between(t0, end)[1]
    assert np.all(q[:61] == 0.0) and q[62, 0] > 0.0
    assert now_.position_at(t0 + 100_000_000)[0] == 0.0


@pytest.mark.parametrize("dynamics", ["trapezoid", "second_order"])
def test_sample_at_is_position_at_then_moving(dynamics):
    """sample_at (one kernel call for a burst of report times) gives, bit for bit, what
    position_at(t) then moving() give one time after the other, the MOVING state being the one
    integrated up to each t; times on and between steps, in bursts and alone, and before the
    bank's start (the per-call way)."""
    rng = np.random.default_rng(11)
    banks = []
    for _ in range(2):
        clock = ManualClock(5_000_000_000)
        banks.append((clock, MotorBank(MotorConfig(dynamics=dynamics), clock)))
    t, seen = 5_000_000_000 - 3_000_000, set()
    for k in range(400):
        n = int(rng.integers(1, 6))
        ts = t + np.cumsum(rng.choice([0, 250_000, 1_000_000, 2_000_000, 1_333_333], n))
        t = int(ts[-1]) + 1
        if k % 100 == 0:
            target = rng.uniform(-0.001, 0.001, 4)
            for clock, bank in banks:
                clock.advance((t - clock.now_ns()) * 1e-9 if t > clock.now_ns() else 0.0)
                bank.command(target)
        (_, a), (_, b) = banks
        q, moving = a.sample_at(ts)
        for i, ti in enumerate(ts):
            assert np.array_equal(q[i], b.position_at(int(ti))), (k, i)
            assert moving[i] == b.moving(), (k, i)
        seen.update(moving.tolist())
    assert seen == {True, False}
