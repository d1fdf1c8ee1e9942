"""The encode thread: each frame's tendon state at mid-exposure, its images encoded, its sim
truth, as one bundle for the writer."""

from __future__ import annotations

from typing import Callable

from capture import writer as W
from capture.cameras.base import RGBDFrame
from capture.session.convert import floats
from capture.session.queues import STOP
from capture.session.state import Session
from tdcr import messages as M


def encode_loop(sess: Session) -> None:
    sess.register_thread("encode")
    wcfg = sess.cfg.writer_config()
    # on a ScaledClock the wait is stretched so it stays sync_wait_s of wall time: a loaded
    # machine delays the serial thread in wall time, not in simulated time
    wait_ns = int(sess.cfg.sync_wait_s * max(1.0, sess.clock.factor) * 1e9)
    last_t = 0
    try:
        while True:
            frame = sess.frame_q.get()
            if frame is STOP:
                break
            sess.pacer.pace()
            _encode_one(sess, frame, wcfg, wait_ns, last_t)
            last_t = max(last_t, frame.timestamp_ns)
    except BaseException as exc:
        sess.fail("encode thread", exc)
        while sess.frame_q.get() is not STOP:   # keep the camera thread unblocked
            pass
    finally:
        sess.pacer.pace(blocked=True)
        sess.heavy_q.put(STOP)
        sess.encode_done.set()


def _frame_flags(sess: Session, frame: RGBDFrame) -> int:
    """Frame-drop flags of a frame, and the frame-number jumps nobody reported counted."""
    flags = 0
    with sess.reason_lock:
        explained = int(frame.dropped_before) + sess.queue_drops_pending
        sess.queue_drops_pending = 0
    if sess.last_frame >= 0 and frame.frame_number > sess.last_frame:
        jump = frame.frame_number - sess.last_frame - 1
        if jump > 0:
            flags |= M.SYNC_FLAGS["FRAME_DROP_BEFORE"]
        if jump > explained:          # frames missing that nobody reported: say so
            sess.stats.add("frame_gaps", jump - explained)
            sess.event("warning", "frame_gap", f"{jump - explained} frame(s) missing before frame "
                                               f"{frame.frame_number}, not reported by the camera")
    elif sess.last_frame >= 0:
        sess.event("warning", "frame_counter_reset",
                   f"camera frame counter restarted ({sess.last_frame} -> {frame.frame_number})")
    if explained:
        flags |= M.SYNC_FLAGS["FRAME_DROP_BEFORE"]
    return flags


def _tendon_state_at(sess: Session, t: int, wait_ns: int):
    """The frame's bracketing encoder samples, waiting up to wait_ns after it for the later one."""
    res = sess.history.resolve(t, sess.clock.now_ns(), wait_ns)
    if res is None:
        sess.pacer.pace(blocked=True)            # waiting for time to pass: never hold it meanwhile
        try:
            while res is None:
                sess.clock.sleep(0.002)
                now = sess.clock.now_ns()
                if _reports_stopped(sess, now):
                    now = t + wait_ns            # no report is coming: resolve as after the wait
                res = sess.history.resolve(t, now, wait_ns)
        finally:
            sess.pacer.pace(blocked=False)
    sess.history.trim_before(t - 1_000_000_000)
    return res


def _reports_stopped(sess: Session, now: int) -> bool:
    """The session is stopping and the controller has been silent for a gap: frames still
    queued do not wait for a report after them."""
    if not sess.ending.is_set():
        return False
    latest = sess.history.latest_ns()
    return latest is None or now - latest > sess.cfg.gap_after_s * 1e9


def _encode_one(sess: Session, frame: RGBDFrame, wcfg: W.WriterConfig, wait_ns: int, last_t: int) -> None:
    t = int(frame.timestamp_ns)
    if t <= last_t:
        sess.stats.add("frames_nonmonotonic")
        sess.event("warning", "frame_drop", f"frame {frame.frame_number} at {t} not after the previous "
                                            f"frame ({last_t}); dropped")
        sess.stats.add("dropped_queue")
        return
    flags = _frame_flags(sess, frame)
    res = _tendon_state_at(sess, t, wait_ns)
    flags |= res.flags
    model = sess.rig.controller.clock_model()
    if model.n_samples == 0:
        flags |= M.SYNC_FLAGS["CLOCK_UNFIT"]
    for name, bit in M.SYNC_FLAGS.items():
        if flags & bit:
            sess.stats.flag(name)
    residual = frame.meta.get("sync_residual_ns")
    if residual is None:
        residual = sess.cam_fit.residual_ns(frame.camera_time_ns, t)
    rel = (t - sess.t_start) / 1e9
    traj = sess.traj
    cycle = traj.cycle_at(rel) + 1 if 0 <= rel <= traj.duration_s else 0
    sync = M.FrameSync(timestamp=t, frame_number=int(frame.frame_number),
                       camera_time_ns=int(frame.camera_time_ns), q=floats(res.q),
                       before_seq=int(res.before_seq), after_seq=int(res.after_seq),
                       before_ns=int(res.before_ns), after_ns=int(res.after_ns),
                       sync_residual_ns=int(residual), flags=int(flags), cycle=int(cycle))
    truth_fn: Callable | None = sess.rig.truth
    truth = truth_fn(frame) if truth_fn is not None else None
    if sess.on_frame is not None:          # before the encoding: a live consumer waits less
        sess.on_frame(frame, sync, truth, sess.event)
    msgs = [(M.TOPIC_COLOR, W.encoded_color_message(frame.color, t, wcfg)),
            (M.TOPIC_DEPTH, W.encoded_depth_message(frame.depth, t)),
            (M.TOPIC_FRAME_SYNC, sync)]
    if truth is not None:
        msgs.append((M.TOPIC_SIM_TRUTH, truth))
    sess.heavy_q.put([(topic, msg, t) for topic, msg in msgs])
    sess.stats.peak("write_q_max", sess.heavy_q.qsize())
    if sess.first_frame < 0:
        sess.first_frame = int(frame.frame_number)
    sess.last_frame = int(frame.frame_number)
    sess.last_frame_ns = t
