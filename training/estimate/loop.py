"""Live estimation at camera rate: the newest frame goes to the model, the rest are counted.

The frame source (the capture daemon's encode thread) calls `LiveEstimator.on_frame` for every
frame; that call only extends the tendon history and leaves the frame in a one-frame slot, so it
never blocks the capture and nothing queues: a frame still in the slot when the next one comes is
replaced and counted as skipped. One worker thread takes the newest frame, runs the model and the
shape fit and hands the estimate to the sinks (sidecar, Rerun view, statistics). A gap in the
frames (dropped, or sync-flagged as the dataset excludes) restarts the history: it is reported once
and estimates resume when the window is full again.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .history import FrameHistory, HistoryPolicy
from .sidecar import Estimate

log = logging.getLogger(__name__)


@dataclass
class LiveFrame:
    t_ns: int
    frame_number: int
    history: np.ndarray              # [T, 4] float32
    sync_flags: int
    rgb: np.ndarray                  # HxWx3 uint8, the camera's frame
    truth: Any = None                # tdcr.SimTruth on the simulated rig


class LatestSlot:
    """A mailbox of one: `put` replaces what was not taken yet (and counts it), `take` waits."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self._closed = False
        self.replaced = 0                # items overwritten before they were taken, in total
        self._replaced_since_take = 0

    def put(self, item: Any) -> bool:
        """Never blocks; False when an untaken item was replaced."""
        with self._cond:
            fresh = self._item is None
            if not fresh:
                self.replaced += 1
                self._replaced_since_take += 1
            self._item = item
            self._cond.notify()
            return fresh

    def take(self, timeout: float | None = None) -> tuple[Any, int] | None:
        """(item, items replaced since the last take), or None when closed and empty / timed out."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            if self._item is None:
                return None
            item, n = self._item, self._replaced_since_take
            self._item, self._replaced_since_take = None, 0
            return item, n

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed


@dataclass
class LiveStats:
    frames: int = 0                   # frames seen
    estimates: int = 0
    skipped: int = 0                  # frames with a full history the model had no time for
    no_history: int = 0               # frames without a full window (start, after a gap)
    gaps: int = 0                     # history restarts
    errors: int = 0
    latency_ns: list[int] = field(default_factory=list)
    arrival_ns: list[int] = field(default_factory=list)      # frame time -> handed to the estimator
    compute_ns: list[int] = field(default_factory=list)      # model + shape fit per estimate
    truth_sq_m2: list[float] = field(default_factory=list)   # per estimate: mean squared error vs truth
    first_estimate_ns: int | None = None
    last_estimate_ns: int | None = None

    def summary(self) -> dict:
        lat = np.array(self.latency_ns, float) * 1e-6
        span = ((self.last_estimate_ns or 0) - (self.first_estimate_ns or 0)) * 1e-9
        out = {"frames": self.frames, "estimates": self.estimates, "skipped_frames": self.skipped,
               "frames_without_history": self.no_history, "history_restarts": self.gaps,
               "errors": self.errors,
               "estimate_hz": (self.estimates - 1) / span if self.estimates > 1 and span > 0 else 0.0,
               "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
               "latency_p95_ms": float(np.percentile(lat, 95)) if lat.size else None,
               "latency_max_ms": float(lat.max()) if lat.size else None}
        arr = np.array(self.arrival_ns, float) * 1e-6
        comp = np.array(self.compute_ns, float) * 1e-6
        out["arrival_p50_ms"] = float(np.percentile(arr, 50)) if arr.size else None
        out["compute_p50_ms"] = float(np.percentile(comp, 50)) if comp.size else None
        out["live_rmse_truth_mm"] = (float(np.sqrt(np.mean(self.truth_sq_m2)) * 1e3)
                                     if self.truth_sq_m2 else None)
        return out


def truth_points(truth: Any, markers: list[int]) -> np.ndarray | None:
    """The simulator's true backbone points at the model's markers [K, 3] (what labels measure)."""
    if truth is None:
        return None
    pts = np.asarray(truth.backbone_at_markers_base, float).reshape(-1, 3)
    if not markers or max(markers) > len(pts):
        return None
    return pts[[m - 1 for m in markers]]


class LiveEstimator:
    """Turns frames into estimates on its own thread; see the module docstring.

    `make_worker()` runs on the worker thread when the first frame is there and returns
    `estimate(frame: LiveFrame) -> (points [K, 3], control [5, 3], curve [M, 3], curve_s [M])`
    (it builds the preprocessor, which may need the opened camera). `sinks` get every Estimate
    with its frame. `now_ns` is the rig's host clock; `event(level, name, text)` reports to
    /rig/events (settable later, when the session exists).
    """

    def __init__(self, policy: HistoryPolicy, markers: list[int], make_worker: Callable[[], Callable],
                 now_ns: Callable[[], int], sinks: list[Callable[[Estimate, LiveFrame], None]] | None = None,
                 event: Callable[[str, str, str], None] | None = None, event_interval_s: float = 1.0) -> None:
        self.history = FrameHistory(policy)
        self.markers = list(markers)
        self.make_worker = make_worker
        self.now_ns = now_ns
        self.sinks = list(sinks or [])
        self.event = event
        self.slot = LatestSlot()
        self.stats = LiveStats()
        self._estimating = False          # the history was full at the previous frame
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._pending_skips = 0
        self._last_skip_event = 0.0
        self._event_interval = event_interval_s
        self.error: BaseException | None = None
        self.listeners: list[Callable[[str, str, str], None]] = []   # also told of every event (the view)

    # -- producer side (the capture's thread): must not block ---------------------------------

    def _event(self, level: str, name: str, text: str) -> None:
        if self.event is None:      # the capture's event() logs what it records
            getattr(log, "warning" if level in ("warning", "error") else "info")("%s: %s", name, text)
        for fn in ([self.event] if self.event is not None else []) + self.listeners:
            try:
                fn(level, name, text)
            except Exception:       # reporting must never stop the capture
                log.exception("could not report event %s", name)

    def on_frame(self, t_ns: int, frame_number: int, q, flags: int, rgb: np.ndarray, truth: Any = None) -> None:
        if self.error is not None and self.slot.closed:
            return                      # the worker could not start: the capture goes on alone
        try:
            self.stats.frames += 1
            reason = self.history.push(t_ns, frame_number, q, flags)
            if reason is not None and self._estimating:
                self.stats.gaps += 1
                self._event("warning", "estimate_gap",
                            f"history restarted at frame {frame_number} ({reason}); estimates resume "
                            f"after {self.history.policy.length} good frames")
            window = self.history.window()
            if window is None:
                self.stats.no_history += 1
                self._estimating = False
                return
            self._estimating = True
            self.stats.arrival_ns.append(int(self.now_ns()) - int(t_ns))
            hist, _, wflags = window
            self.slot.put(LiveFrame(int(t_ns), int(frame_number), hist, int(wflags), rgb, truth))
        except Exception:
            self.stats.errors += 1
            log.exception("live estimation: frame %s", frame_number)

    def on_capture_frame(self, frame: Any, sync: Any, truth: Any, event: Callable | None = None) -> None:
        """The capture daemon's per-frame hook (capture.daemon.record(on_frame=...))."""
        if event is not None and self.event is None:
            self.event = event
        self.on_frame(int(sync.timestamp), int(sync.frame_number), sync.q, int(sync.flags), frame.color, truth)

    # -- worker side ----------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="estimate", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Finish the frame in hand (and the one in the slot), then end the worker."""
        self.slot.close()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("the estimate thread did not finish within %.0f s", timeout)
        self._report_skips(force=True)

    def _report_skips(self, force: bool = False) -> None:
        with self._lock:
            n = self._pending_skips
            now = time.monotonic()
            if n == 0 or (not force and now - self._last_skip_event < self._event_interval):
                return
            self._pending_skips = 0
            self._last_skip_event = now
        self._event("warning", "estimate_skipped",
                    f"{n} frame(s) skipped: the model is slower than the camera (newest frame estimated; "
                    f"{self.stats.skipped} skipped in total)")

    def _run(self) -> None:
        estimate = None
        while True:
            got = self.slot.take(timeout=0.2)
            if got is None:
                if self.slot.closed:
                    break
                continue
            if estimate is None:        # at the first frame: the devices are open by then
                try:
                    estimate = self.make_worker()
                except BaseException as exc:
                    self.error = exc
                    self._event("error", "estimate_failed", f"live estimation cannot start: {exc}")
                    self.slot.close()
                    return
            frame, skipped = got
            if skipped:
                with self._lock:
                    self.stats.skipped += skipped
                    self._pending_skips += skipped
            c0 = time.perf_counter_ns()
            try:
                points, control, curve, curve_s = estimate(frame)
            except Exception as exc:
                self.stats.errors += 1
                if self.error is None:
                    self.error = exc
                log.exception("estimate of frame %d failed", frame.frame_number)
                continue
            published = int(self.now_ns())
            self.stats.compute_ns.append(time.perf_counter_ns() - c0)
            est = Estimate(frame.t_ns, frame.frame_number, self.markers, points, control, curve, curve_s,
                           published, published - frame.t_ns, skipped, frame.sync_flags)
            st = self.stats
            st.estimates += 1
            st.latency_ns.append(est.latency_ns)
            st.first_estimate_ns = st.first_estimate_ns or published
            st.last_estimate_ns = published
            tp = truth_points(frame.truth, self.markers)
            if tp is not None:
                st.truth_sq_m2.append(float(np.mean(np.sum((points - tp) ** 2, axis=1))))
            for sink in self.sinks:
                try:
                    sink(est, frame)
                except Exception:
                    self.stats.errors += 1
                    log.exception("estimate sink %s failed", getattr(sink, "__name__", sink))
            self._report_skips()
