"""Injectable clocks: every time the code reads comes through one of these.

The host timeline is int nanoseconds. `HostClock` is CLOCK_MONOTONIC shifted once onto the Unix
epoch, so values look like wall time (Foxglove and Rerun show dates) but never jump with NTP.
`ScaledClock` runs the same timeline `factor` times faster than real time, so the simulated rig
records a 30 s session in a few seconds through the same threads, drivers, sync and writer.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int: ...
    def sleep(self, seconds: float) -> None: ...
    def sleep_until_ns(self, t_ns: int) -> None: ...
    @property
    def factor(self) -> float: ...


class HostClock:
    """Real time. One process-wide epoch anchor so two HostClocks agree."""

    _anchor: tuple[int, int] | None = None
    _lock = threading.Lock()

    def __init__(self) -> None:
        with HostClock._lock:
            if HostClock._anchor is None:
                HostClock._anchor = (time.time_ns(), time.monotonic_ns())
        self._epoch0, self._mono0 = HostClock._anchor

    @property
    def factor(self) -> float:
        return 1.0

    def now_ns(self) -> int:
        return self._epoch0 + (time.monotonic_ns() - self._mono0)

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def sleep_until_ns(self, t_ns: int) -> None:
        self.sleep((t_ns - self.now_ns()) * 1e-9)


def check_factor(factor: float) -> float:
    """A time-scale factor as a float; > 0 or ValueError."""
    if not factor > 0:
        raise ValueError(f"clock factor must be > 0, got {factor}")
    return float(factor)


class ScaledClock:
    """Simulated host time running `factor` times faster than the wall clock."""

    def __init__(self, factor: float = 1.0, start_ns: int | None = None) -> None:
        self._factor = check_factor(factor)
        self._mono0 = time.monotonic_ns()
        self._start = HostClock().now_ns() if start_ns is None else int(start_ns)

    @property
    def factor(self) -> float:
        return self._factor

    def now_ns(self) -> int:
        return self._start + int((time.monotonic_ns() - self._mono0) * self._factor)

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds / self._factor)

    def sleep_until_ns(self, t_ns: int) -> None:
        self.sleep((t_ns - self.now_ns()) * 1e-9)


class ManualClock:
    """Host time that moves only when told to (tests, benchmarks, stepped simulations).

    `sleep` advances the time instead of waiting, so code under test runs at full speed on a
    deterministic timeline.
    """

    factor = 1.0

    def __init__(self, t0: int = 1_000_000_000) -> None:
        self.t = int(t0)

    def now_ns(self) -> int:
        return self.t

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.t += int(seconds * 1e9)

    def sleep_until_ns(self, t_ns: int) -> None:
        self.t = max(self.t, int(t_ns))

    def advance(self, seconds: float) -> int:
        self.sleep(seconds)
        return self.t


@dataclass(frozen=True)
class ClockModel:
    """A device clock on the host timeline: host_ns = a * mcu_us * 1000 + b (the motor
    controller's, fitted from low-round-trip ping/pong exchanges; stored in calibration files)."""

    a: float = 1.0
    b: float = 0.0
    residual_ns: float = float("nan")
    n_samples: int = 0

    def to_host_ns(self, mcu_time_us: int) -> int:
        return int(round(self.a * mcu_time_us * 1000.0 + self.b))

    @property
    def drift_ppm(self) -> float:
        return (self.a - 1.0) * 1e6
