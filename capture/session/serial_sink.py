"""The controller driver's callbacks: encoder reports and link events, on its reader thread."""

from __future__ import annotations

from capture.motors.base import EncoderSample
from capture.session.convert import floats, ints
from capture.session.state import Session
from tdcr import messages as M

CONTROLLER_EVENT_LEVELS = {"disconnected": "error", "reconnect_timeout": "error", "controller_event": "error",
                           "reconnected": "warning", "clock_reset": "warning", "nack": "warning",
                           "report_gap": "warning", "crc_errors": "warning"}
_TendonState = M.TendonState


class SerialSink:
    """Takes the driver's encoder reports into the sync history and /tendons/state."""

    def __init__(self, sess: Session) -> None:
        self.sess = sess
        self.last_state_ns = 0
        self.reorder_reported = False
        self._registered = False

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

    def on_controller_event(self, ev: tuple) -> None:
        """The driver's (kind, t_ns, *detail): disconnects, reconnects, NACKs, faults, CRC errors."""
        sess = self.sess
        if not sess.serial_open or not ev:
            return
        kind, detail = str(ev[0]), " ".join(str(d) for d in ev[2:])
        level = CONTROLLER_EVENT_LEVELS.get(kind, "warning")
        sess.event(level, f"controller_{kind}", detail or kind)
        if kind == "reconnect_timeout":
            sess.request_stop("controller lost")
