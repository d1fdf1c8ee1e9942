"""The camera thread: frames of the session window into the frame queue, gaps and losses counted."""

from __future__ import annotations

import logging
import math
import queue
import time
from typing import Any

from capture.cameras.base import RGBDFrame
from capture.session.queues import STOP
from capture.session.state import Session

log = logging.getLogger(__name__)


def camera_loop(sess: Session) -> None:
    sess.register_thread("camera")
    cfg, clock = sess.cfg, sess.clock
    cam = sess.rig.camera
    gap_ns = int(max(cfg.gap_after_s, 10 / cfg.fps) * 1e9)
    last_seen = clock.now_ns()
    in_gap = False
    first_in_window = True
    last_in_t: int | None = None
    try:
        while not sess.ending.is_set():
            try:
                frame = cam.read(timeout_s=0.2)
            except Exception as exc:  # a driver error is a gap, not the end
                log.debug("camera read: %s", exc)
                frame = None
                clock.sleep(0.05)
            now = clock.now_ns()
            if frame is None:
                if not in_gap and now - last_seen > gap_ns:
                    in_gap = True
                    sess.event("error", "camera_gap", f"no camera frame for {(now - last_seen) / 1e9:.2f} s")
                if now - last_seen > cfg.device_timeout_s * 1e9:
                    sess.event("error", "camera_timeout",
                               f"camera gone {(now - last_seen) / 1e9:.1f} s > {cfg.device_timeout_s} s")
                    sess.request_stop("camera lost")
                continue
            if in_gap:
                in_gap = False
                sess.event("warning", "camera_back",
                           f"camera frames again after {(now - last_seen) / 1e9:.2f} s (frame {frame.frame_number})")
            last_seen = now
            if frame.timestamp_ns < sess.t_start:
                continue
            if frame.timestamp_ns >= sess.t_end:
                _count_end_losses(sess, frame, last_in_t)
                sess.request_stop("duration reached")
                break
            last_in_t = frame.timestamp_ns
            sess.stats.add("frames_in")
            if first_in_window:
                first_in_window = False
                period = 1e9 / cfg.fps                   # of its reported losses, count those
                inside = int((frame.timestamp_ns - sess.t_start) // period)   # inside the window
                frame.dropped_before = min(int(frame.dropped_before), inside)
                if inside > frame.dropped_before:
                    sess.event("info", "camera_first_frame",
                               f"first frame {(frame.timestamp_ns - sess.t_start) / 1e9:.3f} s after "
                               f"the session start (frame {frame.frame_number})")
            if frame.dropped_before:
                sess.stats.add("dropped_camera", int(frame.dropped_before))
                sess.event("warning", "frame_drop",
                           f"camera lost {frame.dropped_before} frame(s) before frame {frame.frame_number}")
            try:
                sess.frame_q.put_nowait(frame)
                sess.stats.peak("frame_q_max", sess.frame_q.qsize())
                sess.pacer.pace()
            except queue.Full:
                sess.stats.add("dropped_queue")
                with sess.reason_lock:
                    sess.queue_drops_pending += 1
                sess.event("warning", "frame_drop",
                           f"frame {frame.frame_number} dropped: frame queue full ({cfg.frame_queue}), "
                           f"encoder/writer behind")
        if in_gap:                 # the end came while the camera was away
            sess.camera_away_after = last_in_t if last_in_t is not None else int(sess.t_start - 1e9 / cfg.fps)
    except BaseException as exc:
        sess.fail("camera thread", exc)
    finally:
        sess.camera_done.set()
        sess.frame_q.put(STOP)
        _take_until_released(sess, cam)


def _take_until_released(sess: Session, cam: Any) -> None:
    """Frames after the end are taken from the driver and dropped until the other threads
    have ended: a camera on a clock that can be held (fast mode) stands at a frame until the
    host takes it, and the program's last acknowledgements and the encoder's last waits need
    that clock to go on."""
    while not sess.camera_release.is_set():
        try:
            cam.read(timeout_s=0.05)
        except Exception as exc:
            log.debug("camera read after the end: %s", exc)
            time.sleep(0.01)


def count_lost_at_end(sess: Session, end_ns: int) -> None:
    """The session ended with the camera away (lost for good, or gone at the end): the frames
    the recorded window should have had after the last one that came are lost, and counted (a
    camera that comes back reports its gap on its next frame instead). Main thread, once the
    threads have ended."""
    last = sess.camera_away_after
    if last is None:
        return
    period = 1e9 / sess.cfg.fps
    now = min(end_ns, sess.t_end)
    n = max(0, math.ceil((now - last) / period) - 1)
    if n:
        sess.stats.add("dropped_camera", n)
        sess.event("warning", "frame_drop", f"camera lost {n} frame(s) at the end of the session "
                                            f"(no frame for {(now - last) / 1e9:.2f} s)")


def _count_end_losses(sess: Session, frame: RGBDFrame, last_in_t: int | None) -> None:
    """The first frame after the window reports losses; count those exposed inside it."""
    if not frame.dropped_before or last_in_t is None:
        return
    period = 1e9 / sess.cfg.fps
    inside = max(0, math.ceil((sess.t_end - last_in_t) / period) - 1)
    n = min(int(frame.dropped_before), inside)
    if n:
        sess.stats.add("dropped_camera", n)
        sess.event("warning", "frame_drop", f"camera lost {n} frame(s) at the end of the session "
                                            f"(reported by frame {frame.frame_number})")
