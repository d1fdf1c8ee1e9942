"""Fast mode back-pressure: the simulated clock is held while frames pile up in the daemon."""

from __future__ import annotations

import queue
import threading
from typing import Any

# frames waiting in the daemon's queues above which the simulated clock is held until they are
# down to PACE_LOW, so a slow encoder loses nothing
PACE_HIGH, PACE_LOW = 6, 2


class Pacer:
    """Holds a clock that can be held (capture.pacing.PacedClock) at the frame queue's high
    mark; a real-time clock cannot be held: there the queues absorb bursts and drops are
    counted, and `pace` does nothing."""

    def __init__(self, clock: Any, frame_q: queue.Queue, ending: threading.Event) -> None:
        self.clock, self.frame_q, self.ending = clock, frame_q, ending
        self._hold_at = getattr(clock, "hold_at", None)
        self._lock = threading.Lock()
        self._hold: int | None = None
        self._blocked = False             # encode waits for simulated time: no hold now
        self.holds = 0

    def pace(self, blocked: bool | None = None) -> None:
        hold_at = self._hold_at
        if hold_at is None:
            return
        with self._lock:
            if blocked is not None:
                self._blocked = blocked
            # frames waiting for the encoder (a slow writer backs up into it: heavy_q.put blocks);
            # each frame taken re-checks, so a hold always ends once the encoder catches up
            backlog = self.frame_q.qsize()
            free = self._blocked or self.ending.is_set()
            if self._hold is None and not free and backlog >= PACE_HIGH:
                self._hold = hold_at(self.clock.now_ns())
                self.holds += 1
            elif self._hold is not None and (free or backlog <= PACE_LOW):
                self.clock.release(self._hold)
                self._hold = None
