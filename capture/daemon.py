"""The capture daemon: drives a motion program while recording camera, encoders and commands.

`record` runs one session through its phases (capture.session.phases) and threads (the loops in
capture.session); see capture/session/__init__.py for what each does.
"""

from __future__ import annotations

import gc
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable

from capture.program import load_program
from capture.session import phases
from capture.session.camera_loop import count_lost_at_end
from capture.session.config import CaptureError, SessionConfig, SessionSummary
from capture.session.cpu import CpuStart, CpuUse, cpu_use
from capture.session.state import Session
from capture.status import Counters

__all__ = ["CaptureError", "SessionConfig", "SessionSummary", "open_session", "record", "record_fake"]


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
    try:
        cfg.check()                                  # bad values fail before anything opens
        program = load_program(cfg.program)
        cfg.writer_config()                          # bad writer settings fail before any device opens
        if rig is None:
            from capture.rig import make_rig
            rig = make_rig(cfg)
        program, traj, duration_s, out = phases.check(cfg, rig, program)
        sess = Session(cfg, rig, program, traj, stop, on_frame)
    except BaseException:
        if rig is not None:
            rig.close()                # refused before anything opened: release what was built
        raise
    sess.register_thread("main")
    for reason in stopper:             # signalled while the rig was being built
        sess.request_stop(reason)
    stopper[:] = [sess.request_stop]
    wall0 = time.monotonic()
    cpu0 = CpuStart()
    threads: list[threading.Thread] = []
    # a full garbage collection pauses every thread for as long as it takes to visit the whole
    # heap (~0.1-0.4 s in a process that has imported torch and run other work): the objects
    # alive now are not the session's garbage, so they are left out of the session's collections
    # (no collect first: in such a heap it would itself take that long, at the session's start)
    gc.freeze()
    try:
        opened = phases.open_session(sess, out)
        settle_info = phases.settle(sess, opened.t_open)
        phases.write_header(sess, opened, duration_s, settle_info)
        threads = phases.start_threads(sess)
        phases.run(sess, threads)
        end_ns = sess.clock.now_ns()
        count_lost_at_end(sess, end_ns)
        if sess.serial_sink is not None:
            sess.serial_sink.flush()
        c = sess.stats.snapshot()
        sess.event("info", "session_end", f"stop: {sess.stop_reason}; {c.frames_written} frames, "
                                          f"{c.dropped_frames} dropped")
        cpu = cpu_use(sess, cpu0)
        final = phases.close_session(sess, threads, c, end_ns)
    except BaseException:
        phases.abort(sess, threads)
        raise
    finally:
        sess.serial_open = False
        try:
            rig.close()
        finally:
            gc.unfreeze()
    if sess.error is not None:
        raise CaptureError(f"session {opened.name} ended on an error ({sess.stop_reason}); "
                           f"what was recorded is in {final}") from sess.error
    return _summary(sess, opened.name, final, c, end_ns, cpu, time.monotonic() - wall0, settle_info)


def _summary(sess: Session, name: str, final: Path, c: Counters, end_ns: int, cpu: CpuUse, wall: float,
             settle_info: dict) -> SessionSummary:
    clock, w = sess.clock, sess.writer
    assert w is not None
    recorded_s = (min(end_ns, sess.t_end) - sess.t_start) / 1e9
    return SessionSummary(
        path=str(final), session=name, stop_reason=sess.stop_reason, frames=c.frames_written,
        dropped_frames=c.dropped_frames, dropped_camera=c.dropped_camera, dropped_queue=c.dropped_queue,
        frame_gaps=c.frame_gaps,
        first_frame=sess.first_frame, last_frame=sess.last_frame,
        encoder_samples=c.encoder_samples, encoder_rate_hz=c.encoder_samples / max(recorded_s, 1e-9),
        commands=c.commands, events=c.events, duration_s=recorded_s, wall_s=wall,
        fps=c.frames_written / max(recorded_s, 1e-9), bytes=w.bytes_written,
        mb_per_s=w.bytes_written / 1e6 / max(recorded_s, 1e-9), frame_q_max=c.frame_q_max,
        write_q_max=c.write_q_max, sync_flags=c.sync_flags, thread_cpu_s=cpu.threads, sim_thread_cpu_s=cpu.sim,
        daemon_cpu_s=sum(cpu.threads.values()), process_cpu_s=cpu.process, clock_factor=float(clock.factor),
        clock_held_wall_s=float(getattr(clock, "held_wall_s", 0.0)),
        camera_latency_s=settle_info.get("camera_latency_s"))


def open_session(cfg: SessionConfig, handle_signals: bool = True) -> tuple[Any, Callable[..., SessionSummary]]:
    """The rig of `cfg` (built, not opened) and `record(on_frame=None)`, which records its session.

    For callers that need the rig's description (ids, robot, clock) before the session starts,
    as live estimation does; `on_frame` is record()'s per-frame hook. The settings and the program
    (against the rig's robot) are checked here, so a refused session fails before the caller
    starts its own work; the rig it built is closed then."""
    from capture.rig import make_rig

    cfg.check()
    program = load_program(cfg.program)
    rig = make_rig(cfg)
    try:
        phases.check(cfg, rig, program)          # refused here, before the caller's own setup
    except BaseException:
        rig.close()
        raise

    def run(on_frame: Callable[..., None] | None = None) -> SessionSummary:
        return record(cfg, rig=rig, handle_signals=handle_signals, on_frame=on_frame)
    return rig, run


def record_fake(load: str = "free", out_dir: str = "recordings", program: str = "programs/cycles.yaml",
                fast: bool = True, **overrides: Any) -> SessionSummary:
    """One session on the simulated rig (the demo's and the benchmarks' entry point).

    `overrides` are SessionConfig fields (duration_s, fast_factor, calibration, status, ...)."""
    cfg = SessionConfig(rig="fake", load=load, out_dir=out_dir, program=program, fast=fast, **overrides)
    return record(cfg)
