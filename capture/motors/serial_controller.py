"""Host driver of the tendon motor controller over pyserial (docs/serial-protocol.md).

One reader thread owns the port: it parses frames, turns encoder reports into EncoderSamples
(counts -> metres, MCU time -> host time through the fitted clock model), answers the clock-sync
schedule with pings, and reconnects when the port vanishes. Consumers never block it: callbacks
must be cheap, the daemon drains samples and events from bounded queues at its own pace.

Events (`events()` / `subscribe_events`) are tuples `(kind, t_ns, *detail)`:
  ("disconnected", t_ns, reason)          the port failed or vanished
  ("reconnected", t_ns, gap_ns)           back after gap_ns of host time
  ("reconnect_timeout", t_ns, waited_ns)  still away after cfg.reconnect_timeout_s (keeps trying)
  ("report_gap", t_ns, first_missing_seq, n_missing)   encoder reports lost on the link
  ("crc_errors", t_ns, total)             frames rejected by the parser (at most once a second)
  ("nack", t_ns, seq, kind, code_name)    a command the controller refused
  ("controller_event", t_ns, code_name, motor, value)  asynchronous event from the firmware
  ("clock_reset", t_ns, reason)           the MCU clock restarted; the fit starts over
  ("report_counter_reset", t_ns, last_seq, new_firmware_sample)  the controller restarted its
                                          report counter; EncoderSample.seq keeps increasing
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import threading
import time
from collections import deque
from typing import Callable

import numpy as np
import serial

from capture.motors import protocol as P
from capture.motors.base import ClockModel, ControllerConfig, EncoderSample
from capture.motors.clock_sync import ClockSync, ClockSyncConfig
from capture.motors.pings import PING_HOLD_WALL_S, Pings
from capture.motors.serial_port import SerialPort
from tdcr.clock import Clock, HostClock

log = logging.getLogger(__name__)

_KIND = {P.Move.TYPE: "position", P.Trajectory.TYPE: "trajectory", P.Stop.TYPE: "stop",
         P.EStop.TYPE: "estop", P.Clear.TYPE: "clear", P.SetRate.TYPE: "set_rate",
         P.SetLimits.TYPE: "set_limits", P.Hello.TYPE: "hello"}


class ControllerError(RuntimeError):
    """The controller cannot be opened or refused the handshake (message names the port)."""


RECONNECT_PAUSE_S = 0.05    # wall time between two tries to reopen a lost port
# the silence timeout counts only time this reader was there to hear: a loop turn that took
# longer than this (wall) means the process was not scheduled (a loaded host; in the simulated
# rig the emulator starved with it), and that stretch is not the controller's silence
LISTEN_GAP_S = 0.1

_SAMPLE_FIELDS = ("seq", "mcu_time_us", "host_ns", "arrival_ns", "counts", "q", "current", "status")
assert tuple(f.name for f in dataclasses.fields(EncoderSample)) == _SAMPLE_FIELDS, \
    "EncoderSample changed: update _encoder_sample"


def _encoder_sample(*values) -> EncoderSample:
    """EncoderSample(*values) without the frozen dataclass's __init__ (one object.__setattr__ per
    field: ~5 of the reader's ~30 us a report). The instance is the same: frozen, equal, hashable."""
    s = object.__new__(EncoderSample)
    s.__dict__.update(zip(_SAMPLE_FIELDS, values))
    return s


class SerialController:
    """MotorController on a serial port, a pty path or any pyserial URL."""

    def __init__(self, cfg: ControllerConfig | None = None, clock: Clock | None = None,
                 sync_cfg: ClockSyncConfig | None = None) -> None:
        self.cfg = cfg or ControllerConfig()
        self.clock = clock or HostClock()
        if not (len(self.cfg.counts_per_m) == len(self.cfg.zero_counts) == len(self.cfg.sign) == P.N_MOTORS):
            raise ControllerError("ControllerConfig: counts_per_m, zero_counts and sign need 4 values each")
        if any(c <= 0 for c in self.cfg.counts_per_m):
            raise ControllerError(f"ControllerConfig.counts_per_m must be > 0, got {self.cfg.counts_per_m}")
        self._cpm = np.asarray(self.cfg.counts_per_m, dtype=float)
        self._cpm_l = tuple(float(c) for c in self.cfg.counts_per_m)
        self._cpm_min = float(self._cpm.min())
        self._zero_l = tuple(int(z) for z in self.cfg.zero_counts)
        self._sign_l = tuple(int(g) for g in self.cfg.sign)
        # (zero, sign, counts_per_m) of motor 0, 1, 2, 3 in one flat tuple (_on_report unpacks it)
        self._conv = tuple(v for zgm in zip(self._zero_l, self._sign_l, self._cpm_l) for v in zgm)
        self.sync = ClockSync(sync_cfg)
        self._port: SerialPort | None = None
        self._parser = P.StreamParser()
        self._lock = threading.Lock()
        self._acks: dict[int, P.Ack] = {}
        self._ack_cv = threading.Condition(self._lock)
        self._ring: deque[EncoderSample] = deque(maxlen=self.cfg.ring_size)
        self._queue: deque[EncoderSample] = deque(maxlen=self.cfg.ring_size)
        self._events: deque[tuple] = deque(maxlen=1000)
        self._callbacks: list[Callable[[EncoderSample], None]] = []
        self._event_callbacks: list[Callable[[tuple], None]] = []
        self._latest: EncoderSample | None = None
        self._tx_seq = itertools.count()
        self._pings = Pings(self.clock)
        self._next_ping_ns = 0
        self._last_raw: int | None = None      # firmware report counter, unwrapped
        self._last_seq: int | None = None      # last EncoderSample.seq handed out
        self._seq_base = 0
        self._rebase = False
        self._last_rx_seq: int | None = None
        self._last_crc_report = (0, 0)
        self.info: P.Info | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self._closing = threading.Event()      # close(): every wait of the reader ends
        self._connected = False
        self._lost_at = 0
        self._last_rx_ns = 0
        self._quiet_from = 0                   # _last_rx_ns the silence counters started from
        self._quiet_ns = 0                     # silence while listening, clock ns and wall s
        self._quiet_wall = 0.0
        self._poll_ns, self._poll_wall = 0, 0.0
        self._streaming = False
        self._booted = False                   # the controller said BOOT: handshake again now
        self._stats = {"reports": 0, "lost_reports": 0, "gaps": 0, "link_lost_frames": 0,
                       "reconnects": 0, "disconnects": 0, "pings": 0, "pongs": 0, "nacks": 0,
                       "ring_overflow": 0, "controller_events": 0, "callback_errors": 0,
                       "unsynced_dropped": 0}

    # --- lifecycle -------------------------------------------------------------------------
    def open(self) -> None:
        if self._running:
            return
        self._closing.clear()
        try:
            self._connect()
        except (serial.SerialException, OSError) as exc:
            self._close_port()
            raise ControllerError(f"cannot open motor controller at {self.cfg.port!r}: {exc}") from exc
        except ControllerError:
            self._close_port()
            raise
        self._running = True
        self._thread = threading.Thread(target=self._run, name="motor-reader", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running = False
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._pings.release()
        if self._port is not None and self._connected:
            try:
                self._write(P.SetRate(0, 0))
            except (serial.SerialException, OSError):
                pass
        self._close_port()

    def __enter__(self) -> "SerialController":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._connected

    # --- commands --------------------------------------------------------------------------
    def counts_of(self, q) -> tuple[int, ...]:
        """zero + sign * round(q * counts_per_m) per motor, in Python scalars on four values
        (what the numpy expression gave: round() is round-half-even as np.round)."""
        q = np.asarray(q, dtype=float).reshape(-1)
        vals = q.tolist()
        if len(vals) != P.N_MOTORS or not all(map(math.isfinite, vals)):
            raise ValueError(f"tendon target must be {P.N_MOTORS} finite values in metres, got {q!r}")
        return tuple(z + g * round(v * m) for v, z, g, m in zip(vals, self._zero_l, self._sign_l, self._cpm_l))

    def _speed_cps(self, max_speed: float | None) -> int:
        if max_speed is None or max_speed == 0:
            return 0
        if not max_speed > 0:
            raise ValueError(f"max_speed must be > 0 m/s, got {max_speed!r}")
        return max(1, int(round(max_speed * self._cpm_min)))

    def move_to(self, q: np.ndarray, max_speed: float | None = None) -> int:
        """`_command(P.Move(...))` with the frame encoded straight from the values (the program
        thread's 50 Hz path: no message built, copied and taken apart again)."""
        counts, speed = self.counts_of(q), self._speed_cps(max_speed)
        seq = next(self._tx_seq) & 0xFFFF
        data = P.encode_move(seq, counts, speed)
        with self._lock:
            self._acks.pop(seq, None)
        port = self._port
        try:
            if port is None:
                raise serial.SerialException("port not open (controller disconnected)")
            port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise ControllerError(f"motor controller at {self.cfg.port!r}: command not sent ({exc})") from exc
        return seq

    def move_trajectory(self, times_s, q, start_ns: int | None = None) -> list[int]:
        """Waypoints q (N, 4) in metres at times_s (N,) after start_ns (host clock; None = now).

        The start is converted to MCU time through the clock model, so a trajectory lands on the
        host timeline where it was planned. Sent in frames of up to 10 points; returns their seqs.
        """
        times = np.asarray(times_s, dtype=float).reshape(-1)
        pts = np.asarray(q, dtype=float).reshape(len(times), -1) if len(times) else np.zeros((0, 4))
        if len(times) == 0 or pts.shape[1] != P.N_MOTORS or np.any(np.diff(times) <= 0) or times[0] < 0:
            raise ValueError("trajectory: need N >= 1 increasing times >= 0 and q of shape (N, 4)")
        model = self.clock_model()
        start_us = 0
        if start_ns is not None:
            if model.n_samples == 0:
                raise ControllerError("trajectory with a host start time needs a fitted clock model")
            start_us = int(round((start_ns - model.b) / (model.a * 1000.0)))
        elif model.n_samples:
            start_us = int(round((self.clock.now_ns() - model.b) / (model.a * 1000.0)))
        seqs = []
        for i in range(0, len(times), P.MAX_TRAJ_POINTS):
            chunk = [(int(round(t * 1e6)), self.counts_of(p))
                     for t, p in zip(times[i:i + P.MAX_TRAJ_POINTS], pts[i:i + P.MAX_TRAJ_POINTS])]
            seqs.append(self._command(P.Trajectory(0, start_us, 1 if i else 0, tuple(chunk))))
        return seqs

    def stop(self) -> int:
        return self._command(P.Stop(0))

    def estop(self) -> int:
        return self._command(P.EStop(0))

    def clear(self) -> int:
        return self._command(P.Clear(0))

    def set_report_rate(self, hz: float) -> int:
        return self._command(P.SetRate(0, int(round(hz))))

    def set_limits(self, min_q, max_q, max_speed: float, max_accel: float) -> int:
        lo, hi = np.array(self.counts_of(min_q)), np.array(self.counts_of(max_q))
        cpm = float(self._cpm.min())
        return self._command(P.SetLimits(0, tuple(np.minimum(lo, hi)), tuple(np.maximum(lo, hi)),
                                         int(round(max_speed * cpm)), int(round(max_accel * cpm))))

    def wait_ack(self, seq: int, timeout_s: float = 1.0) -> P.Ack | None:
        """The controller's Ack of command `seq` (check `.ok`, `.code_name`), None on timeout.

        timeout_s <= 0 (the daemon's program thread asks so every step) only looks: one dict
        lookup, atomic under the interpreter lock, without the condition or a clock read."""
        if timeout_s <= 0:
            return self._acks.get(seq & 0xFFFF)
        deadline = self.clock.now_ns() + int(timeout_s * 1e9)
        with self._ack_cv:
            while (seq & 0xFFFF) not in self._acks:
                left = (deadline - self.clock.now_ns()) * 1e-9
                if left <= 0:
                    return None
                self._ack_cv.wait(left / self.clock.factor)
            return self._acks[seq & 0xFFFF]

    def _command(self, msg: P.Message) -> int:
        seq = next(self._tx_seq) & 0xFFFF
        msg = P.with_seq(msg, seq)
        with self._lock:
            self._acks.pop(seq, None)
        try:
            self._write(msg)
        except (serial.SerialException, OSError) as exc:
            raise ControllerError(f"motor controller at {self.cfg.port!r}: command not sent ({exc})") from exc
        return seq

    # --- data out --------------------------------------------------------------------------
    def subscribe(self, callback: Callable[[EncoderSample], None]) -> None:
        self._callbacks.append(callback)

    def subscribe_events(self, callback: Callable[[tuple], None]) -> None:
        self._event_callbacks.append(callback)

    def latest(self) -> EncoderSample | None:
        return self._latest

    def recent(self, n: int | None = None) -> list[EncoderSample]:
        with self._lock:
            items = list(self._ring)
        return items if n is None else items[-n:]

    def drain(self) -> list[EncoderSample]:
        """Samples since the last drain (bounded by cfg.ring_size; overflow is counted)."""
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        return items

    def events(self) -> list[tuple]:
        with self._lock:
            items = list(self._events)
            self._events.clear()
        return items

    def clock_model(self) -> ClockModel:
        return self.sync.model

    @property
    def stats(self) -> dict:
        s = dict(self._stats)
        p = self._parser.stats
        s.update(crc_errors=p.crc_errors, parse_errors=p.errors, frames=p.frames, bytes_in=p.bytes_in,
                 connected=self._connected)
        m = self.sync.model
        s.update(clock_drift_ppm=m.drift_ppm, clock_residual_ns=m.residual_ns, clock_samples=m.n_samples)
        return s

    # --- port ------------------------------------------------------------------------------
    def _open_port(self) -> None:
        self._port = SerialPort(self.cfg.port, self.cfg.baudrate, self.cfg.read_timeout_s)
        self._parser.reset()

    def _close_port(self) -> None:
        port, self._port = self._port, None
        self._connected = False
        if port is not None:
            port.close()

    def _write(self, msg: P.Message) -> None:
        port = self._port
        if port is None:
            raise serial.SerialException("port not open (controller disconnected)")
        port.write(P.encode(msg))

    def _connect(self) -> None:
        """Open, handshake, fit the clock on a ping burst, then start streaming."""
        self._open_port()
        self._last_rx_seq = None
        self._pings.forget()
        timeout_ns = int(self.cfg.handshake_timeout_s * 1e9)
        for attempt in range(3):
            self.info = None
            hello = next(self._tx_seq) & 0xFFFF
            msg = P.Hello(hello)
            self._write(msg)
            if self._pump_until(lambda: self.info is not None or hello in self._acks, timeout_ns):
                refused = self._acks.get(hello) if self.info is None else None
                if refused is not None:
                    self._close_port()
                    raise ControllerError(f"motor controller at {self.cfg.port!r} refused protocol "
                                          f"{msg.major}.{msg.minor}: {refused.code_name}")
                break
            log.warning("no Info from %s (attempt %d)", self.cfg.port, attempt + 1)
        else:
            self._close_port()
            raise serial.SerialException(f"no reply to Hello within {self.cfg.handshake_timeout_s} s")
        info = self.info
        if info.major != P.PROTOCOL_MAJOR:
            self._close_port()
            raise ControllerError(f"motor controller at {self.cfg.port!r} speaks protocol "
                                  f"{info.major}.{info.minor}, this driver {P.PROTOCOL_MAJOR}.{P.PROTOCOL_MINOR}")
        if self.sync.fitted:
            predicted = self.sync.model.to_host_ns(info.mcu_time_us)
            if abs(predicted - self.clock.now_ns()) > 50_000_000:
                self.sync.reset()
                self._emit("clock_reset", "mcu clock does not match the fit (controller rebooted?)")
                self._rebase = True
        self._connected = True
        self._streaming = False
        for _ in range(self.cfg.initial_pings):
            t = self._send_ping()
            self._pump_until(lambda t=t: not self._pings.is_out(t), timeout_ns // 10)
        seq = next(self._tx_seq) & 0xFFFF
        self._write(P.SetRate(seq, int(round(self.cfg.report_hz))))
        if not self._pump_until(lambda: (seq in self._acks), timeout_ns):
            self._close_port()
            raise serial.SerialException("SetRate was not acknowledged")
        ack = self._acks[seq]
        if not ack.ok:
            self._close_port()
            raise ControllerError(f"motor controller at {self.cfg.port!r} refused report rate "
                                  f"{self.cfg.report_hz} Hz: {ack.code_name}")
        self._next_ping_ns = self._last_rx_ns = self.clock.now_ns()
        self._quiet_from, self._quiet_ns, self._quiet_wall = self._last_rx_ns, 0, 0.0
        self._poll_ns, self._poll_wall = self._last_rx_ns, time.monotonic()
        self._streaming = True
        log.info("motor controller %s: protocol %d.%d firmware %06x id %r, %g Hz, clock %s",
                 self.cfg.port, info.major, info.minor, info.firmware, info.device_id.rstrip(b"\0"),
                 self.cfg.report_hz, self.sync.model)

    def _pump_until(self, done: Callable[[], bool], timeout_ns: int) -> bool:
        deadline = self.clock.now_ns() + timeout_ns
        while not done():
            if self.clock.now_ns() > deadline or self._closing.is_set():
                return False
            self._read_once()
        return True

    def _read_once(self) -> None:
        self._pings.release(older_than_s=PING_HOLD_WALL_S)
        port = self._port
        if port is None:
            self._pings.release()
            raise serial.SerialException("port closed")
        data = port.read()
        if data:
            t = self.clock.now_ns()
            for msg in self._parser.feed(data):
                self._dispatch(msg, t)
            self._check_parser(t)

    def _send_ping(self) -> int:
        token = self._pings.new()
        self._write(P.Ping(next(self._tx_seq) & 0xFFFF, token))
        self._stats["pings"] += 1
        return token

    # --- reader thread ---------------------------------------------------------------------
    def _run(self) -> None:
        period_ns = int(1e9 / self.cfg.ping_hz) if self.cfg.ping_hz > 0 else 0
        silence_ns = int(self.cfg.silence_timeout_s * 1e9)
        while self._running:
            if not self._connected:
                self._reconnect_loop()
                continue
            try:
                self._read_once()
                if self._booted:
                    self._booted = False
                    self._lost("controller rebooted (BOOT)")
                    continue
                now = self.clock.now_ns()
                if silence_ns and self._silent(now, silence_ns):
                    # the port is there but no reports come (controller reset or hung): handshake again
                    self._lost(f"no encoder report for {self.cfg.silence_timeout_s:g} s")
                    continue
                if period_ns and now >= self._next_ping_ns:
                    self._next_ping_ns = max(self._next_ping_ns + period_ns, now)
                    self._send_ping()
            except (serial.SerialException, OSError, TypeError) as exc:
                # TypeError: pyserial reading a port closed by close() from another thread
                if not self._running:
                    break
                self._lost(str(exc))

    def _silent(self, now: int, silence_ns: int) -> bool:
        """No encoder report for silence_timeout_s, counted only over the loop turns this
        reader ran on time (LISTEN_GAP_S), and long both on the session clock and on the wall:
        a host too loaded to schedule us (or a scaled clock running ahead of a starved emulator)
        is not a controller that went quiet."""
        wall = time.monotonic()
        gap = wall - self._poll_wall
        if self._last_rx_ns != self._quiet_from:     # a report came: the silence starts over
            self._quiet_from, self._quiet_ns, self._quiet_wall = self._last_rx_ns, 0, 0.0
        elif gap < LISTEN_GAP_S:
            self._quiet_ns += now - self._poll_ns
            self._quiet_wall += gap
        self._poll_ns, self._poll_wall = now, wall
        return self._quiet_ns > silence_ns and self._quiet_wall > silence_ns * 1e-9

    def _lost(self, reason: str) -> None:
        self._pings.release()
        self._close_port()
        self._stats["disconnects"] += 1
        self._lost_at = self.clock.now_ns()
        log.warning("motor controller at %s lost: %s", self.cfg.port, reason)
        self._emit("disconnected", reason)

    def _reconnect_loop(self) -> None:
        lost_at = self._lost_at
        warned = False
        while self._running:
            try:
                self._connect()
            except (serial.SerialException, OSError, ControllerError) as exc:
                self._close_port()
                waited = self.clock.now_ns() - lost_at
                if not warned and waited > self.cfg.reconnect_timeout_s * 1e9:
                    warned = True
                    log.error("motor controller at %s still away after %.1f s: %s",
                              self.cfg.port, waited * 1e-9, exc)
                    self._emit("reconnect_timeout", waited)
                # RECONNECT_PAUSE_S of wall time between tries, not of the session clock: a
                # held clock (fast mode, a camera nobody reads any more) must not keep close() waiting
                if self._closing.wait(RECONNECT_PAUSE_S):
                    return
                continue
            gap = self.clock.now_ns() - lost_at
            self._stats["reconnects"] += 1
            log.warning("motor controller at %s back after %.3f s", self.cfg.port, gap * 1e-9)
            self._emit("reconnected", gap)
            return

    # --- frames in -------------------------------------------------------------------------
    def _dispatch(self, msg: P.Message, t: int) -> None:
        last = self._last_rx_seq
        if last is not None and (last + 1) & 0xFFFF == msg.seq:
            self._last_rx_seq = last + 1         # the usual case: the next frame, no unwrap
        elif last is not None:
            seq = P.unwrap(last, msg.seq, 16)
            if seq > last + 1:
                self._stats["link_lost_frames"] += seq - last - 1
            self._last_rx_seq = max(seq, last)
        else:
            self._last_rx_seq = msg.seq
        if type(msg) is P.EncoderReport:
            self._on_report(msg, t)
        elif isinstance(msg, P.Pong):
            sent = self._pings.answered(msg.token)
            if sent is not None:
                self._stats["pongs"] += 1
                restarts = self.sync.restarts
                self.sync.add(sent, t, msg.mcu_time_us, burst=not self._streaming)
                if self.sync.restarts != restarts:
                    self._rebase = True
                    self._emit("clock_reset", "controller clock went backwards (controller reset?)", t=t)
            self._pings.release(msg.token)
        elif isinstance(msg, P.Ack):
            with self._ack_cv:
                self._acks[msg.acked_seq] = msg
                if len(self._acks) > 4096:
                    for k in list(self._acks)[:2048]:
                        del self._acks[k]
                self._ack_cv.notify_all()
            if not msg.ok:
                self._stats["nacks"] += 1
                kind = _KIND.get(msg.acked_type, f"0x{msg.acked_type:02x}")
                log.warning("controller refused %s seq %d: %s", kind, msg.acked_seq, msg.code_name)
                self._emit("nack", msg.acked_seq, kind, msg.code_name, t=t)
        elif isinstance(msg, P.Event):
            self._stats["controller_events"] += 1
            log.warning("controller event %s motor %d value %d", msg.code_name, msg.motor, msg.value)
            self._emit("controller_event", msg.code_name, msg.motor, msg.value, t=t)
            if msg.code_name == "BOOT" and self._streaming:
                self._booted = True              # it forgot the handshake: do it again at once
        elif isinstance(msg, P.Info):
            self.info = msg

    def _on_report(self, msg: P.EncoderReport, t: int) -> None:
        model = self.sync.current
        if model.n_samples == 0:
            # no clock model yet (stale reports of an earlier session at connect, or no pong so
            # far): a sample without a trustworthy host time is not handed out
            self._stats["unsynced_dropped"] += 1
            return
        # EncoderSample.seq = the firmware's counter, unwrapped, and shifted after a controller
        # restart so that it keeps increasing within this driver's life
        last_raw = self._last_raw
        if last_raw is not None and not self._rebase and (last_raw + 1) & 0xFFFFFFFF == msg.sample:
            raw = last_raw + 1                   # the usual case: the next report
        else:
            raw = P.unwrap(last_raw, msg.sample, 32)
            if last_raw is not None and not self._rebase:
                if raw <= last_raw:
                    if last_raw - raw < 4 * self.cfg.ring_size:
                        return               # duplicate or stale: never hand it out twice
                    self._rebase = True      # went far back: the counter restarted
                elif raw > last_raw + 1:
                    missing = raw - last_raw - 1
                    self._stats["gaps"] += 1
                    self._stats["lost_reports"] += missing
                    self._emit("report_gap", self._last_seq + 1, missing, t=t)
            if self._rebase:
                raw = msg.sample
                if self._last_seq is not None:
                    log.warning("controller report counter restarted at %d", msg.sample)
                    self._emit("report_counter_reset", self._last_seq, msg.sample, t=t)
                    self._seq_base = self._last_seq + 1 - raw
                self._rebase = False
        self._last_raw = raw
        self._last_rx_ns = t
        sample = self._last_seq = raw + self._seq_base
        # four values: Python scalars written out, one array each (exactly sign * (counts - zero)
        # / cpm and current * 1e-3 in float64, as the numpy expressions gave)
        c = msg.counts
        c0, c1, c2, c3 = c
        z0, g0, m0, z1, g1, m1, z2, g2, m2, z3, g3, m3 = self._conv
        q = np.array((g0 * (c0 - z0) / m0, g1 * (c1 - z1) / m1, g2 * (c2 - z2) / m2, g3 * (c3 - z3) / m3))
        cur = msg.current_ma
        current = None if P.CURRENT_NOT_MEASURED in cur else \
            np.array((cur[0] * 1e-3, cur[1] * 1e-3, cur[2] * 1e-3, cur[3] * 1e-3))
        s = _encoder_sample(sample, msg.mcu_time_us, model.to_host_ns(msg.mcu_time_us), t,
                            np.array(c, dtype=np.int64), q, current, msg.status)
        with self._lock:
            if len(self._queue) == self._queue.maxlen:
                self._stats["ring_overflow"] += 1
            self._ring.append(s)
            self._queue.append(s)
        self._latest = s
        self._stats["reports"] += 1
        for cb in self._callbacks:
            try:
                cb(s)
            except Exception:                # a consumer's bug must not stop the reader
                self._stats["callback_errors"] += 1
                log.exception("encoder sample callback failed")

    def _check_parser(self, t: int) -> None:
        total = self._parser.stats.errors
        last_t, last_total = self._last_crc_report
        if total != last_total and t - last_t >= 1_000_000_000:
            log.warning("motor link: %d frames rejected so far (%d CRC errors)",
                        total, self._parser.stats.crc_errors)
            self._emit("crc_errors", total, t=t)
            self._last_crc_report = (t, total)

    def _emit(self, kind: str, *detail, t: int | None = None) -> None:
        ev = (kind, self.clock.now_ns() if t is None else t, *detail)
        with self._lock:
            self._events.append(ev)
        for cb in self._event_callbacks:
            try:
                cb(ev)
            except Exception:
                log.exception("event callback failed")
