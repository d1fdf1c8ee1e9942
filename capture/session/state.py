"""What a session's threads share: queues, counters, the stop request, events, thread ids."""

from __future__ import annotations

import errno
import logging
import queue
import threading
import time
from typing import Any, Callable

from capture import writer as W
from capture.program import Program, Trajectory
from capture.session.backpressure import Pacer
from capture.session.config import SessionConfig
from capture.session.queues import LightQueue
from capture.status import Stats
from capture.sync import CameraClockFit, EncoderHistory
from tdcr import messages as M
from tdcr.clock import Clock

log = logging.getLogger(__name__)

# errors of the machine the session records on (full disk, quota, read-only or failing file
# system), reported in one line: a traceback would only hide the message
ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EFBIG})


class Session:
    """One recording's shared state; the phases and the thread loops work on it."""

    def __init__(self, cfg: SessionConfig, rig: Any, program: Program, traj: Trajectory,
                 stop: threading.Event, on_frame: Callable[..., None] | None = None) -> None:
        self.cfg, self.rig, self.program, self.traj = cfg, rig, program, traj
        self.on_frame = on_frame               # record()'s per-frame hook (live estimation)
        self.clock: Clock = rig.clock
        self.stop_request = stop
        self.stats = Stats()
        self.history = EncoderHistory(nominal_period_ns=2_000_000)
        self.cam_fit = CameraClockFit()
        self.frame_q: queue.Queue = queue.Queue(maxsize=cfg.frame_queue)
        self.heavy_q: queue.Queue = queue.Queue(maxsize=cfg.write_queue)
        self.light_q = LightQueue(maxsize=200_000)
        self.event_lock = threading.Lock()
        self.last_event_ns = 0
        self.stop_reason = ""
        self.reason_lock = threading.Lock()
        self.ending = threading.Event()        # stop acquiring (camera, program)
        self.camera_done = threading.Event()
        # the threads that need the clock to go on have ended: the camera thread, which takes
        # the driver's frames until then (a fast-mode camera holds the clock at a frame nobody
        # takes), may end too
        self.camera_release = threading.Event()
        self.encode_done = threading.Event()
        self.serial_open = True
        self.thread_ids: dict[str, int] = {}
        self.thread_cpu: dict[str, float] = {}
        self.t_start = 0
        self.t_end = 0
        self.last_frame_ns: int | None = None
        self.first_frame = -1
        self.last_frame = -1
        self.camera_away_after: int | None = None   # the camera was away at the end, since this frame
        self.queue_drops_pending = 0           # frames the daemon dropped since the last written one
        self.writer: W.RecordingWriter | None = None
        self.error: BaseException | None = None
        self.pacer = Pacer(self.clock, self.frame_q, self.ending)
        self.serial_sink: Any = None           # capture.session.serial_sink.SerialSink, once open

    def register_thread(self, name: str) -> None:
        self.thread_ids[name] = threading.get_native_id()

    def thread_body(self, name: str, fn: Callable[[], None]) -> Callable[[], None]:
        """`fn` that records its thread's own CPU time as it ends (psutil cannot see dead threads)."""
        def body() -> None:
            try:
                fn()
            finally:
                self.thread_cpu[name] = time.thread_time()
        return body

    def request_stop(self, reason: str) -> None:
        with self.reason_lock:
            if not self.stop_reason:
                self.stop_reason = reason
                log.info("stopping: %s", reason)
        self.ending.set()

    def event(self, level: str, name: str, text: str) -> None:
        """Queue a /rig/events entry; times strictly increase across all threads."""
        with self.event_lock:
            t = max(self.clock.now_ns(), self.last_event_ns + 1)
            self.last_event_ns = t
            self.light_q.put((M.TOPIC_EVENTS, W.event_message(t, level, name, text), t))
        self.stats.add("events")
        getattr(log, "warning" if level in ("warning", "error", "fatal") else "info")("event %s: %s", name, text)

    def fail(self, where: str, exc: BaseException) -> None:
        if isinstance(exc, OSError) and exc.errno in ENVIRONMENT_ERRNOS:
            # the disk or the file system, not a bug: one line (the traceback for --debug logs)
            log.error("%s failed: %s", where, exc)
            log.debug("%s failed", where, exc_info=exc)
        else:
            log.exception("%s failed", where)
        if self.error is None:
            self.error = exc
        self.request_stop(f"error in {where}: {exc}")

    def drain_light(self, w: W.RecordingWriter) -> None:
        for topic, msg, t in self.light_q.drain():
            w.write(topic, msg, t)
