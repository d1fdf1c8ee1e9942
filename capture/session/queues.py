"""The queues between a session's threads."""

from __future__ import annotations

from collections import deque
from typing import Any, Iterator

STOP = object()          # the end of a frame or write queue: the reading thread ends


class LightQueue:
    """The writer's queue of small messages (encoder reports, commands, events), many a frame.

    A deque: its append and popleft are atomic, so a message costs a tenth of queue.Queue's
    lock and condition round trip each way. Encoder reports are refused past `maxsize` (the
    caller counts them); events and commands are always taken (the writer drains it every
    50 ms)."""

    def __init__(self, maxsize: int) -> None:
        self._d: deque = deque()
        self.maxsize = int(maxsize)

    def put(self, item: Any) -> None:
        self._d.append(item)

    def offer(self, item: Any) -> bool:
        """Append unless `maxsize` items wait already; False: not taken."""
        if len(self._d) >= self.maxsize:
            return False
        self._d.append(item)
        return True

    def drain(self) -> Iterator[Any]:
        """The items waiting, oldest first, each removed as it is yielded (and those that
        arrive meanwhile)."""
        d = self._d
        while True:
            try:
                yield d.popleft()
            except IndexError:
                return

    def qsize(self) -> int:
        return len(self._d)
