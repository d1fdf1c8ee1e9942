"""The writer thread: the only one that writes the MCAP file while the session runs."""

from __future__ import annotations

import queue

from capture.session.queues import STOP
from capture.session.state import Session
from tdcr import messages as M


def writer_loop(sess: Session) -> None:
    sess.register_thread("writer")
    w = sess.writer
    assert w is not None
    done = False
    try:
        while True:
            try:
                bundle = sess.heavy_q.get(timeout=0.05)
            except queue.Empty:
                bundle = None
            if bundle is STOP:
                done = True
                bundle = None
            sess.drain_light(w)
            if bundle:
                for topic, msg, t in bundle:
                    w.write(topic, msg, t)
                    if topic == M.TOPIC_COLOR:
                        sess.stats.add("frames_written")
            if done:
                break
    except BaseException as exc:
        sess.fail("writer thread", exc)
        if not done:
            while sess.heavy_q.get() is not STOP:
                pass
