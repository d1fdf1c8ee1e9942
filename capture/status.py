"""Live counters of a capture session, the status line, and per-thread CPU accounting.

Counters are plain ints bumped under one lock by the pipeline threads; the status thread takes a
snapshot once per interval and prints one line (carriage-return updated on a terminal, a log line
every few intervals otherwise), so back-pressure and drops are always visible.
"""

from __future__ import annotations

import logging
import shutil
import sys
import threading
from dataclasses import asdict, dataclass, field
from typing import IO

import psutil

log = logging.getLogger(__name__)


@dataclass
class Counters:
    frames_in: int = 0              # frames delivered by the camera inside the session window
    frames_written: int = 0
    dropped_camera: int = 0         # the camera reported frames lost before a delivered one
    dropped_queue: int = 0          # the daemon's frame queue was full (back-pressure)
    frame_gaps: int = 0             # frame-number jumps nobody reported (should stay 0)
    frames_nonmonotonic: int = 0    # frames whose time did not increase (dropped, logged)
    encoder_samples: int = 0
    state_drops: int = 0            # encoder states not written (light queue full)
    commands: int = 0
    events: int = 0
    frame_q_max: int = 0
    write_q_max: int = 0
    sync_flags: dict = field(default_factory=dict)   # flag name -> frames

    @property
    def dropped_frames(self) -> int:
        return self.dropped_camera + self.dropped_queue


class Stats:
    """Thread-safe wrapper over Counters."""

    def __init__(self) -> None:
        self._c = Counters()
        self._lock = threading.Lock()

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            setattr(self._c, name, getattr(self._c, name) + n)

    def add_owned(self, name: str, n: int = 1) -> None:
        """`add` for a counter that only the calling thread ever writes (the serial reader's
        encoder_samples, 500 a second): without the lock. The update is a read and a write of
        one attribute, which no other writer can interleave with; snapshots read it as they
        read the rest."""
        c = self._c
        setattr(c, name, getattr(c, name) + n)

    def peak(self, name: str, value: int) -> None:
        with self._lock:
            if value > getattr(self._c, name):
                setattr(self._c, name, value)

    def flag(self, name: str) -> None:
        with self._lock:
            self._c.sync_flags[name] = self._c.sync_flags.get(name, 0) + 1

    def snapshot(self) -> Counters:
        with self._lock:
            d = asdict(self._c)
        return Counters(**d)


def disk_free_bytes(path: str) -> int:
    return shutil.disk_usage(path).free


def format_status(elapsed_s: float, c: Counters, fps: float, enc_hz: float, mb: float,
                  free_bytes: int, frame_q: int, write_q: int) -> str:
    return (f"rec {elapsed_s:6.1f}s  frames {c.frames_written:5d} ({fps:4.1f} fps)  "
            f"drops {c.dropped_frames}  enc {enc_hz:5.0f} Hz  queue {frame_q}/{write_q}  "
            f"{mb:7.1f} MB  disk {free_bytes / 1e9:6.1f} GB free")


class StatusPrinter:
    """Prints status lines: in place on a terminal, every `every`-th as a log line otherwise."""

    def __init__(self, stream: IO[str] | None = None, every: int = 5, enabled: bool = True) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = max(1, every)
        self.enabled = enabled
        self._n = 0

    def show(self, line: str) -> None:
        if not self.enabled:
            return
        self._n += 1
        if self.tty:
            self.stream.write("\r" + line)
            self.stream.flush()
        elif self._n % self.every == 1 or self.every == 1:
            log.info("%s", line)

    def done(self) -> None:
        if self.enabled and self.tty and self._n:
            self.stream.write("\n")
            self.stream.flush()


def thread_cpu_seconds() -> dict[int, float]:
    """CPU time (user + system) of every thread of this process, by native thread id."""
    return {t.id: t.user_time + t.system_time for t in psutil.Process().threads()}
