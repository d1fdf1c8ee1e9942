"""The clock-sync pings a motor-controller driver has out, and in fast mode their clock holds.

On a clock that can be held (capture.pacing.PacedClock) a ping holds simulated time until its
pong, or until it has been out PING_HOLD_WALL_S of wall time (lost: the clock must not stand for
it), so the link's wall-time latency does not become simulated round trip, which the factor
would multiply."""

from __future__ import annotations

import itertools
import time
from typing import Any

PING_HOLD_WALL_S = 0.05     # fast mode: a pong later than this (wall) no longer holds the clock
MAX_OUT = 64                # more pings out than this: the old ones are forgotten


class Pings:
    """Reader thread only."""

    def __init__(self, clock: Any) -> None:
        self.clock = clock
        self._tokens = itertools.count(1)
        self._out: dict[int, int] = {}                  # token -> host time sent
        self._holds: dict[int, tuple[int, float]] = {}  # token -> (clock hold, wall time sent)

    def new(self) -> int:
        """A token for the next ping, sent now (and the clock held, where it can be)."""
        token = next(self._tokens) & 0xFFFFFFFF
        if len(self._out) > MAX_OUT:
            self._out.clear()
        t = self.clock.now_ns()
        hold = getattr(self.clock, "hold_at", None)
        if hold is not None:
            self._holds[token] = (hold(t), time.monotonic())
        self._out[token] = t
        return token

    def is_out(self, token: int) -> bool:
        return token in self._out

    def answered(self, token: int) -> int | None:
        """The send time of the ping a pong answers (None: not one of ours, or forgotten)."""
        return self._out.pop(token, None)

    def forget(self) -> None:
        """Pings of an earlier connection are not answered any more."""
        self._out.clear()

    def release(self, token: int | None = None, older_than_s: float | None = None) -> None:
        """Release the hold of one ping (its pong came), of pings out longer than older_than_s
        of wall time, or all (token and age None)."""
        if not self._holds:
            return
        now = time.monotonic()
        for tok, (hold, sent) in list(self._holds.items()):
            if (token is None and older_than_s is None) or tok == token or \
                    (older_than_s is not None and now - sent > older_than_s):
                del self._holds[tok]
                self.clock.release(hold)
