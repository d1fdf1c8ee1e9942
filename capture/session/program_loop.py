"""The program thread: the motion program's targets to the controller at its rate, each
command logged to /tendons/command once its fate is known."""

from __future__ import annotations

import logging
from collections import deque
from typing import Any

from capture.session.state import Session
from tdcr import messages as M

log = logging.getLogger(__name__)

ACK_TIMEOUT_S = 0.5        # a command unanswered this long is logged as such in /tendons/command


class CommandLog:
    """Commands waiting for their fate: acknowledged, refused (error = the controller's code) or
    unanswered after ACK_TIMEOUT_S (error says so). Commands that never left (error set, seq 0)
    are logged at once, in order. Program thread only."""

    def __init__(self, sess: Session) -> None:
        self.sess = sess
        self._pending: deque = deque()    # (TendonCommand, ack deadline ns)

    def sent(self, msg: Any) -> None:
        self._pending.append((msg, msg.timestamp + int(ACK_TIMEOUT_S * 1e9)))

    def flush(self, ctrl: Any, wait: bool = False) -> None:
        clock = self.sess.clock
        wait_ack = getattr(ctrl, "wait_ack", None)
        while self._pending:
            msg, deadline = self._pending[0]
            if msg.seq and not msg.error and wait_ack is not None:
                left = (deadline - clock.now_ns()) / 1e9 if wait else 0.0
                ack = wait_ack(msg.seq, timeout_s=max(0.0, left))
                if ack is None:
                    if clock.now_ns() < deadline:
                        return                      # not yet: the next round looks again
                    msg.error = f"no acknowledgement within {ACK_TIMEOUT_S:g} s"
                elif ack.ok:
                    msg.acked = True
                else:
                    msg.error = ack.code_name
            self._pending.popleft()
            self.sess.light_q.put((M.TOPIC_TENDON_COMMAND, msg, int(msg.timestamp)))


def program_loop(sess: Session) -> None:
    sess.register_thread("program")
    clock, program, traj = sess.clock, sess.program, sess.traj
    ctrl = sess.rig.controller
    commands = CommandLog(sess)
    step_ns = int(1e9 / program.rate_hz)
    last_q: list[float] | None = None       # the last target sent, as Python floats
    last_sent = 0
    max_speed = float(program.limits.max_speed_m_s) or None
    failing = False
    try:
        k = 0
        while not sess.ending.is_set():
            t = sess.t_start + k * step_ns
            if t >= sess.t_end:
                break
            clock.sleep_until_ns(t)
            commands.flush(ctrl)
            rel = (t - sess.t_start) / 1e9
            if rel > traj.duration_s + 1.0 / program.rate_hz:
                k += 1
                continue
            q = traj.q_at(rel)
            now = clock.now_ns()
            ql = q.tolist()
            if last_q is None or now - last_sent > 5e8 or \
                    max(abs(a - b) for a, b in zip(ql, last_q)) > 1e-8:
                error = ""
                try:
                    seq = ctrl.move_to(q, max_speed=max_speed)
                except Exception as exc:        # controller gone: keep the timeline, say so
                    seq, error = 0, str(exc)
                now = max(clock.now_ns(), last_sent + 1)
                if error and not failing:
                    sess.event("error", "command_not_sent", error)
                elif failing and not error:
                    sess.event("warning", "commands_resumed", f"targets reach the controller again (seq {seq})")
                failing = bool(error)
                commands.sent(M.TendonCommand(
                    timestamp=now, seq=int(seq or 0), kind="position", target=ql,
                    max_speed=max_speed or 0.0, error=error))
                sess.stats.add("commands")
                last_q, last_sent = (None if error else ql), now
            k += 1
    except BaseException as exc:
        sess.fail("program thread", exc)
    finally:
        try:
            seq = ctrl.stop()
            now = max(clock.now_ns(), last_sent + 1)
            commands.sent(M.TendonCommand(timestamp=now, kind="stop", seq=int(seq or 0)))
        except Exception as exc:
            log.warning("controller stop failed: %s", exc)
        try:
            commands.flush(ctrl, wait=True)
        except Exception as exc:
            log.warning("command acknowledgements not logged: %s", exc)
