"""Motor (encoder) displacement -> effective tendon displacement: backlash and tendon friction.

What the encoder reads is not what reaches the backbone: the drive has play (backlash: a dead
band the motor crosses before the tendon moves again after a reversal) and the tendon sticks in
the disk holes (Coulomb friction along the routing, which releases progressively as the motor
reverses). Both are rate-independent, so they are modelled by play (backlash) operators, which
depend on the order of the motor samples and never on their timing:

    q_eff = P_b( sum_j w_j P_{r_j}(q_motor) )

P_r is the play operator of half-width r (output follows the input once it is r away, stays put
otherwise), P_b the drive's backlash (half of `backlash_m`), and the weighted sum over radii
r_j = friction_m * j / n, j = 1..n, w_j = 1/n, is a Prandtl-Ishlinskii model of the friction: a
smooth loop whose half-width grows to friction_m/2 on average after a reversal. All zero gives
q_eff = q_motor exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numba as nb
import numpy as np

from tdcr.robot import ConfigError


@dataclass(frozen=True)
class HysteresisConfig:
    """Per-tendon hysteresis, metres of tendon displacement.

    Defaults: 0.25 mm of drive backlash and up to 0.30 mm of friction play per tendon (the
    tendon lags the motor by ~0.2 mm after a reversal). On the default robot 1 mm of tendon
    turns the tip by ~10 deg, so these give ~3.4 mm of tip position difference between the up
    and down sweeps of a 0..45 deg bend (sim.checks.hysteresis_tip_mm): a few mm, visible to the
    camera, as on the paper's rig. Set both to zero for an ideal drive.
    """

    backlash_m: tuple[float, ...] = (0.25e-3,) * 4     # full dead-band width per tendon, m
    friction_m: tuple[float, ...] = (0.30e-3,) * 4     # largest friction play (full width), m
    friction_elements: int = 8                          # play operators in the friction model

    def validate(self, source: str | None = None) -> "HysteresisConfig":
        for name in ("backlash_m", "friction_m"):
            v = getattr(self, name)
            if not isinstance(v, (tuple, list)) or len(v) != 4:
                raise ConfigError(f"hysteresis.{name}", f"must hold 4 values (m), got {v!r}", source)
            for i, x in enumerate(v):
                if not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(x) or x < 0:
                    raise ConfigError(f"hysteresis.{name}[{i}]", f"must be a finite value >= 0 m, got {x!r}",
                                      source)
        n = self.friction_elements
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError("hysteresis.friction_elements", f"must be an integer >= 1, got {n!r}", source)
        return self

    @classmethod
    def zero(cls) -> "HysteresisConfig":
        return cls(backlash_m=(0.0,) * 4, friction_m=(0.0,) * 4)

    @property
    def is_zero(self) -> bool:
        return not any(self.backlash_m) and not any(self.friction_m)

    def to_dict(self) -> dict:
        return {"backlash_m": [float(x) for x in self.backlash_m],
                "friction_m": [float(x) for x in self.friction_m],
                "friction_elements": int(self.friction_elements)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str | None = None) -> "HysteresisConfig":
        if not isinstance(d, Mapping):
            raise ConfigError("hysteresis", f"must be a mapping, got {d!r}", source)
        known = {"backlash_m", "friction_m", "friction_elements"}
        kw: dict[str, Any] = {}
        for key, v in d.items():
            if key not in known:
                raise ConfigError(f"hysteresis.{key}", f"unknown key (known: {', '.join(sorted(known))})",
                                  source)
            if key != "friction_elements":
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    v = (float(v),) * 4                      # one value for all four tendons
                elif isinstance(v, (list, tuple)):
                    v = tuple(v)
            kw[key] = v
        return cls(**kw).validate(source)


def _play(x: np.ndarray, y: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Play operator: y moves only when x is more than r away from it."""
    return np.clip(y, x - r, x + r)


@nb.njit(cache=True, nogil=True)
def _clip(y, lo, hi):
    """np.clip's float rule, for bit-equal results: max first (y unless lo is larger), then min."""
    y = y if not (lo > y) else lo
    return y if not (hi < y) else hi


# keeps the interpreter lock: a call is a few microseconds, and a release lets any thread that
# waits for the lock take it, which can cost the frame a switch interval (5 ms) to get it back
@nb.njit(cache=True)
def _feed(seq, fric, out, radii, weights, backlash, no_friction, last):
    """`TendonHysteresis.update` for each row of seq in order, in place on fric (n, 4), out (4,)
    and last (4,): the same operations as the numpy form (the weighted sum over the n plays
    accumulated row by row from the first, as numpy sums an (n, 4) array over axis 0)."""
    n = fric.shape[0]
    mid = np.empty(4)
    for t in range(seq.shape[0]):
        for i in range(4):
            q = seq[t, i]
            for j in range(n):
                fric[j, i] = _clip(fric[j, i], q - radii[j, i], q + radii[j, i])
            if no_friction[i]:
                mid[i] = q
            else:
                acc = weights[0, 0] * fric[0, i]
                for j in range(1, n):
                    acc = acc + weights[j, 0] * fric[j, i]
                mid[i] = acc
            out[i] = _clip(out[i], mid[i] - backlash[i], mid[i] + backlash[i])
            last[i] = q


class TendonHysteresis:
    """Stateful, rate-independent map from successive motor samples (time order) to q_eff."""

    def __init__(self, cfg: HysteresisConfig | None = None) -> None:
        self.cfg = (cfg or HysteresisConfig()).validate()
        n = self.cfg.friction_elements
        fr = 0.5 * np.asarray(self.cfg.friction_m, dtype=float)          # half-widths
        self._radii = fr[None, :] * (np.arange(1, n + 1)[:, None] / n)   # (n, 4)
        self._weights = np.full((n, 1), 1.0 / n)
        self._backlash = 0.5 * np.asarray(self.cfg.backlash_m, dtype=float)
        self._no_friction = fr == 0.0          # exact identity, no rounding from the sum
        self.reset()

    def reset(self, q: np.ndarray | None = None) -> None:
        """Relaxed state at motor position q (default 0): every play centred, q_eff = q."""
        q0 = np.zeros(4) if q is None else self._check(q)
        self._fric = np.repeat(q0[None, :], self._radii.shape[0], axis=0)
        self._out = q0.copy()
        self._last_motor = q0.copy()

    def update(self, q_motor) -> np.ndarray:
        """Feed the next motor sample (4,), m; returns the effective tendon displacement (4,)."""
        q = self._check(q_motor)
        self._fric = _play(q[None, :], self._fric, self._radii)
        mid = np.where(self._no_friction, q, (self._weights * self._fric).sum(axis=0))
        self._out = _play(mid, self._out, self._backlash)
        self._last_motor = q
        return self._out.copy()

    def feed(self, q_motor_seq) -> None:
        """`update` with each row of a (T, 4) sequence in time order, in one compiled pass (the
        same results bit for bit, tests/sim/test_sim_hysteresis.py); nothing returned."""
        seq = np.ascontiguousarray(q_motor_seq, dtype=float)
        if seq.ndim != 2 or seq.shape[1] != 4 or not np.all(np.isfinite(seq)):
            raise ValueError(f"q_motor_seq: expected (T, 4) finite displacements (m), got shape {seq.shape}")
        if not len(seq):
            return
        fric, out, last = self._fric.copy(), self._out.copy(), np.empty(4)
        _feed(seq, fric, out, self._radii, self._weights, self._backlash, self._no_friction, last)
        self._fric, self._out, self._last_motor = fric, out, last

    def update_many(self, q_motor_seq) -> np.ndarray:
        """Feed (T, 4) samples in time order; returns (T, 4) effective displacements.

        The operators only see the samples: a reversal between two samples is cut off at the
        samples, so feed the motor history at its own rate (encoder reports), not at frame rate."""
        seq = np.asarray(q_motor_seq, dtype=float)
        if seq.ndim != 2 or seq.shape[1] != 4:
            raise ValueError(f"q_motor_seq: expected shape (T, 4), got {seq.shape}")
        return np.array([self.update(q) for q in seq]).reshape(-1, 4)

    @property
    def q_eff(self) -> np.ndarray:
        return self._out.copy()

    @property
    def q_motor(self) -> np.ndarray:
        return self._last_motor.copy()

    def copy(self) -> "TendonHysteresis":
        """An independent copy of the state (for look-ahead without disturbing this one)."""
        other = TendonHysteresis.__new__(TendonHysteresis)
        other.cfg, other._radii, other._weights = self.cfg, self._radii, self._weights
        other._backlash, other._no_friction = self._backlash, self._no_friction
        other._fric, other._out = self._fric.copy(), self._out.copy()
        other._last_motor = self._last_motor.copy()
        return other

    @staticmethod
    def _check(q) -> np.ndarray:
        a = np.asarray(q, dtype=float).reshape(-1)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise ValueError(f"q_motor: expected 4 finite displacements (m), got {q!r}")
        return a
