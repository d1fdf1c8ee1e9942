"""The capture daemon: drives a motion program while recording camera, encoders and commands.

Threads (each owns one job; queues between them are bounded, their depth and every drop counted):

  camera    camera.read() -> frame queue (full: the frame is dropped, counted, logged)
  serial    the controller's reader calls back per encoder report -> history + light queue
  program   streams the program's tendon targets to the controller at rate_hz
  encode    frame -> tendon state at mid-exposure (sync) -> JPEG / depth / sim truth -> write queue
  writer    the only owner of the MCAP file; closes a chunk at least every flush_interval_s
  status    live status line, disk space, device gaps and timeouts

The session window is [t_start, t_start + duration) on the host clock; the program starts at
t_start. Everything stops cleanly (file finished and renamed) on duration, Ctrl-C/SIGTERM, disk
nearly full, or a device gone longer than its timeout; a device gap is recorded in /rig/events.
"""

from __future__ import annotations

import gc
import logging
import math
import queue
import signal
import socket
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from capture import writer as W
from capture.cameras.base import CameraConfig, RGBDFrame
from capture.motors.base import EncoderSample
from capture.program import Program, Trajectory, load_program
from capture.status import Stats, StatusPrinter, disk_free_bytes, format_status, thread_cpu_seconds
from capture.sync import CameraClockFit, EncoderHistory
from tdcr import messages as M
from tdcr.clock import Clock

log = logging.getLogger(__name__)


class CaptureError(RuntimeError):
    """A session could not start or had to stop on an error; the message says why."""


@dataclass
class SessionConfig:
    rig: str = "fake"                       # "fake" or a rig.yaml path
    program: str = "programs/cycles.yaml"
    load: str = "free"                      # free | fe1 | fe2 | fe3 (sim.loads presets)
    out_dir: str = "recordings"
    duration_s: float | None = None         # None: the program's duration + tail_s
    tail_s: float = 0.5                     # recorded after the program ends (robot at rest)
    operator: str = ""
    note: str = ""
    fast: bool = False                      # simulated rig only: run on a capture.pacing.PacedClock
    fast_factor: float = 0.0                # x real time; 0: capture.rig.DEFAULT_FAST_FACTOR (8)
    render_process: bool = False            # simulated rig: its camera renders in a child process
    calibration: str | None = None          # calibration.json (else the rig's / sim truth)
    color_format: str = "jpeg"
    compression: str = "zstd"               # MCAP chunks: zstd (smaller) | lz4 (less CPU) | none
    zstd_level: int = 1                     # 1: half the CPU of 3 for ~12 % bigger files
    jpeg_quality: int = 90
    fps: int = 30
    width: int = 640
    height: int = 480
    session_name: str | None = None         # default: <UTC time>_<load>_<program>
    min_free_mb: float = 1024.0             # stop (cleanly) below this much free disk
    device_timeout_s: float = 10.0          # a device gone this long ends the session
    gap_after_s: float = 0.5                # no data this long counts as a device gap
    sync_wait_s: float = 0.1                # how long a frame waits for an encoder sample after it
    settle_s: float = 1.0                   # devices stream at least this long before the session
    camera_offset_quantile: float = 0.03    # camera clock line: this quantile above the envelope
    settle_max_s: float = 5.0               # ... and until both clock fits have their drift, or this
    frame_queue: int = 32
    write_queue: int = 32
    flush_interval_s: float = 0.5
    status: bool = True
    status_interval_s: float = 1.0
    seed: int = 0

    def writer_config(self) -> W.WriterConfig:
        return W.WriterConfig(color_format=self.color_format, jpeg_quality=self.jpeg_quality,
                              flush_interval_s=self.flush_interval_s, compression=self.compression,
                              zstd_level=self.zstd_level)

    def camera_config(self, serial: str | None = None) -> CameraConfig:
        return CameraConfig(serial=serial, width=self.width, height=self.height, fps=self.fps,
                            reconnect_timeout_s=self.device_timeout_s,
                            clock_offset_quantile=self.camera_offset_quantile)


@dataclass
class SessionSummary:
    path: str
    session: str
    stop_reason: str
    frames: int
    dropped_frames: int
    dropped_camera: int
    dropped_queue: int
    frame_gaps: int                     # frame-number jumps not reported by anyone (expect 0)
    first_frame: int
    last_frame: int
    encoder_samples: int
    encoder_rate_hz: float
    commands: int
    events: int
    duration_s: float                   # host-clock seconds recorded
    wall_s: float
    fps: float
    bytes: int
    mb_per_s: float                     # per recorded second
    frame_q_max: int
    write_q_max: int
    sync_flags: dict = field(default_factory=dict)
    thread_cpu_s: dict = field(default_factory=dict)   # daemon thread name -> CPU seconds
    sim_thread_cpu_s: dict = field(default_factory=dict)  # simulated devices' threads (fake rig)
    daemon_cpu_s: float = 0.0
    process_cpu_s: float = 0.0
    clock_factor: float = 1.0
    clock_held_wall_s: float = 0.0      # fast mode: wall time the simulated clock stood still
    camera_latency_s: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        return (f"{self.path}: {self.frames} frames in {self.duration_s:.1f} s ({self.fps:.1f} fps), "
                f"{self.dropped_frames} dropped, encoders {self.encoder_rate_hz:.0f} Hz, "
                f"{self.bytes / 1e6:.1f} MB, stop: {self.stop_reason}")


_STOP = object()
CONTROLLER_EVENT_LEVELS = {"disconnected": "error", "reconnect_timeout": "error", "controller_event": "error",
                           "reconnected": "warning", "clock_reset": "warning", "nack": "warning",
                           "report_gap": "warning", "crc_errors": "warning"}
# fast mode (a clock that can be held): frames waiting in the daemon's queues above which the
# simulated clock is held until they are down to PACE_LOW, so a slow encoder loses nothing
PACE_HIGH, PACE_LOW = 6, 2
ACK_TIMEOUT_S = 0.5        # a command unanswered this long is logged as such in /tendons/command
SETTLE_CAMERA_FRAMES = 15       # frames in the camera's clock fit before a session starts
# driver threads that are the daemon's work (the sim's own threads, fake-d435/fake-controller, are not)
DRIVER_THREADS = ("realsense-reader", "motor-reader")
SIM_THREADS = ("fake-d435", "fake-controller")    # the simulated rig's devices (not the daemon)


class LightQueue:
    """The writer's queue of small messages (encoder reports, commands, events), many a frame.

    A deque: its append and popleft are atomic, so a message costs a tenth of queue.Queue's
    lock and condition round trip each way. Encoder reports are refused past `maxsize` (the
    caller counts them); events and commands are always taken (they never waited long on the
    old queue's bound either: the writer drains it every 50 ms)."""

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

    def drain(self) -> Any:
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


_F64, _I64 = np.dtype(np.float64), np.dtype(np.int64)
_TendonState = M.TendonState


def _floats(v: Any) -> list[float]:
    """A float vector as a list for protobuf; ndarray.tolist() gives the same floats ~3x faster
    (the driver's float64 arrays take the first test, the cheapest)."""
    if type(v) is np.ndarray and (v.dtype is _F64 or v.dtype.kind == "f"):
        return v.tolist()
    if isinstance(v, np.ndarray) and v.dtype.kind == "f":
        return v.tolist()
    return [float(x) for x in v]


def _ints(v: Any) -> list[int]:
    if type(v) is np.ndarray and (v.dtype is _I64 or v.dtype.kind in "iu"):
        return v.tolist()
    if isinstance(v, np.ndarray) and v.dtype.kind in "iu":
        return v.tolist()
    return [int(x) for x in v]


class _Session:
    """One recording; `run()` blocks until it ended and returns the summary."""

    def __init__(self, cfg: SessionConfig, rig: Any, program: Program, traj: Trajectory,
                 stop: threading.Event, on_frame: Callable[..., None] | None = None) -> None:
        self.cfg, self.rig, self.program, self.traj = cfg, rig, program, traj
        self.on_frame = on_frame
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
        self.last_state_ns = 0
        self.reorder_reported = False
        self._serial_registered = False
        self._pending_cmds: deque = deque()    # (TendonCommand, ack deadline ns), program thread only
        self.stop_reason = ""
        self.reason_lock = threading.Lock()
        self.ending = threading.Event()        # stop acquiring (camera, program)
        self.camera_done = threading.Event()
        self.encode_done = threading.Event()
        self.serial_open = True
        self.thread_ids: dict[str, int] = {}
        self.thread_cpu: dict[str, float] = {}
        self.t_start = 0
        self.t_end = 0
        self.last_frame_ns: int | None = None
        self.first_frame = -1
        self.last_frame = -1
        self.queue_drops_pending = 0           # frames the daemon dropped since the last written one
        self.writer: W.RecordingWriter | None = None
        self.error: BaseException | None = None
        self._pace_lock = threading.Lock()
        self._pace_hold: int | None = None
        self._pace_blocked = False             # encode waits for simulated time: no hold now
        self.pace_holds = 0

    # ------------------------------------------------------------ helpers
    def _register_thread(self, name: str) -> None:
        self.thread_ids[name] = threading.get_native_id()

    def _thread_done(self, name: str) -> None:
        """A pipeline thread's own CPU time, taken as it ends (psutil cannot see dead threads)."""
        self.thread_cpu[name] = time.thread_time()

    def _run_thread(self, name: str, fn: Callable[[], None]) -> Callable[[], None]:
        def body() -> None:
            try:
                fn()
            finally:
                self._thread_done(name)
        return body

    def pace(self, blocked: bool | None = None) -> None:
        """Fast mode back-pressure: hold the simulated clock while frames pile up in the daemon
        (a real-time clock cannot be held: there the queues absorb bursts and drops are counted)."""
        hold_at = getattr(self.clock, "hold_at", None)
        if hold_at is None:
            return
        with self._pace_lock:
            if blocked is not None:
                self._pace_blocked = blocked
            # frames waiting for the encoder (a slow writer backs up into it: heavy_q.put blocks);
            # each frame taken re-checks, so a hold always ends once the encoder catches up
            backlog = self.frame_q.qsize()
            free = self._pace_blocked or self.ending.is_set()
            if self._pace_hold is None and not free and backlog >= PACE_HIGH:
                self._pace_hold = hold_at(self.clock.now_ns())
                self.pace_holds += 1
            elif self._pace_hold is not None and (free or backlog <= PACE_LOW):
                self.clock.release(self._pace_hold)
                self._pace_hold = None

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

    def _fail(self, where: str, exc: BaseException) -> None:
        log.exception("%s failed", where)
        if self.error is None:
            self.error = exc
        self.request_stop(f"error in {where}: {exc}")

    # ------------------------------------------------------------ serial
    def on_sample(self, s: EncoderSample) -> None:
        """Controller reader thread: must not block.

        Once per encoder report (500 a second), so its Python is kept short: the sample's
        count goes to a counter only this thread writes (no lock), and the message is built
        from the driver's arrays by one tolist() each (the same floats and ints)."""
        if not self._serial_registered:
            self._serial_registered = True
            self._register_thread("serial")
        if not self.serial_open:
            return
        t = s.host_ns
        if type(t) is not int:
            t = int(t)
        if not self.history.add(s) and not self.reorder_reported:
            self.reorder_reported = True
            self.event("warning", "encoder_time_not_increasing",
                       f"encoder report {s.seq} at {t} ns is not after the previous one; such reports "
                       f"are kept in /tendons/state (time nudged by 1 ns) but not used for frame sync")
        if self.t_start and self.t_start <= t < self.t_end:
            self.stats.add_owned("encoder_samples")
        if t <= self.last_state_ns:                  # the topic's times strictly increase
            t = self.last_state_ns + 1
        self.last_state_ns = t
        cur = s.current
        msg = _TendonState(timestamp=t, seq=int(s.seq), mcu_time_us=int(s.mcu_time_us),
                           arrival_ns=int(s.arrival_ns), q=_floats(s.q), counts=_ints(s.counts),
                           current=() if cur is None else _floats(cur), status=int(s.status))
        if not self.light_q.offer((M.TOPIC_TENDON_STATE, msg, t)):
            self.stats.add("state_drops")

    def on_controller_event(self, ev: tuple) -> None:
        """The driver's (kind, t_ns, *detail): disconnects, reconnects, NACKs, faults, CRC errors."""
        if not self.serial_open or not ev:
            return
        kind, detail = str(ev[0]), " ".join(str(d) for d in ev[2:])
        level = CONTROLLER_EVENT_LEVELS.get(kind, "warning")
        self.event(level, f"controller_{kind}", detail or kind)
        if kind == "reconnect_timeout":
            self.request_stop("controller lost")

    # ------------------------------------------------------------ camera
    def camera_loop(self) -> None:
        self._register_thread("camera")
        cam = self.rig.camera
        gap_ns = int(max(self.cfg.gap_after_s, 10 / self.cfg.fps) * 1e9)
        last_seen = self.clock.now_ns()
        in_gap = False
        first_in_window = True
        last_in_t: int | None = None
        try:
            while not self.ending.is_set():
                try:
                    frame = cam.read(timeout_s=0.2)
                except Exception as exc:  # a driver error is a gap, not the end
                    log.debug("camera read: %s", exc)
                    frame = None
                    self.clock.sleep(0.05)
                now = self.clock.now_ns()
                if frame is None:
                    if not in_gap and now - last_seen > gap_ns:
                        in_gap = True
                        self.event("error", "camera_gap", f"no camera frame for {(now - last_seen) / 1e9:.2f} s")
                    if now - last_seen > self.cfg.device_timeout_s * 1e9:
                        self.event("error", "camera_timeout",
                                   f"camera gone {(now - last_seen) / 1e9:.1f} s > {self.cfg.device_timeout_s} s")
                        self.request_stop("camera lost")
                    continue
                if in_gap:
                    in_gap = False
                    self.event("warning", "camera_back",
                               f"camera frames again after {(now - last_seen) / 1e9:.2f} s (frame {frame.frame_number})")
                last_seen = now
                if frame.timestamp_ns < self.t_start:
                    continue
                if frame.timestamp_ns >= self.t_end:
                    self._count_end_losses(frame, last_in_t)
                    self.request_stop("duration reached")
                    break
                last_in_t = frame.timestamp_ns
                self.stats.add("frames_in")
                if first_in_window:
                    first_in_window = False
                    period = 1e9 / self.cfg.fps              # of its reported losses, count those
                    inside = int((frame.timestamp_ns - self.t_start) // period)   # inside the window
                    frame.dropped_before = min(int(frame.dropped_before), inside)
                    if inside > frame.dropped_before:
                        self.event("info", "camera_first_frame",
                                   f"first frame {(frame.timestamp_ns - self.t_start) / 1e9:.3f} s after "
                                   f"the session start (frame {frame.frame_number})")
                if frame.dropped_before:
                    self.stats.add("dropped_camera", int(frame.dropped_before))
                    self.event("warning", "frame_drop",
                               f"camera lost {frame.dropped_before} frame(s) before frame {frame.frame_number}")
                try:
                    self.frame_q.put_nowait(frame)
                    self.stats.peak("frame_q_max", self.frame_q.qsize())
                    self.pace()
                except queue.Full:
                    self.stats.add("dropped_queue")
                    with self.reason_lock:
                        self.queue_drops_pending += 1
                    self.event("warning", "frame_drop",
                               f"frame {frame.frame_number} dropped: frame queue full ({self.cfg.frame_queue}), "
                               f"encoder/writer behind")
        except BaseException as exc:
            self._fail("camera thread", exc)
        finally:
            self.camera_done.set()
            self.frame_q.put(_STOP)

    def _count_end_losses(self, frame: RGBDFrame, last_in_t: int | None) -> None:
        """The first frame after the window reports losses; count those exposed inside it."""
        if not frame.dropped_before or last_in_t is None:
            return
        period = 1e9 / self.cfg.fps
        inside = max(0, math.ceil((self.t_end - last_in_t) / period) - 1)
        n = min(int(frame.dropped_before), inside)
        if n:
            self.stats.add("dropped_camera", n)
            self.event("warning", "frame_drop", f"camera lost {n} frame(s) at the end of the session "
                                                f"(reported by frame {frame.frame_number})")

    # ------------------------------------------------------------ program
    def program_loop(self) -> None:
        self._register_thread("program")
        ctrl = self.rig.controller
        step_ns = int(1e9 / self.program.rate_hz)
        last_q: list[float] | None = None       # the last target sent, as Python floats
        last_sent = 0
        max_speed = float(self.program.limits.max_speed_m_s) or None
        failing = False
        try:
            k = 0
            while not self.ending.is_set():
                t = self.t_start + k * step_ns
                if t >= self.t_end:
                    break
                self.clock.sleep_until_ns(t)
                self._log_acked_commands(ctrl)
                rel = (t - self.t_start) / 1e9
                if rel > self.traj.duration_s + 1.0 / self.program.rate_hz:
                    k += 1
                    continue
                q = self.traj.q_at(rel)
                now = self.clock.now_ns()
                ql = q.tolist()
                if last_q is None or now - last_sent > 5e8 or \
                        max(abs(a - b) for a, b in zip(ql, last_q)) > 1e-8:
                    error = ""
                    try:
                        seq = ctrl.move_to(q, max_speed=max_speed)
                    except Exception as exc:        # controller gone: keep the timeline, say so
                        seq, error = 0, str(exc)
                    now = max(self.clock.now_ns(), last_sent + 1)
                    if error and not failing:
                        self.event("error", "command_not_sent", error)
                    elif failing and not error:
                        self.event("warning", "commands_resumed", f"targets reach the controller again (seq {seq})")
                    failing = bool(error)
                    self._command_sent(M.TendonCommand(
                        timestamp=now, seq=int(seq or 0), kind="position", target=ql,
                        max_speed=max_speed or 0.0, error=error))
                    self.stats.add("commands")
                    last_q, last_sent = (None if error else ql), now
                k += 1
        except BaseException as exc:
            self._fail("program thread", exc)
        finally:
            try:
                seq = ctrl.stop()
                now = max(self.clock.now_ns(), last_sent + 1)
                self._command_sent(M.TendonCommand(timestamp=now, kind="stop", seq=int(seq or 0)))
            except Exception as exc:
                log.warning("controller stop failed: %s", exc)
            try:
                self._log_acked_commands(ctrl, wait=True)
            except Exception as exc:
                log.warning("command acknowledgements not logged: %s", exc)

    def _command_sent(self, msg: Any) -> None:
        """A command goes to /tendons/command once its fate is known: acknowledged, refused
        (error = the controller's code) or unanswered after ACK_TIMEOUT_S (error says so).
        Commands that never left (error set, seq 0) are logged at once, in order."""
        self._pending_cmds.append((msg, msg.timestamp + int(ACK_TIMEOUT_S * 1e9)))

    def _log_acked_commands(self, ctrl: Any, wait: bool = False) -> None:
        wait_ack = getattr(ctrl, "wait_ack", None)
        while self._pending_cmds:
            msg, deadline = self._pending_cmds[0]
            if msg.seq and not msg.error and wait_ack is not None:
                left = (deadline - self.clock.now_ns()) / 1e9 if wait else 0.0
                ack = wait_ack(msg.seq, timeout_s=max(0.0, left))
                if ack is None:
                    if self.clock.now_ns() < deadline:
                        return                      # not yet: the next round looks again
                    msg.error = f"no acknowledgement within {ACK_TIMEOUT_S:g} s"
                elif ack.ok:
                    msg.acked = True
                else:
                    msg.error = ack.code_name
            self._pending_cmds.popleft()
            self.light_q.put((M.TOPIC_TENDON_COMMAND, msg, int(msg.timestamp)))

    # ------------------------------------------------------------ encode
    def encode_loop(self) -> None:
        self._register_thread("encode")
        wcfg = self.cfg.writer_config()
        # on a ScaledClock the wait is stretched so it stays sync_wait_s of wall time: a loaded
        # machine delays the serial thread in wall time, not in simulated time
        wait_ns = int(self.cfg.sync_wait_s * max(1.0, self.clock.factor) * 1e9)
        last_t = 0
        try:
            while True:
                frame = self.frame_q.get()
                if frame is _STOP:
                    break
                self.pace()
                self._encode_one(frame, wcfg, wait_ns, last_t)
                last_t = max(last_t, frame.timestamp_ns)
        except BaseException as exc:
            self._fail("encode thread", exc)
            while self.frame_q.get() is not _STOP:   # keep the camera thread unblocked
                pass
        finally:
            self.pace(blocked=True)
            self.heavy_q.put(_STOP)
            self.encode_done.set()

    def _encode_one(self, frame: RGBDFrame, wcfg: W.WriterConfig, wait_ns: int, last_t: int) -> None:
        t = int(frame.timestamp_ns)
        if t <= last_t:
            self.stats.add("frames_nonmonotonic")
            self.event("warning", "frame_drop", f"frame {frame.frame_number} at {t} not after the previous "
                                                 f"frame ({last_t}); dropped")
            self.stats.add("dropped_queue")
            return
        flags = 0
        with self.reason_lock:
            explained = int(frame.dropped_before) + self.queue_drops_pending
            self.queue_drops_pending = 0
        if self.last_frame >= 0 and frame.frame_number > self.last_frame:
            jump = frame.frame_number - self.last_frame - 1
            if jump > 0:
                flags |= M.SYNC_FLAGS["FRAME_DROP_BEFORE"]
            if jump > explained:          # frames missing that nobody reported: say so
                self.stats.add("frame_gaps", jump - explained)
                self.event("warning", "frame_gap", f"{jump - explained} frame(s) missing before frame "
                                                   f"{frame.frame_number}, not reported by the camera")
        elif self.last_frame >= 0:
            self.event("warning", "frame_counter_reset",
                       f"camera frame counter restarted ({self.last_frame} -> {frame.frame_number})")
        if explained:
            flags |= M.SYNC_FLAGS["FRAME_DROP_BEFORE"]
        res = self.history.resolve(t, self.clock.now_ns(), wait_ns)
        if res is None:
            self.pace(blocked=True)            # waiting for time to pass: never hold it meanwhile
            try:
                while res is None:
                    self.clock.sleep(0.002)
                    res = self.history.resolve(t, self.clock.now_ns(), wait_ns)
            finally:
                self.pace(blocked=False)
        self.history.trim_before(t - 1_000_000_000)
        flags |= res.flags
        model = self.rig.controller.clock_model()
        if model.n_samples == 0:
            flags |= M.SYNC_FLAGS["CLOCK_UNFIT"]
        for name, bit in M.SYNC_FLAGS.items():
            if flags & bit:
                self.stats.flag(name)
        residual = frame.meta.get("sync_residual_ns")
        if residual is None:
            residual = self.cam_fit.residual_ns(frame.camera_time_ns, t)
        rel = (t - self.t_start) / 1e9
        cycle = self.traj.cycle_at(rel) + 1 if 0 <= rel <= self.traj.duration_s else 0
        sync = M.FrameSync(timestamp=t, frame_number=int(frame.frame_number),
                           camera_time_ns=int(frame.camera_time_ns), q=_floats(res.q),
                           before_seq=int(res.before_seq), after_seq=int(res.after_seq),
                           before_ns=int(res.before_ns), after_ns=int(res.after_ns),
                           sync_residual_ns=int(residual), flags=int(flags), cycle=int(cycle))
        truth_fn: Callable | None = getattr(self.rig, "truth", None)
        truth = truth_fn(frame) if truth_fn is not None else None
        if self.on_frame is not None:          # before the encoding: a live consumer waits less
            self.on_frame(frame, sync, truth, self.event)
        msgs = [(M.TOPIC_COLOR, W.encoded_color_message(frame.color, t, wcfg)),
                (M.TOPIC_DEPTH, W.encoded_depth_message(frame.depth, t)),
                (M.TOPIC_FRAME_SYNC, sync)]
        if truth is not None:
            msgs.append((M.TOPIC_SIM_TRUTH, truth))
        self.heavy_q.put([(topic, msg, t) for topic, msg in msgs])
        self.stats.peak("write_q_max", self.heavy_q.qsize())
        if self.first_frame < 0:
            self.first_frame = int(frame.frame_number)
        self.last_frame = int(frame.frame_number)
        self.last_frame_ns = t

    # ------------------------------------------------------------ writer
    def writer_loop(self) -> None:
        self._register_thread("writer")
        w = self.writer
        assert w is not None
        done = False
        try:
            while True:
                try:
                    bundle = self.heavy_q.get(timeout=0.05)
                except queue.Empty:
                    bundle = None
                if bundle is _STOP:
                    done = True
                    bundle = None
                self._drain_light(w)
                if bundle:
                    for topic, msg, t in bundle:
                        w.write(topic, msg, t)
                        if topic == M.TOPIC_COLOR:
                            self.stats.add("frames_written")
                if done:
                    break
        except BaseException as exc:
            self._fail("writer thread", exc)
            if not done:
                while self.heavy_q.get() is not _STOP:
                    pass

    def _drain_light(self, w: W.RecordingWriter) -> None:
        for topic, msg, t in self.light_q.drain():
            w.write(topic, msg, t)

    # ------------------------------------------------------------ status
    def status_loop(self, printer: StatusPrinter) -> None:
        self._register_thread("status")
        cfg = self.cfg
        min_free = int(cfg.min_free_mb * 1e6)
        prev = self.stats.snapshot()
        prev_t = self.clock.now_ns()
        prev_ctrl = dict(getattr(self.rig.controller, "stats", {}) or {})
        serial_gap = False
        gap_ns = int(cfg.gap_after_s * 1e9)
        tick = min(cfg.status_interval_s, cfg.gap_after_s / 4, 0.25)   # device checks: often
        try:
            while not self.encode_done.is_set():
                self.clock.sleep(tick)
                now = self.clock.now_ns()
                free = disk_free_bytes(cfg.out_dir)
                if now - prev_t >= cfg.status_interval_s * 1e9:
                    c = self.stats.snapshot()
                    dt = max(1e-9, (now - prev_t) / 1e9)
                    fps = (c.frames_written - prev.frames_written) / dt
                    enc = (c.encoder_samples - prev.encoder_samples) / dt
                    w = self.writer
                    mb = (w.bytes_written if w else 0) / 1e6
                    printer.show(format_status((now - self.t_start) / 1e9, c, fps, enc, mb, free,
                                               self.frame_q.qsize(), self.heavy_q.qsize()))
                    prev, prev_t = c, now
                if self.ending.is_set():
                    continue
                if free < min_free:
                    self.event("error", "disk_full", f"{free / 1e6:.0f} MB free < {cfg.min_free_mb:.0f} MB")
                    self.request_stop(f"disk nearly full ({free / 1e6:.0f} MB free in {cfg.out_dir})")
                latest = self.history.latest_ns()
                age = now - (latest if latest is not None else self.t_start)
                if not serial_gap and age > gap_ns:
                    serial_gap = True
                    self.event("error", "serial_gap", f"no encoder report for {age / 1e9:.2f} s")
                elif serial_gap and age <= gap_ns:
                    serial_gap = False
                    self.event("warning", "serial_back", "encoder reports again")
                if age > cfg.device_timeout_s * 1e9:
                    self.event("error", "serial_timeout",
                               f"controller gone {age / 1e9:.1f} s > {cfg.device_timeout_s} s")
                    self.request_stop("controller lost")
                cur = dict(getattr(self.rig.controller, "stats", {}) or {})
                for key in () if hasattr(self.rig.controller, "subscribe_events") else ("crc_errors", "gaps", "reconnects", "disconnects", "nacks", "errors"):
                    n = cur.get(key, 0) - prev_ctrl.get(key, 0)
                    if isinstance(n, (int, float)) and n > 0:
                        self.event("warning", f"serial_{key}", f"{int(n)} new {key} (total {cur.get(key)})")
                prev_ctrl = cur
                drain = getattr(self.rig, "drain_events", None)
                if drain is not None:
                    for level, name, text in drain():
                        self.event(level, name, text)
        except BaseException as exc:
            self._fail("status thread", exc)
        finally:
            printer.done()


def _settled(rig: Any, t_open: int, cfg: SessionConfig, stop: threading.Event) -> Callable[[], bool]:
    """Settled: settle_s after the devices opened and both clock fits have their drift (the
    controller's needs ClockSyncConfig.min_span_s of pings; the camera's SETTLE_CAMERA_FRAMES),
    or settle_max_s at the latest (a fit that cannot settle is flagged per frame anyway)."""
    clock = rig.clock

    def done() -> bool:
        el = (clock.now_ns() - t_open) / 1e9
        if el < cfg.settle_s:
            return stop.is_set()
        if el >= cfg.settle_max_s or stop.is_set():
            return True
        cm = getattr(rig.controller, "clock_model", None)
        ctrl_ok = cm is None or cm().n_samples > 1
        cam_cm = getattr(rig.camera, "clock_model", None)
        cam_ok = cam_cm is None or getattr(cam_cm(), "n", SETTLE_CAMERA_FRAMES) >= SETTLE_CAMERA_FRAMES
        return ctrl_ok and cam_ok
    return done


def _software_version() -> str:
    try:
        from importlib.metadata import version
        return version("tdcr-shape")
    except Exception:
        return "unknown"


def session_metadata(cfg: SessionConfig, rig: Any, program: Program, traj: Trajectory, name: str,
                     t_start: int, duration_s: float) -> dict[str, Any]:
    return {
        "session": name,
        "rig_id": rig.rig_id,
        "rig_kind": rig.kind,
        "load": rig.load_name,
        "load_detail": rig.load_detail,
        "program": program.name,
        "program_sha256": program.sha256,
        "program_file": Path(program.path).name,
        "program_duration_s": f"{traj.duration_s:.6f}",
        "program_cycles": str(len(traj.cycle_starts)),
        "tendon_radius_m": repr(rig.tendon_radius_m),
        "calibration_id": rig.calibration_id,
        "calibration_source": rig.calibration_source,
        "software_version": _software_version(),
        "operator": cfg.operator,
        "note": cfg.note,
        "start_ns": str(t_start),
        "start_utc": datetime.fromtimestamp(t_start / 1e9, timezone.utc).isoformat(),
        "duration_s": f"{duration_s:.6f}",
        "fps": str(cfg.fps),
        "width": str(cfg.width),
        "height": str(cfg.height),
        "color_format": cfg.color_format,
        "jpeg_quality": str(cfg.jpeg_quality),
        "depth_scale_m": repr(rig.depth_scale_m),
        "clock": type(rig.clock).__name__,
        "clock_factor": repr(float(rig.clock.factor)),
        "host": socket.gethostname(),
        "format": "tdcr-recording/1",
    }


def _session_name(cfg: SessionConfig, program: Program, t_ns: int) -> str:
    if cfg.session_name:
        return cfg.session_name
    stamp = datetime.fromtimestamp(t_ns / 1e9, timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}_{cfg.load}_{program.name}"


def record(cfg: SessionConfig, rig: Any = None, stop: threading.Event | None = None,
           handle_signals: bool = False, on_frame: Callable[..., None] | None = None) -> SessionSummary:
    """Record one session; returns when it has ended and the file is complete.

    `rig`: an unopened rig (capture.rig.Rig); default: capture.rig.make_rig(cfg). The program is
    validated against the rig's robot before any device opens. handle_signals: SIGINT and
    SIGTERM end the session cleanly from the first line on, not only once it records (building
    the simulated rig on a cold numba cache compiles for a minute): a signal before the session
    exists stops it as soon as it does, with the signal as its stop reason. on_frame: called
    on the encode thread for every recorded frame as `on_frame(frame, frame_sync, sim_truth or None,
    event)` (`event(level, name, text)` adds to /rig/events); it must return at once (live
    estimation hands the frame to its own thread).
    """
    stop = stop or threading.Event()
    if not (handle_signals and threading.current_thread() is threading.main_thread()):
        return _record(cfg, rig, stop, [], on_frame)
    stopper: list[Any] = []            # the session's request_stop once it exists, else the reasons

    def _on_signal(signum: int, _frame: Any) -> None:
        reason = f"signal {signal.Signals(signum).name}"
        if stopper and callable(stopper[0]):
            stopper[0](reason)
        else:
            stopper.append(reason)
        stop.set()                     # the waits before the session's threads start end too
    old_handlers = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _record(cfg, rig, stop, stopper, on_frame)
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)


def _record(cfg: SessionConfig, rig: Any, stop: threading.Event, stopper: list[Any],
            on_frame: Callable[..., None] | None = None) -> SessionSummary:
    program = load_program(cfg.program)
    cfg.writer_config()                              # bad writer settings fail before any device opens
    if rig is None:
        from capture.rig import make_rig
        rig = make_rig(cfg)
    traj = program.compile(rig.tendon_radius_m)      # validation: raises before anything moves
    duration_s = cfg.duration_s if cfg.duration_s is not None else traj.duration_s + cfg.tail_s
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise CaptureError(f"duration must be > 0 s, got {duration_s}")
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    free = disk_free_bytes(str(out))
    if free < cfg.min_free_mb * 1e6:
        raise CaptureError(f"{out}: only {free / 1e6:.0f} MB free, need at least {cfg.min_free_mb:.0f} MB "
                           f"(--min-free-mb)")
    clock = rig.clock
    sess = _Session(cfg, rig, program, traj, stop, on_frame)
    sess._register_thread("main")
    for reason in stopper:             # signalled while the rig was being built
        sess.request_stop(reason)
    stopper[:] = [sess.request_stop]
    wall0 = time.monotonic()
    cpu0 = thread_cpu_seconds()
    main_cpu0, proc_cpu0 = time.thread_time(), time.process_time()
    threads: list[threading.Thread] = []
    # a full garbage collection pauses every thread for as long as it takes to visit the whole
    # heap (~0.1-0.4 s in a process that has imported torch and run other work): the objects
    # alive now are not the session's garbage, so they are left out of the session's collections
    # (no collect first: in such a heap it would itself take that long, at the session's start)
    gc.freeze()
    try:
        rig.open()
        t_open = clock.now_ns()
        rig.controller.subscribe(sess.on_sample)
        if hasattr(rig.controller, "subscribe_events"):
            rig.controller.subscribe_events(sess.on_controller_event)
        intr = rig.intrinsics()
        name = _session_name(cfg, program, clock.now_ns())
        path = out / f"{name}.mcap"
        sess.writer = W.RecordingWriter(path, cfg.writer_config())
        sess.writer.open()
        # wait (bounded) for the first encoder report so the program starts from a known state
        deadline = clock.now_ns() + int(cfg.device_timeout_s * 1e9)
        while sess.history.latest_ns() is None and clock.now_ns() < deadline and not stop.is_set():
            clock.sleep(0.01)
        if sess.history.latest_ns() is None and not stop.is_set():
            raise CaptureError(f"no encoder report from the controller within {cfg.device_timeout_s} s")
        # both clock fits settle before the program starts (the camera's converges over its
        # first frames); the simulated rig measures its camera latency meanwhile
        settle_done = _settled(rig, t_open, cfg, stop)
        settle = getattr(rig, "settle", None)
        settle_info = settle(settle_done) if settle is not None else {}
        while not settle_done():
            clock.sleep(0.01)
        settle_info["settle_s"] = f"{(clock.now_ns() - t_open) / 1e9:.3f}"
        sess.t_start = clock.now_ns() + int(0.05 * 1e9)
        sess.t_end = sess.t_start + int(duration_s * 1e9)
        meta = session_metadata(cfg, rig, program, traj, name, sess.t_start, duration_s)
        meta.update({k: str(v) for k, v in (settle_info or {}).items()})
        w = sess.writer
        w.add_metadata("session", meta)
        if rig.calibration_json:
            w.add_attachment("calibration.json", rig.calibration_json, "application/json", sess.t_start)
        w.add_attachment(Path(program.path).name, program.source, "application/yaml", sess.t_start)
        w.add_attachment("robot.json", rig.robot_json, "application/json", sess.t_start)
        t0 = sess.t_start
        w.write(M.TOPIC_CAMERA_CALIBRATION, W.calibration_message(intr, t0), t0)
        if rig.base_T_camera is not None:
            w.write(M.TOPIC_TF, W.tf_message(rig.base_T_camera, t0), t0)
        sess.event("info", "session_start", f"session {name}: program {program.name} "
                                            f"({program.sha256[:12]}), load {rig.load_name}, "
                                            f"{duration_s:.1f} s")
        printer = StatusPrinter(enabled=cfg.status)
        for fn, tname in ((sess.writer_loop, "writer"), (sess.encode_loop, "encode"),
                          (sess.camera_loop, "camera"), (sess.program_loop, "program"),
                          (lambda: sess.status_loop(printer), "status")):
            th = threading.Thread(target=sess._run_thread(tname, fn), name=f"cap-{tname}", daemon=True)
            th.start()
            threads.append(th)
        while not sess.ending.is_set():
            if stop.is_set():
                sess.request_stop("stop requested")
                break
            if clock.now_ns() >= sess.t_end + int(max(1.0, 10 / cfg.fps) * 1e9):
                sess.request_stop("duration reached (no frame at the end)")  # camera stalled at the end
            time.sleep(0.02)
        for th in threads:
            th.join(timeout=30.0)
            if th.is_alive():
                log.error("thread %s did not finish", th.name)
        sess.serial_open = False
        c = sess.stats.snapshot()
        sess.event("info", "session_end", f"stop: {sess.stop_reason}; {c.frames_written} frames, "
                                          f"{c.dropped_frames} dropped")
        end_ns = clock.now_ns()
        recorded_s = (min(end_ns, sess.t_end) - sess.t_start) / 1e9
        # CPU: pipeline threads measured themselves; driver threads (alive until rig.close)
        # and the serial callback's thread through psutil; the sim's own threads not at all
        cpu1 = thread_cpu_seconds()
        thread_cpu = dict(sess.thread_cpu)
        thread_cpu["main"] = time.thread_time() - main_cpu0
        seen = {sess.thread_ids[n] for n in thread_cpu if n in sess.thread_ids}
        for th in threading.enumerate():
            if th.name in DRIVER_THREADS and th.native_id is not None and th.native_id not in seen:
                thread_cpu[th.name] = cpu1.get(th.native_id, 0.0) - cpu0.get(th.native_id, 0.0)
                seen.add(th.native_id)
        sim_cpu = {th.name: cpu1.get(th.native_id, 0.0) - cpu0.get(th.native_id, 0.0)
                   for th in threading.enumerate() if th.name in SIM_THREADS and th.native_id is not None}
        tid = sess.thread_ids.get("serial")
        if tid is not None and tid not in seen:
            thread_cpu["serial"] = cpu1.get(tid, 0.0) - cpu0.get(tid, 0.0)
        proc_cpu = time.process_time() - proc_cpu0
        try:
            sess._drain_light(w)
            w.add_metadata("session_end", {
                "stop_reason": sess.stop_reason, "end_ns": str(end_ns), "frames": str(c.frames_written),
                "dropped_frames": str(c.dropped_frames), "encoder_samples": str(c.encoder_samples),
                "events": str(c.events), "sync_flags": c.sync_flags,
            })
        except Exception as exc:    # the writer is failing (disk): still try to finish the file
            log.error("could not write the session's last records: %s", exc)
            if sess.error is None:
                sess.error = exc
                sess.stop_reason = sess.stop_reason or f"error writing: {exc}"
        try:
            final = w.close()
        except Exception as exc:
            log.error("could not finish %s (%s); run `tdcr recover %s`", w.part_path, exc, w.part_path)
            final = w.part_path
            if sess.error is None:
                sess.error = exc
    except BaseException:
        sess.request_stop("error")
        for th in threads:
            th.join(timeout=5.0)
        if sess.writer is not None and sess.writer._w is not None:
            try:
                final_err = sess.writer.close()
                log.error("session ended on an error; what was recorded is in %s", final_err)
            except Exception:
                log.exception("could not finish %s", sess.writer.part_path)
        raise
    finally:
        sess.serial_open = False
        try:
            rig.close()
        finally:
            gc.unfreeze()
    if sess.error is not None:
        raise CaptureError(f"session {name} ended on an error ({sess.stop_reason}); "
                           f"what was recorded is in {final}") from sess.error
    wall = time.monotonic() - wall0
    daemon_cpu = sum(thread_cpu.values())
    return SessionSummary(
        path=str(final), session=name, stop_reason=sess.stop_reason, frames=c.frames_written,
        dropped_frames=c.dropped_frames, dropped_camera=c.dropped_camera, dropped_queue=c.dropped_queue,
        frame_gaps=c.frame_gaps,
        first_frame=sess.first_frame, last_frame=sess.last_frame,
        encoder_samples=c.encoder_samples, encoder_rate_hz=c.encoder_samples / max(recorded_s, 1e-9),
        commands=c.commands, events=c.events, duration_s=recorded_s, wall_s=wall,
        fps=c.frames_written / max(recorded_s, 1e-9), bytes=w.bytes_written,
        mb_per_s=w.bytes_written / 1e6 / max(recorded_s, 1e-9), frame_q_max=c.frame_q_max,
        write_q_max=c.write_q_max, sync_flags=c.sync_flags, thread_cpu_s=thread_cpu, sim_thread_cpu_s=sim_cpu,
        daemon_cpu_s=daemon_cpu, process_cpu_s=proc_cpu, clock_factor=float(clock.factor),
        clock_held_wall_s=float(getattr(clock, "held_wall_s", 0.0)),
        camera_latency_s=(settle_info or {}).get("camera_latency_s"))


def open_session(cfg: SessionConfig, handle_signals: bool = True) -> tuple[Any, Callable[..., SessionSummary]]:
    """The rig of `cfg` (built, not opened) and `record(on_frame=None)`, which records its session.

    For callers that need the rig's description (ids, robot, clock) before the session starts,
    as live estimation does; `on_frame` is record()'s per-frame hook."""
    from capture.rig import make_rig

    rig = make_rig(cfg)

    def run(on_frame: Callable[..., None] | None = None) -> SessionSummary:
        return record(cfg, rig=rig, handle_signals=handle_signals, on_frame=on_frame)
    return rig, run


def record_fake(load: str = "free", out_dir: str = "recordings", program: str = "programs/cycles.yaml",
                fast: bool = True, **overrides: Any) -> SessionSummary:
    """One session on the simulated rig (the demo's and the benchmarks' entry point).

    `overrides` are SessionConfig fields (duration_s, fast_factor, calibration, status, ...)."""
    cfg = SessionConfig(rig="fake", load=load, out_dir=out_dir, program=program, fast=fast, **overrides)
    return record(cfg)
