"""A session's phases, in order: check, open, settle, header, run, close (abort on an error).

Each phase is one function on the shared Session; capture.daemon.record calls them in turn."""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from capture import status as S
from capture import writer as W
from capture.cameras.base import Intrinsics
from capture.program import Program, Trajectory
from capture.session.camera_loop import camera_loop
from capture.session.config import CaptureError, SessionConfig, check_out_dir
from capture.session.encode_loop import encode_loop
from capture.session.metadata import session_metadata, session_name
from capture.session.program_loop import program_loop
from capture.session.serial_sink import SerialSink
from capture.session.state import Session
from capture.session.status_loop import status_loop
from capture.session.writer_loop import writer_loop
from capture.status import Counters
from tdcr import messages as M

log = logging.getLogger(__name__)

SETTLE_CAMERA_FRAMES = 15       # frames in the camera's clock fit before a session starts
START_DELAY_S = 0.05            # the session starts this long after the devices have settled
JOIN_TIMEOUT_S = 30.0           # a thread not done this long after the end is logged
ABORT_JOIN_TIMEOUT_S = 5.0      # ... after an error in the main thread
WRITER_THREAD, CAMERA_THREAD = "cap-writer", "cap-camera"


# ---------------------------------------------------------------- check
def check(cfg: SessionConfig, rig: Any, program: Program) -> tuple[Program, Trajectory, float, Path]:
    """Everything that can be refused before a device opens: the program against the robot's
    hard limits, the duration, the session name, the output folder and its free space (the
    folder is made only when the session opens, so a refused run leaves none). Returns (the
    program with the limits in force on this robot, trajectory, duration, folder)."""
    program = program.for_robot(rig.robot)           # a program's limits only tighten the robot's
    traj = program.compile(rig.tendon_radius_m)      # validation: raises before anything moves
    duration_s = cfg.duration_s if cfg.duration_s is not None else traj.duration_s + cfg.tail_s
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise CaptureError(f"duration must be > 0 s, got {duration_s}")
    cfg.check()                                      # names, the folder: as they are now
    out = Path(cfg.out_dir)
    existing = check_out_dir(cfg.out_dir)
    free = S.disk_free_bytes(str(existing))
    if free < cfg.min_free_mb * 1e6:
        raise CaptureError(f"{out}: only {free / 1e6:.0f} MB free, need at least {cfg.min_free_mb:.0f} MB "
                           f"(--min-free-mb)")
    return program, traj, duration_s, out


# ---------------------------------------------------------------- open
@dataclass
class Opened:
    t_open: int                 # host time the devices were open
    name: str                   # the session's name (and file stem)
    intrinsics: Intrinsics


def open_session(sess: Session, out: Path) -> Opened:
    """Devices open and streaming into the session, the file open, a first encoder report in
    (so the program starts from a known state)."""
    cfg, rig, clock = sess.cfg, sess.rig, sess.clock
    rig.open()
    t_open = clock.now_ns()
    sink = sess.serial_sink = SerialSink(sess)
    rig.controller.subscribe(sink.on_sample)
    if hasattr(rig.controller, "subscribe_events"):
        rig.controller.subscribe_events(sink.on_controller_event)
    intr = rig.intrinsics()
    name = session_name(cfg, sess.program, clock.now_ns())
    out.mkdir(parents=True, exist_ok=True)
    sess.writer = W.RecordingWriter(out / f"{name}.mcap", cfg.writer_config())
    sess.writer.open()
    stop = sess.stop_request
    deadline = clock.now_ns() + int(cfg.device_timeout_s * 1e9)
    while sess.history.latest_ns() is None and clock.now_ns() < deadline and not stop.is_set():
        clock.sleep(0.01)
    if sess.history.latest_ns() is None and not stop.is_set():
        raise CaptureError(f"no encoder report from the controller within {cfg.device_timeout_s} s")
    return Opened(t_open=t_open, name=name, intrinsics=intr)


# ---------------------------------------------------------------- settle
def settled(rig: Any, t_open: int, cfg: SessionConfig, stop: threading.Event) -> Callable[[], bool]:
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


def settle(sess: Session, t_open: int) -> dict:
    """Both clock fits settle before the program starts (the camera's converges over its first
    frames); the simulated rig measures its camera latency meanwhile. Returns what the rig
    measured, for the session metadata."""
    rig, clock = sess.rig, sess.clock
    done = settled(rig, t_open, sess.cfg, sess.stop_request)
    info = (rig.settle(done) if rig.settle is not None else {}) or {}
    while not done():
        clock.sleep(0.01)
    info["settle_s"] = f"{(clock.now_ns() - t_open) / 1e9:.3f}"
    return info


# ---------------------------------------------------------------- header
def write_header(sess: Session, opened: Opened, duration_s: float, settle_info: dict) -> None:
    """The session window fixed; metadata, attachments, calibration and /tf written first."""
    cfg, rig, program, w = sess.cfg, sess.rig, sess.program, sess.writer
    assert w is not None
    sess.t_start = sess.clock.now_ns() + int(START_DELAY_S * 1e9)
    sess.t_end = sess.t_start + int(duration_s * 1e9)
    meta = session_metadata(cfg, rig, program, sess.traj, opened.name, sess.t_start, duration_s)
    meta.update({k: str(v) for k, v in settle_info.items()})
    w.add_metadata("session", meta)
    if rig.calibration_json:
        w.add_attachment("calibration.json", rig.calibration_json, "application/json", sess.t_start)
    w.add_attachment(Path(program.path).name, program.source, "application/yaml", sess.t_start)
    w.add_attachment("robot.json", rig.robot_json, "application/json", sess.t_start)
    t0 = sess.t_start
    w.write(M.TOPIC_CAMERA_CALIBRATION, W.calibration_message(opened.intrinsics, t0), t0)
    if rig.base_T_camera is not None:
        w.write(M.TOPIC_TF, W.tf_message(rig.base_T_camera, t0), t0)
    sess.event("info", "session_start", f"session {opened.name}: program {program.name} "
                                        f"({program.sha256[:12]}), load {rig.load_name}, "
                                        f"{duration_s:.1f} s")


# ---------------------------------------------------------------- run
def start_threads(sess: Session) -> list[threading.Thread]:
    printer = S.StatusPrinter(enabled=sess.cfg.status)
    threads = []
    for fn, tname in ((writer_loop, "writer"), (encode_loop, "encode"), (camera_loop, "camera"),
                      (program_loop, "program"), (lambda s: status_loop(s, printer), "status")):
        body = sess.thread_body(tname, lambda fn=fn: fn(sess))
        th = threading.Thread(target=body, name=f"cap-{tname}", daemon=True)
        th.start()
        threads.append(th)
    return threads


def run(sess: Session, threads: list[threading.Thread]) -> None:
    """Until the session ends (duration, a stop request, a device or the disk), then the
    threads joined."""
    cfg, clock, stop = sess.cfg, sess.clock, sess.stop_request
    while not sess.ending.is_set():
        if stop.is_set():
            sess.request_stop("stop requested")
            break
        if clock.now_ns() >= sess.t_end + int(max(1.0, 10 / cfg.fps) * 1e9):
            sess.request_stop("duration reached (no frame at the end)")  # camera stalled at the end
        time.sleep(0.02)
    join(sess, threads, JOIN_TIMEOUT_S)
    sess.serial_open = False


def join(sess: Session, threads: list[threading.Thread], timeout_s: float) -> None:
    """The threads ended, the camera's last: it keeps the clock going until the others are done."""
    for th in threads:
        if th.name != CAMERA_THREAD:
            th.join(timeout=timeout_s)
    sess.camera_release.set()
    for th in threads:
        th.join(timeout=timeout_s)
        if th.is_alive():
            log.error("thread %s did not finish", th.name)


def writer_busy(threads: list[threading.Thread]) -> bool:
    """The writer thread still runs: the file must not be touched (it may be writing)."""
    return any(th.name == WRITER_THREAD and th.is_alive() for th in threads)


# ---------------------------------------------------------------- close
def close_session(sess: Session, threads: list[threading.Thread], counters: Counters, end_ns: int) -> Path:
    """The last records (the light queue's rest, `session_end`) and the file finished; on a
    failing writer (disk) the file is still finished if it can be. A writer thread that has
    not ended leaves the file as it is (`tdcr recover` finishes it). Returns the file's path."""
    w = sess.writer
    assert w is not None
    if writer_busy(threads):
        return _left_unfinished(sess, w)
    c = counters
    try:
        sess.drain_light(w)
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
        return Path(w.close())
    except Exception as exc:
        log.error("could not finish %s (%s); run `tdcr recover %s`", w.part_path, exc, w.part_path)
        if sess.error is None:
            sess.error = exc
        return Path(w.part_path)


def abort(sess: Session, threads: list[threading.Thread]) -> None:
    """An error in the main thread: the threads stopped, the file finished with what it has."""
    sess.request_stop("error")
    join(sess, threads, ABORT_JOIN_TIMEOUT_S)
    if sess.writer is not None and writer_busy(threads):
        _left_unfinished(sess, sess.writer)
    elif sess.writer is not None and sess.writer._w is not None:
        try:
            final_err = sess.writer.close()
            log.error("session ended on an error; what was recorded is in %s", final_err)
        except OSError as exc:      # the disk: one line, as the error that ended the session
            log.error("could not finish %s (%s); run `tdcr recover %s`", sess.writer.part_path, exc,
                      sess.writer.part_path)
        except Exception:
            log.exception("could not finish %s", sess.writer.part_path)


def _left_unfinished(sess: Session, w: W.RecordingWriter) -> Path:
    log.error("the writer thread did not finish; %s is left as it is: run `tdcr recover %s`",
              w.part_path, w.part_path)
    if sess.error is None:
        sess.error = CaptureError(f"the writer thread did not finish within {JOIN_TIMEOUT_S:g} s")
    return Path(w.part_path)
