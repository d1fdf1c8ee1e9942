"""The controller driver's callbacks: encoder reports and link events, on its reader thread."""

from __future__ import annotations

import threading
from collections import Counter

from capture.motors.base import EncoderSample
from capture.motors.protocol import STATUS_BITS
from capture.session.convert import floats, ints
from capture.session.state import Session
from tdcr import messages as M

CONTROLLER_EVENT_LEVELS = {"disconnected": "error", "reconnect_timeout": "error", "controller_event": "error",
                           "reconnected": "warning", "clock_reset": "warning", "nack": "warning",
                           "report_gap": "warning", "crc_errors": "warning"}
_TendonState = M.TendonState
_ESTOP = STATUS_BITS["ESTOP"]
NACK_EVERY_S = 1.0          # refusals after the first within this long are counted, said once
ESTOP_REASON = "controller in e-stop"


class SerialSink:
    """Takes the driver's encoder reports into the sync history and /tendons/state."""

    def __init__(self, sess: Session) -> None:
        self.sess = sess
        self.last_state_ns = 0
        self.reorder_reported = False
        self._registered = False
        self._nack_lock = threading.Lock()
        self._nack_since: int | None = None    # when the last refusal was said
        self._nack_held: Counter = Counter()   # refusals since then, by (command, code)

    def on_sample(self, s: EncoderSample) -> None:
        """Controller reader thread: must not block.

        Once per encoder report (500 a second), so its Python is kept short: the sample's
        count goes to a counter only this thread writes (no lock), and the message is built
        from the driver's arrays by one tolist() each (the same floats and ints)."""
        sess = self.sess
        if not self._registered:
            self._registered = True
            sess.register_thread("serial")
        if not sess.serial_open:
            return
        t = s.host_ns
        if type(t) is not int:
            t = int(t)
        if not sess.history.add(s) and not self.reorder_reported:
            self.reorder_reported = True
            sess.event("warning", "encoder_time_not_increasing",
                       f"encoder report {s.seq} at {t} ns is not after the previous one; such reports "
                       f"are kept in /tendons/state (time nudged by 1 ns) but not used for frame sync")
        if sess.t_start and sess.t_start <= t < sess.t_end:
            sess.stats.add_owned("encoder_samples")
        if t <= self.last_state_ns:                  # the topic's times strictly increase
            t = self.last_state_ns + 1
        self.last_state_ns = t
        cur = s.current
        msg = _TendonState(timestamp=t, seq=int(s.seq), mcu_time_us=int(s.mcu_time_us),
                           arrival_ns=int(s.arrival_ns), q=floats(s.q), counts=ints(s.counts),
                           current=() if cur is None else floats(cur), status=int(s.status))
        if not sess.light_q.offer((M.TOPIC_TENDON_STATE, msg, t)):
            sess.stats.add("state_drops")
        if s.status & _ESTOP and sess.t_start and not sess.ending.is_set():
            # latched: the motors are off until a CLEAR, so the program cannot go on
            sess.event("error", "controller_estop", f"the controller reports an e-stop (report {s.seq})")
            sess.request_stop(ESTOP_REASON)

    def on_controller_event(self, ev: tuple) -> None:
        """The driver's (kind, t_ns, *detail): disconnects, reconnects, NACKs, faults, CRC errors."""
        sess = self.sess
        if not sess.serial_open or not ev:
            return
        kind, detail = str(ev[0]), " ".join(str(d) for d in ev[2:])
        level = CONTROLLER_EVENT_LEVELS.get(kind, "warning")
        if kind == "nack":
            self._nack(level, ev, detail)
            return
        sess.event(level, f"controller_{kind}", detail or kind)
        if kind == "reconnect_timeout":
            sess.request_stop("controller lost")

    def _nack(self, level: str, ev: tuple, detail: str) -> None:
        """One event for the first refusal, then one a NACK_EVERY_S with the count of the rest
        (a controller in e-stop refuses every target: 50 a second)."""
        key = " ".join(str(d) for d in ev[3:5])              # the command's kind and the code
        now = self.sess.clock.now_ns()
        with self._nack_lock:
            if self._nack_since is not None and now - self._nack_since < NACK_EVERY_S * 1e9:
                self._nack_held[key] += 1
                return
            held, self._nack_held, self._nack_since = self._nack_held, Counter(), now
        self._say_held(level, held)
        self.sess.event(level, "controller_nack", detail)

    def flush(self) -> None:
        """The refusals counted and not said yet (main thread, at the end)."""
        with self._nack_lock:
            held, self._nack_held = self._nack_held, Counter()
        self._say_held("warning", held)

    def _say_held(self, level: str, held: Counter) -> None:
        if held:
            self.sess.event(level, "controller_nack", "more refused: " + ", ".join(
                f"{n} x {key}" for key, n in sorted(held.items())))

