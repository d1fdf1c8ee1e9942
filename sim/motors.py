"""True dynamics of the four tendon motors, with a time-stamped history.

The fake controller commands a MotorBank and reads encoder counts from it; the simulated world
reads the same history for the camera's truth, so encoders and images agree on where the motors
were at any host time. Integration is on a fixed grid (t0 + k*step) so `position_at` is an index
computation plus a linear interpolation, and the result does not depend on who asked first.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numba as nb
import numpy as np

from tdcr.clock import Clock

DYNAMICS = ("trapezoid", "first_order", "second_order")
_MODE = {name: i for i, name in enumerate(DYNAMICS)}


class MotorError(ValueError):
    """Bad motor configuration or command."""


class MotorHistoryError(MotorError):
    """A time older than the kept history was asked for."""


@dataclass(frozen=True)
class MotorConfig:
    """Motor displacement in metres (pull positive); limits apply to all four motors."""

    n: int = 4
    dynamics: str = "trapezoid"      # velocity/acceleration limited point-to-point tracking
    max_speed: float = 0.02          # m/s
    max_accel: float = 0.5           # m/s^2
    tau_s: float = 0.02              # first_order: time constant
    natural_hz: float = 12.0         # second_order: undamped natural frequency
    damping: float = 0.9             # second_order: damping ratio
    min_q: float = -0.03             # hard stops, m
    max_q: float = 0.03
    step_s: float = 0.001            # integration step (1 kHz)
    history_s: float = 120.0         # kept history, host-clock seconds
    initial: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)

    def validate(self) -> "MotorConfig":
        if self.dynamics not in DYNAMICS:
            raise MotorError(f"MotorConfig.dynamics: {self.dynamics!r} is not one of {DYNAMICS}")
        for name in ("max_speed", "max_accel", "tau_s", "natural_hz", "damping", "step_s", "history_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise MotorError(f"MotorConfig.{name}: must be finite and > 0, got {value!r}")
        if not self.min_q < self.max_q:
            raise MotorError(f"MotorConfig: min_q {self.min_q} must be < max_q {self.max_q}")
        if len(self.initial) != self.n:
            raise MotorError(f"MotorConfig.initial: expected {self.n} values, got {len(self.initial)}")
        return self


class MotorBank:
    """Thread-safe true motor state. All times are host-clock int nanoseconds."""

    def __init__(self, cfg: MotorConfig | None = None, clock: Clock | None = None,
                 start_ns: int | None = None) -> None:
        from tdcr.clock import HostClock

        self.cfg = (cfg or MotorConfig()).validate()
        self.clock = clock or HostClock()
        self._lock = threading.RLock()
        self._step_ns = max(1, int(round(self.cfg.step_s * 1e9)))
        self._dt = self._step_ns * 1e-9
        self._cap = int(math.ceil(self.cfg.history_s / self.cfg.step_s)) + 2
        self._t0 = int(self.clock.now_ns() if start_ns is None else start_ns)
        self._q_hist = np.empty((self._cap, self.cfg.n))
        self._k = 0                       # index of the newest step (time t0 + k*step)
        x0 = np.clip(np.asarray(self.cfg.initial, float), self.cfg.min_q, self.cfg.max_q)
        self._q_hist[0] = x0
        self._x = x0.copy()
        self._v = np.zeros(self.cfg.n)
        self._target = x0.copy()
        self._speed = float(self.cfg.max_speed)
        self._mode = _MODE[self.cfg.dynamics]
        wn = 2.0 * math.pi * self.cfg.natural_hz       # second_order, grouped as the kernel uses them
        self._wn2, self._cdamp = wn * wn, 2.0 * self.cfg.damping * wn

    # --- commands --------------------------------------------------------------------------
    def command(self, target, max_speed: float | None = None, at_ns: int | None = None) -> None:
        """New position target [n] in metres, taking effect from the current host time, or from
        at_ns (a controller's control tick handled late) where the history does not yet reach
        past it: the steps already integrated are never rewritten."""
        tgt = np.asarray(target, dtype=float).reshape(-1)
        if tgt.shape != (self.cfg.n,) or not np.isfinite(tgt).all():
            raise MotorError(f"MotorBank.command: target must be {self.cfg.n} finite values, got {target!r}")
        if max_speed is not None and not (math.isfinite(max_speed) and max_speed > 0):
            raise MotorError(f"MotorBank.command: max_speed must be > 0, got {max_speed!r}")
        with self._lock:
            self.advance_to(self.clock.now_ns() if at_ns is None else at_ns)
            # np.clip of finite values (checked above), without clip's dispatch (~3 us)
            self._target = np.minimum(np.maximum(tgt, self.cfg.min_q), self.cfg.max_q)
            self._speed = float(self.cfg.max_speed if max_speed is None else min(max_speed, self.cfg.max_speed))

    def stop(self) -> None:
        """Decelerate at max_accel and hold where the motors come to rest."""
        with self._lock:
            self.advance_to(self.clock.now_ns())
            stop_at = self._x + self._v * np.abs(self._v) / (2 * self.cfg.max_accel)
            self._target = np.clip(stop_at, self.cfg.min_q, self.cfg.max_q)

    def halt(self) -> None:
        """Emergency stop: drivers off, the motors stop where they are."""
        with self._lock:
            self.advance_to(self.clock.now_ns())
            self._v[:] = 0.0
            self._target = self._x.copy()

    # --- state -----------------------------------------------------------------------------
    @property
    def target(self) -> np.ndarray:
        with self._lock:
            return self._target.copy()

    def moving(self, tol: float = 1e-6) -> bool:
        with self._lock:       # asked once per encoder report: a kernel, not four numpy calls
            return _moving(self._target, self._x, self._v, float(tol))

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def oldest_ns(self) -> int:
        with self._lock:
            return self._t0 + max(0, self._k - self._cap + 1) * self._step_ns

    def newest_ns(self) -> int:
        with self._lock:
            return self._t0 + self._k * self._step_ns

    def advance_to(self, t_ns: int) -> None:
        """Integrate until the newest step is at or after t_ns."""
        with self._lock:
            need = -(-(int(t_ns) - self._t0) // self._step_ns)
            if self._k < need:
                cfg = self.cfg
                _advance(self._x, self._v, self._target, self._q_hist, self._k, need - self._k,
                         self._mode, self._speed, cfg.max_accel, self._dt, cfg.tau_s, self._wn2,
                         self._cdamp, cfg.min_q, cfg.max_q)
                self._k = need

    def position_at(self, t_ns: int) -> np.ndarray:
        """Motor displacement [n] at host time t_ns, linearly interpolated on the step grid."""
        with self._lock:
            t_ns = int(t_ns)
            self.advance_to(t_ns)
            k, rem = divmod(t_ns - self._t0, self._step_ns)
            if k < 0 and self._k < self._cap:   # before the bank existed: at rest at its start
                return self._q_hist[0].copy()
            if t_ns < self.oldest_ns():
                raise MotorHistoryError(
                    f"MotorBank.position_at: t={t_ns} ns is before the kept history "
                    f"(oldest {self.oldest_ns()} ns, history_s={self.cfg.history_s})")
            q0 = self._q_hist[k % self._cap]
            if rem == 0:
                return q0.copy()
            q1 = self._q_hist[(k + 1) % self._cap]
            return q0 + (q1 - q0) * (rem / self._step_ns)

    def sample_at(self, ts_ns: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """For each time in ts_ns (int64, non-decreasing): `position_at(t)` then `moving(tol)`,
        as that sequence of calls gives them (the state of `moving` is the one integrated up to
        that t), in one kernel call (the fake controller samples a burst of encoder reports).
        Times the kept history or the bank's start do not cover go the per-call way."""
        ts = np.ascontiguousarray(ts_ns, dtype=np.int64)
        n = len(ts)
        q, moving = np.empty((n, self.cfg.n)), np.empty(n, dtype=np.bool_)
        with self._lock:
            if n == 0:
                return q, moving
            last_need = -(-(int(ts[-1]) - self._t0) // self._step_ns)
            oldest = self._t0 + max(0, max(self._k, last_need) - self._cap + 1) * self._step_ns
            if int(ts[0]) < max(self._t0, oldest):
                for i in range(n):
                    q[i] = self.position_at(int(ts[i]))
                    moving[i] = self.moving(tol)
                return q, moving
            cfg = self.cfg
            self._k = _sample(self._x, self._v, self._target, self._q_hist, self._k, ts, self._t0,
                              self._step_ns, q, moving, float(tol), self._mode, self._speed,
                              cfg.max_accel, self._dt, cfg.tau_s, self._wn2, self._cdamp, cfg.min_q,
                              cfg.max_q)
        return q, moving

    def history_between(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Steps covering [t0, t1] (the bracketing steps included): times_ns (M,), q (M, n).

        Times before the bank existed are clipped to its first step (it was at rest there).
        """
        with self._lock:
            ring, k0, k1, t0, step = self.history_ring(t0_ns, t1_ns)
            ks = np.arange(k0, k1 + 1)
            return t0 + ks * step, ring[ks % self._cap].copy()

    def history_ring(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, int, int, int, int]:
        """`history_between`'s steps without the copy: (ring, k0, k1, t0 of step 0, step ns),
        the steps k0..k1 being ring[k % len(ring)] at t0 + k * step. The ring changes as the
        bank integrates: hold `self.lock` while reading it (SimWorld's frames read a few steps)."""
        if t1_ns < t0_ns:
            raise MotorError(f"MotorBank history: t1 {t1_ns} < t0 {t0_ns}")
        with self._lock:
            self.advance_to(t1_ns)
            if t0_ns < self.oldest_ns() and self._k >= self._cap:
                raise MotorHistoryError(
                    f"MotorBank history: t0={t0_ns} ns is before the kept history "
                    f"(oldest {self.oldest_ns()} ns)")
            k0 = max(0, (int(t0_ns) - self._t0) // self._step_ns)
            k1 = max(k0, -(-(int(t1_ns) - self._t0) // self._step_ns))
            return self._q_hist, k0, k1, self._t0, self._step_ns

    @property
    def lock(self) -> threading.RLock:
        """The bank's (re-entrant) lock: held, nothing integrates or commands meanwhile."""
        return self._lock


# --- dynamics ------------------------------------------------------------------------------
# One call integrates n steps of all motors into the history ring (a Python loop of ~15 numpy
# calls per 1 kHz step cost ~20 us; here a step is ~20 ns). The arithmetic is the per-step
# numpy code's, operation for operation and in the same order (no fastmath, so no contraction
# or reassociation): trajectories are bit-identical to it (tests/devices/test_serial_motors.py
# keeps that stepper as the reference). The GIL is kept: a call is a microsecond or two, and
# releasing it would hand the GIL to another thread (the renderer's Python glue, the reader)
# several times per encoder report, making the emulator's control loop wait for it back.
@nb.njit("void(float64[::1], float64[::1], float64[::1], float64[:, ::1], int64, int64, int64, "
         "float64, float64, float64, float64, float64, float64, float64, float64)",
         cache=True)
def _advance(x, v, target, hist, k, n, mode, vmax, amax, dt, tau, wn2, cdamp, min_q, max_q):
    cap = hist.shape[0]
    dv = amax * dt
    tol_x = amax * dt * dt
    for _ in range(n):
        for i in range(x.shape[0]):
            xi, vi, ti = x[i], v[i], target[i]
            e = ti - xi
            if mode == 0:                                   # trapezoid
                m = min(vmax, math.sqrt(2.0 * amax * abs(e)))
                v_des = m if e > 0.0 else (-m if e < 0.0 else 0.0 * m)
                v_new = vi + min(max(v_des - vi, -dv), dv)
            elif mode == 1:                                 # first_order
                v_des = min(max(e / tau, -vmax), vmax)
                v_new = vi + min(max(v_des - vi, -dv), dv)
            else:                                           # second_order
                acc = min(max(wn2 * e - cdamp * vi, -amax), amax)
                v_new = min(max(vi + acc * dt, -vmax), vmax)
            x_new = xi + 0.5 * (vi + v_new) * dt
            # land exactly instead of chattering by a fraction of a micrometre around the target
            if abs(ti - x_new) < tol_x and abs(v_new) < dv:
                x_new = ti
                v_new = 0.0
            if x_new <= min_q or x_new >= max_q:
                v_new = 0.0
            x[i] = min(max(x_new, min_q), max_q)
            v[i] = v_new
        k += 1
        hist[k % cap, :] = x


@nb.njit("boolean(float64[::1], float64[::1], float64[::1], float64)", cache=True)
def _moving(target, x, v, tol):
    for i in range(x.shape[0]):
        if abs(target[i] - x[i]) > tol or abs(v[i]) > tol:
            return True
    return False


@nb.njit("int64(float64[::1], float64[::1], float64[::1], float64[:, ::1], int64, int64[::1], int64, "
         "int64, float64[:, ::1], boolean[::1], float64, int64, float64, float64, float64, float64, "
         "float64, float64, float64, float64)", cache=True)
def _sample(x, v, target, hist, k, ts, t0, step, q, moving, tol, mode, vmax, amax, dt, tau, wn2,
            cdamp, min_q, max_q):
    """MotorBank.sample_at's loop: per time, advance_to + position_at + moving, the same
    operations in the same order (so the same bits); returns the new newest step index."""
    cap = hist.shape[0]
    for i in range(ts.shape[0]):
        rel = ts[i] - t0
        need = -((-rel) // step)
        if k < need:
            _advance(x, v, target, hist, k, need - k, mode, vmax, amax, dt, tau, wn2, cdamp,
                     min_q, max_q)
            k = need
        j = rel // step
        rem = rel - j * step
        row = j % cap
        if rem == 0:
            for m in range(q.shape[1]):
                q[i, m] = hist[row, m]
        else:
            f = rem / step
            nxt = (j + 1) % cap
            for m in range(q.shape[1]):
                q[i, m] = hist[row, m] + (hist[nxt, m] - hist[row, m]) * f
        moving[i] = _moving(target, x, v, tol)
    return k
