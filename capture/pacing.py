"""A fast-mode clock the simulated rig can hold: simulated time waits for the simulator.

`ScaledClock` runs `factor` times faster than the wall clock whatever the simulator does, so
when the fake camera's renderer (or the daemon) is slower than that, frames are lost. A
`PacedClock` runs at `factor` too, but any party may put a *hold* at a simulated instant: the
clock stops there (time never passes the earliest hold) until the hold is released, then goes
on from that instant. The fake D435 holds each frame's delivery time while it renders it, the
daemon holds "last frame processed + lookahead" while it encodes, so fast mode runs as fast as
the slowest of them allows and loses nothing. Real time (`HostClock`) has no holds: there the
devices and the daemon must keep up, as on the rig.

Thread-safe; `now_ns` is monotonic. Waiting (`sleep`, `sleep_until_ns`) follows the held clock.
"""

from __future__ import annotations

import itertools
import threading
import time

from tdcr.clock import HostClock, check_factor


class PacedClock:
    """Simulated host time at `factor` x real time that never passes a held instant."""

    def __init__(self, factor: float = 1.0, start_ns: int | None = None) -> None:
        self._factor = check_factor(factor)
        self._mono0 = time.monotonic_ns()
        self._start = HostClock().now_ns() if start_ns is None else int(start_ns)
        self._debt = 0                      # simulated ns the clock stood still
        self._holds: dict[int, int] = {}    # token -> simulated instant
        self._ids = itertools.count(1)
        self._cond = threading.Condition()
        self.held_wall_s = 0.0              # wall time spent standing at a hold (diagnostics)
        self._stood_since: float | None = None

    @property
    def factor(self) -> float:
        return self._factor

    def _raw(self) -> int:
        return self._start + int((time.monotonic_ns() - self._mono0) * self._factor) - self._debt

    def _now_locked(self) -> int:
        raw = self._raw()
        if self._holds:
            lim = min(self._holds.values())
            if raw >= lim:
                if self._stood_since is None:
                    self._stood_since = time.monotonic()
                return lim
        return raw

    def now_ns(self) -> int:
        with self._cond:
            return self._now_locked()

    def set_factor(self, factor: float) -> None:
        """Run at `factor` from now on; the timeline goes on from the current instant."""
        factor = check_factor(factor)
        with self._cond:
            mono = time.monotonic_ns()
            self._start = self._start + int((mono - self._mono0) * self._factor) - self._debt
            self._mono0, self._debt, self._factor = mono, 0, factor
            self._cond.notify_all()

    # ------------------------------------------------------------ holds
    def hold_at(self, t_ns: int) -> int:
        """Stop the clock at t_ns (or now, if that has passed) until `release(token)`."""
        with self._cond:
            now = self._now_locked()
            token = next(self._ids)
            self._holds[token] = max(int(t_ns), now)
            return token

    def release(self, token: int | None) -> None:
        if token is None:
            return
        with self._cond:
            t = self._holds.get(token)
            if t is None:
                return
            lim = min(self._holds.values())
            raw = self._raw()
            del self._holds[token]
            if t == lim and raw > lim:
                nxt = min(self._holds.values()) if self._holds else None
                if nxt is None or nxt > lim:
                    self._debt += raw - lim       # go on from the instant it stood at
                    if self._stood_since is not None:
                        self.held_wall_s += time.monotonic() - self._stood_since
                        self._stood_since = None
            self._cond.notify_all()

    def move_hold(self, token: int | None, t_ns: int) -> int:
        """Replace a hold by one at t_ns (a moving limit); returns the new token."""
        new = self.hold_at(t_ns)
        self.release(token)
        return new

    # ------------------------------------------------------------ waiting
    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.sleep_until_ns(self.now_ns() + int(seconds * 1e9))

    def sleep_until_ns(self, t_ns: int) -> None:
        while True:
            with self._cond:
                now = self._now_locked()
                if now >= t_ns:
                    return
                held = bool(self._holds) and now >= min(self._holds.values())
                wall = (t_ns - now) * 1e-9 / self._factor
                if held:                          # standing: a release notifies; the poll is for
                    # what no release announces (an encoder report the encoder thread waits for)
                    self._cond.wait(min(wall, 0.005) if wall > 0 else 0.005)
                    continue
            time.sleep(min(wall, 0.05))
