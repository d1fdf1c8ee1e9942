"""The fake controller's firmware: its command state machine (docs/serial-protocol.md).

Handshake, report rate, soft limits, motion (targets and trajectories), e-stop, faults and the
watchdog's latch, and the status bits they set. It drives the motor bank; what it answers goes
out through the controller's `send` / `ack` (framing and link), the report schedule through
`on_rate`.
"""

from __future__ import annotations

from collections import deque
from typing import Any, Callable

import numpy as np

from capture.motors import protocol as P


class Firmware:
    CONTROL_PERIOD_NS = 2_000_000       # trajectory interpolation runs at 500 Hz

    def __init__(self, cfg: Any, motors: Any, clock: Any, send: Callable[[P.Message], None],
                 ack: Callable[[P.Message, str], None], on_rate: Callable[[int], None]) -> None:
        self.cfg, self.motors, self.clock = cfg, motors, clock
        self._send, self._ack, self._on_rate = send, ack, on_rate
        self._cpm_a = np.asarray(cfg.counts_per_m, dtype=np.float64)
        self._zero_a = np.asarray(cfg.zero_counts, dtype=np.int64)
        self._sign_a = np.asarray(cfg.sign, dtype=np.int64)
        self.cpm_min = float(np.min(cfg.counts_per_m))
        self.ready = False
        self.rate = 0.0
        self.estop = False
        self.fault = False
        self.watchdog = False
        self.set_limits(np.array(cfg.min_counts, dtype=np.int64), np.array(cfg.max_counts, dtype=np.int64))
        self.max_speed = int(cfg.max_speed_cps)
        self.max_accel = int(cfg.max_accel_cps2)
        self.traj: deque[tuple[int, np.ndarray]] = deque()   # (mcu_us, counts)
        self.traj_prev: tuple[int, np.ndarray] | None = None

    def counts_of(self, q_m: np.ndarray) -> np.ndarray:
        """Encoder counts of motor displacement q (noise-free)."""
        return (self._zero_a + self._sign_a * np.round(np.asarray(q_m) * self._cpm_a)).astype(np.int64)

    def metres_of(self, counts) -> np.ndarray:
        c = np.asarray(counts, dtype=float) - self._zero_a     # the config's tuples as arrays, once
        return self._sign_a * c / self._cpm_a

    def reset(self) -> None:
        """A reboot: not ready, not streaming, nothing latched, no trajectory."""
        self.ready, self.rate = False, 0.0
        self.estop = self.fault = self.watchdog = False
        self.traj.clear()
        self.traj_prev = None

    def set_limits(self, lo: np.ndarray, hi: np.ndarray) -> None:
        self.min, self.max = lo, hi
        self.lim_l = tuple(zip(lo.tolist(), hi.tolist()))
        self.lo_a = np.ascontiguousarray(lo, dtype=np.int64)
        self.hi_a = np.ascontiguousarray(hi, dtype=np.int64)

    def status_base(self) -> int:
        """The status bits that hold for a whole burst of reports (latched states, trajectory)."""
        s = 0
        s |= P.STATUS_BITS["ESTOP"] if self.estop else 0
        s |= P.STATUS_BITS["FAULT"] if self.fault else 0
        s |= P.STATUS_BITS["TRAJECTORY"] if self.traj else 0
        s |= P.STATUS_BITS["WATCHDOG"] if self.watchdog else 0
        return s

    # --- commands --------------------------------------------------------------------------
    def handle(self, msg: P.Message, now: int, mcu_rx: int) -> None:
        """One host frame, received at host time now (MCU time mcu_rx): answer, change state."""
        if isinstance(msg, P.Ping):
            self._send(P.Pong(0, msg.token, mcu_rx))
            return
        if isinstance(msg, P.Hello):
            if msg.major != P.PROTOCOL_MAJOR:
                self._ack(msg, "ERR_VERSION")
                return
            self.ready = True
            self.rate = 0.0
            self._send(P.Info(0, P.PROTOCOL_MAJOR, P.PROTOCOL_MINOR, self.cfg.firmware, P.N_MOTORS,
                              self.cfg.max_report_hz, 0, mcu_rx, self.cfg.device_id[:8].ljust(8, b"\0")))
            return
        if not isinstance(msg, (P.Move, P.Trajectory, P.Stop, P.EStop, P.Clear, P.SetRate, P.SetLimits)):
            return                          # controller-to-host types sent to us: ignore
        if not self.ready:
            self._ack(msg, "ERR_NOT_READY")
            return
        if isinstance(msg, P.EStop):
            self.do_estop()
            self._ack(msg, "OK")
        elif isinstance(msg, P.Stop):
            self.traj.clear()
            self.traj_prev = None
            self.motors.stop()
            self._ack(msg, "OK")
        elif isinstance(msg, P.Clear):
            self.estop = self.fault = self.watchdog = False
            self._ack(msg, "OK")
        elif isinstance(msg, P.SetRate):
            if not 0 <= msg.report_hz <= self.cfg.max_report_hz:
                self._ack(msg, "ERR_RATE")
                return
            self.rate = float(msg.report_hz)
            self._on_rate(now)
            self._ack(msg, "OK")
        elif isinstance(msg, P.SetLimits):
            lo, hi = np.array(msg.min_counts), np.array(msg.max_counts)
            if np.any(lo >= hi) or msg.max_speed <= 0 or msg.max_accel <= 0:
                self._ack(msg, "ERR_BAD_ARG")
                return
            self.set_limits(lo, hi)
            self.max_speed, self.max_accel = int(msg.max_speed), int(msg.max_accel)
            self._ack(msg, "OK")
        elif self.estop or self.fault:
            self._ack(msg, "ERR_ESTOP" if self.estop else "ERR_FAULT")
        elif isinstance(msg, P.Move):
            if any(c < lo or c > hi for c, (lo, hi) in zip(msg.target, self.lim_l)):
                self._ack(msg, "ERR_LIMIT")
                return
            target = np.array(msg.target)
            speed = msg.max_speed or self.max_speed
            code = "OK_CLAMPED" if speed > self.max_speed else "OK"
            speed = min(speed, self.max_speed)
            self.traj.clear()
            self.traj_prev = None
            self.watchdog = False
            self.motors.command(self.metres_of(target), speed / self.cpm_min)
            self._ack(msg, code)
        elif isinstance(msg, P.Trajectory):
            self.trajectory(msg, mcu_rx)

    def trajectory(self, msg: P.Trajectory, mcu_rx: int) -> None:
        times = [t for t, _ in msg.points]
        pts = np.array([c for _, c in msg.points], dtype=np.int64)
        if any(b <= a for a, b in zip(times, times[1:])):
            self._ack(msg, "ERR_TRAJECTORY")
            return
        if np.any(pts < self.min) or np.any(pts > self.max):
            self._ack(msg, "ERR_LIMIT")
            return
        start = msg.start_us or mcu_rx
        rows = [(start + t, p) for t, p in zip(times, pts)]
        if msg.append and self.traj and rows[0][0] <= self.traj[-1][0]:
            self._ack(msg, "ERR_TRAJECTORY")
            return
        if not msg.append:
            self.traj.clear()
            self.traj_prev = None
        if len(self.traj) + len(rows) > 256:
            self._ack(msg, "ERR_QUEUE_FULL")
            return
        if self.traj_prev is None and not self.traj:
            # start from where the motors are, so the first segment is a ramp, not a jump
            here = self.counts_of(self.motors.position_at(self.clock.now_ns()))
            self.traj_prev = (mcu_rx, here) if rows[0][0] > mcu_rx else None
        self.traj.extend(rows)
        self.watchdog = False
        self._ack(msg, "OK")

    def do_estop(self) -> None:
        self.estop = True
        self.traj.clear()
        self.traj_prev = None
        self.motors.halt()

    def run_trajectory(self, t_ns: int, mcu: int) -> None:
        """One control tick of a trajectory at host time t_ns (MCU time mcu)."""
        if not self.traj:
            return
        while self.traj and self.traj[0][0] <= mcu:
            self.traj_prev = self.traj.popleft()
        if self.traj_prev is None:
            return                          # not started yet
        if self.traj:
            (t0, c0), (t1, c1) = self.traj_prev, self.traj[0]
            target = c0 + (c1 - c0) * ((mcu - t0) / max(1, t1 - t0))
        else:
            target = self.traj_prev[1]
        # at the tick's own time: a late thread (a loaded host, a GC pause) catching up its ticks
        # moves the motors as the firmware would have, not shifted by its lateness
        self.motors.command(self.metres_of(target), self.max_speed / self.cpm_min,
                            at_ns=t_ns)
