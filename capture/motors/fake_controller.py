"""Firmware emulator of the motor controller behind a pseudo-terminal.

It speaks docs/serial-protocol.md on the master side of a pty (capture.motors.fake_link: a path
that stays across unplug and replug) and drives a `MotorPlant` (the simulated world's motor bank), so the host driver
opens the slave path with pyserial exactly as it opens /dev/ttyACM0. Frames are encoded by
capture.motors.protocol; the reports' noise comes from capture.motors.fake_noise.

Encoder reports are sampled on a fixed host-time grid at `report_hz`; when the emulator thread is
late (a loaded machine, a ScaledClock) it catches up with the samples of the missed ticks, taken
at their own times, so the data stay exact and only the delivery is bursty, as with a USB MCU.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from capture.motors import protocol as P
from capture.motors.base import ClockModel, MotorPlant
from capture.motors.fake_firmware import Firmware
from capture.motors.fake_link import PtyLink
from capture.motors.fake_noise import ReportNoise
from capture.motors.wire_kernels import MAX_REPORT_WIRE
from tdcr.clock import Clock

log = logging.getLogger(__name__)

LISTEN_GAP_S = 0.1      # a loop turn longer than this (wall): the emulator was not scheduled


class FakeControllerError(RuntimeError):
    pass


@dataclass(frozen=True)
class FakeControllerConfig:
    report_hz: float = 500.0               # rate after the host's SetRate(0 < hz); host may change it
    report_batch: int = 1                  # reports per write: 1 sends each when sampled; k > 1 wakes
                                           # the emulator (and the host's reader) once per k reports,
                                           # each still sampled at its own time (a USB MCU packing
                                           # transfers); delivery is up to (k-1)/report_hz later
    max_report_hz: int = 2000
    counts_per_m: tuple[float, ...] = (200_000.0,) * 4   # the encoders' true resolution
    zero_counts: tuple[int, ...] = (0, 0, 0, 0)          # counts at motor displacement 0
    sign: tuple[int, ...] = (1, 1, 1, 1)
    encoder_noise_counts: float = 0.3      # Gaussian, before quantisation
    current_noise_ma: float = 5.0
    mcu_offset_us: int = 7_345_678         # MCU clock at start() (time since its boot)
    mcu_drift_ppm: float = 35.0            # MCU clock runs fast by this much
    mcu_jitter_us: float = 3.0             # timestamp jitter (RMS)
    min_counts: tuple[int, ...] = (-5000,) * 4   # soft limits (25 mm at 200k counts/m)
    max_counts: tuple[int, ...] = (5000,) * 4
    max_speed_cps: int = 4000              # counts/s (20 mm/s)
    max_accel_cps2: int = 100_000
    watchdog_s: float = 1.0                # host silence that stops motion (0 disables)
    tx_buffer_bytes: int = 262_144         # frames beyond this are dropped (TX_OVERFLOW); large so a
                                           # starved emulator thread (loaded host, fast mode) loses nothing
    firmware: int = (0 << 16) | (3 << 8) | 1
    device_id: bytes = b"FAKETDCR"
    seed: int = 0
    truth_log: int = 60_000                # reports kept in .sent for tests (2 min at 500 Hz)


class FakeController:
    """Start with `.start()` (returns the port path), stop with `.stop()`; faults via methods."""

    CONTROL_PERIOD_NS = Firmware.CONTROL_PERIOD_NS

    def __init__(self, motors: MotorPlant, clock: Clock, cfg: FakeControllerConfig | None = None) -> None:
        self.motors = motors
        self.clock = clock
        self.cfg = cfg or FakeControllerConfig()
        self._rng = np.random.default_rng(self.cfg.seed)
        # the reports' noise: a function of (seed, report number) whatever else draws from _rng
        self._noise = ReportNoise(self.cfg.seed, self.cfg.encoder_noise_counts, self.cfg.current_noise_ma,
                                  self.cfg.mcu_jitter_us)
        self._cpm_a = np.asarray(self.cfg.counts_per_m, dtype=np.float64)
        self._zero_a = np.asarray(self.cfg.zero_counts, dtype=np.int64)
        self._sign_a = np.asarray(self.cfg.sign, dtype=np.int64)
        self._cpm_l = tuple(float(c) for c in self.cfg.counts_per_m)
        self._zero_l = tuple(int(z) for z in self.cfg.zero_counts)
        self._sign_l = tuple(int(g) for g in self.cfg.sign)
        self._drift_k = 1.0 + self.cfg.mcu_drift_ppm * 1e-6
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._running = False
        self._boot_ns = 0
        self._mcu_offset_us = int(self.cfg.mcu_offset_us)
        # jittered timestamps kept monotonic per stream: reports are made for their tick times,
        # which may lie before a PING stamped a moment ago, so one shared clamp would drag
        # report times late
        self._last_report_us = 0
        self._last_rx_us = 0
        # firmware state
        self._parser = P.StreamParser()
        self._tx_seq = 0
        self._sample = 0
        self._next_tick = 0
        self._next_ctrl = 0
        self._rx_error = False
        self._tx_overflow = False
        # host silence for the watchdog, counted only while this emulator ran on time (a turn of
        # its loop longer than LISTEN_GAP_S wall means it was not scheduled: a real MCU never
        # starves, and the host's silence over that stretch is the same starvation's)
        self._host_quiet_ns = 0
        self._poll_ns, self._poll_wall = 0, 0.0
        # fault injection
        self._corrupt = 0
        self._drop = 0
        self._stall_until = 0
        self._stall_from = 0
        self._stall_entered = False
        self._reconnect_at: int | None = None
        # what the firmware sampled, whether or not it reached the wire: (sample, mcu_us, counts, host_ns)
        self.sent: deque[tuple[int, int, tuple[int, ...], int]] = deque(maxlen=self.cfg.truth_log)
        self.stats = {"reports": 0, "frames": 0, "dropped": 0, "corrupted": 0, "garbage_bytes": 0,
                      "tx_overflow": 0, "rx_frames": 0, "rx_errors": 0, "disconnects": 0,
                      "lost_while_unplugged": 0, "reboots": 0}
        self.link = PtyLink(self.cfg.tx_buffer_bytes, self.stats)
        self.fw = Firmware(self.cfg, motors, clock, send=self._send, ack=self._ack, on_rate=self._on_rate)
        self.port = self.link.port

    # --- lifecycle -------------------------------------------------------------------------
    def start(self) -> str:
        with self._lock:
            if self._running:
                return self.port
            self._boot_ns = self.clock.now_ns()
            self._host_quiet_ns = 0
            self._poll_ns, self._poll_wall = self._boot_ns, time.monotonic()
            self._open_link()
            self._running = True
        self._thread = threading.Thread(target=self._run, name="fake-controller", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        with self._lock:
            self._running = False
        self.link.wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            self.link.shutdown()

    def __enter__(self) -> "FakeController":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def connected(self) -> bool:
        with self._lock:
            return self.link.connected

    # --- fault injection -------------------------------------------------------------------
    def disconnect(self) -> None:
        """Unplug: the pty closes under the host and the path disappears."""
        with self._lock:
            if self.link.connected:
                self.link.close()
                self.stats["disconnects"] += 1
        self.link.wake()

    def reconnect(self) -> str:
        """Replug: a new pty behind the same path. The MCU kept running (own supply)."""
        with self._lock:
            if not self.link.connected:
                self._open_link()
            self._reconnect_at = None
        self.link.wake()
        return self.port

    def unplug(self, duration_s: float) -> None:
        """Disconnect now and reconnect after duration_s of host-clock time (non-blocking)."""
        self.disconnect()
        with self._lock:
            self._reconnect_at = self.clock.now_ns() + int(duration_s * 1e9)
        self.link.wake()

    def inject_garbage(self, data: bytes | int) -> None:
        """Bytes put on the wire between two frames (an int: that many random bytes)."""
        with self._lock:                    # the generator is shared with the firmware thread
            if isinstance(data, int):
                data = self._rng.integers(0, 256, size=data, dtype=np.uint8).tobytes()
            self.link.garbage += data

    def corrupt_next(self, n: int = 1) -> None:
        """Flip one byte in each of the next n encoder-report frames."""
        with self._lock:
            self._corrupt += int(n)

    def drop_next(self, n: int = 1) -> None:
        """Lose the next n encoder reports on the link (their numbers are skipped)."""
        with self._lock:
            self._drop += int(n)

    def stall(self, duration_s: float) -> None:
        """The firmware freezes: nothing is read or sent; samples of the stall are lost."""
        with self._lock:
            self._stall_from = self.clock.now_ns()
            self._stall_until = self._stall_from + int(duration_s * 1e9)
            self._stall_entered = False

    def reboot(self) -> None:
        """MCU reset with the port staying (a UART link, a watchdog reset): its clock and counters
        restart from zero, streaming stops until the next HELLO, the motors stop. The encoder
        counts survive (absolute encoders, or positions kept in retained RAM)."""
        with self._lock:
            self._boot_ns = self.clock.now_ns()
            self._mcu_offset_us = 1_000
            self._last_report_us = self._last_rx_us = 0
            self._sample = self._tx_seq = 0
            self.fw.reset()
            self.link.out.clear()
            self._parser.reset()
            self.motors.halt()
            self.stats["reboots"] += 1
            self._send(P.Event(0, P.EVENT_CODE["BOOT"], 0xFF, 0))

    def press_estop(self) -> None:
        """The hardware e-stop input: motors off, ESTOP latched, an event to the host."""
        with self._lock:
            self.fw.do_estop()
            self._send(P.Event(0, P.EVENT_CODE["ESTOP_INPUT"], 0xFF, 0))

    def inject_fault(self, motor: int, code: str = "OVERCURRENT", value: int = 0) -> None:
        with self._lock:
            self.fw.fault = True
            self.motors.halt()
            self.fw.traj.clear()
            self._send(P.Event(0, P.EVENT_CODE[code], motor, value))

    # --- truth for tests and benchmarks ----------------------------------------------------
    def true_clock_model(self) -> ClockModel:
        """host_ns = a * mcu_ns + b of the emulated MCU clock (jitter aside)."""
        k = 1.0 + self.cfg.mcu_drift_ppm * 1e-6
        a = 1.0 / k
        b = self._boot_ns - self._mcu_offset_us * 1000.0 / k
        return ClockModel(a=a, b=b, residual_ns=self.cfg.mcu_jitter_us * 1000.0, n_samples=0)

    def sent_reports(self) -> list[tuple[int, int, tuple[int, ...], int]]:
        """(sample, mcu_time_us, counts, host_ns) of every report sampled, sent or not."""
        with self._lock:
            return list(self.sent)

    def mcu_time_us(self, host_ns: int, jitter: bool = False) -> int:
        dt = (host_ns - self._boot_ns) * (1.0 + self.cfg.mcu_drift_ppm * 1e-6)
        if jitter and self.cfg.mcu_jitter_us > 0:
            dt += self._rng.normal(0.0, self.cfg.mcu_jitter_us * 1000.0)
        return self._mcu_offset_us + int(dt // 1000)

    def counts_of(self, q_m: np.ndarray) -> np.ndarray:
        """Encoder counts of motor displacement q (noise-free)."""
        return self.fw.counts_of(q_m)

    def _open_link(self) -> None:
        self.link.open()
        self._parser.reset()

    # --- firmware loop ---------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while True:
                with self._lock:
                    if not self._running:
                        return
                    now = self.clock.now_ns()
                    wall = time.monotonic()
                    if wall - self._poll_wall < LISTEN_GAP_S:
                        self._host_quiet_ns += now - self._poll_ns
                    self._poll_ns, self._poll_wall = now, wall
                    if self._reconnect_at is not None and now >= self._reconnect_at:
                        self.reconnect()
                    stalled = now < self._stall_until
                    if stalled and not self._stall_entered:
                        self._tick(self._stall_from - 1)     # what came before the freeze goes out
                        self._flush()
                        self._stall_entered = True
                    if not stalled and self._stall_until:
                        self._end_stall()
                    if not stalled:
                        self._tick(now)
                        self._flush()
                    wait_ns = self._wait_ns(now)
                    link = self.link
                    up = link.connected and not stalled
                    fds = [link.wake_r] + ([link.master] if up else [])
                    wfds = [link.master] if up and link.out else []
                timeout = max(0.0, wait_ns * 1e-9 / self.clock.factor)
                try:
                    readable = self._select(fds, wfds, timeout, now)
                except (OSError, ValueError):   # the pty was closed under us (unplug): go round
                    continue
                with self._lock:
                    if self.link.wake_r in readable:
                        self.link.drain_wake()
                    if self.link.connected and self.link.master in readable:
                        self._receive(self.clock.now_ns())
        except Exception:                   # the emulator must say why it died, not vanish
            log.exception("fake controller thread crashed")
            raise

    def _select(self, fds: list[int], wfds: list[int], timeout: float, now: int) -> list[int]:
        """The loop's wait. select(), not epoll/poll: their millisecond timeouts (rounded up)
        would deliver reports up to a millisecond late. One that ends with nothing to read or
        write and the clock still at `now` (a paced clock held while the simulator renders: in
        a fast session most wake-ups) is waited again at once instead of a turn of the loop:
        nothing came due (every deadline is on that clock), and whatever else changes state
        wakes us (host frames, _wake) or leaves frames to send. Returns the readable fds."""
        while True:
            readable, writable, _ = select.select(fds, wfds, [], timeout)
            if readable or writable or self.link.out or self.clock.now_ns() != now:
                return readable
            self._poll_wall = time.monotonic()       # listening all along (the watchdog's count)

    def _end_stall(self) -> None:
        """Samples of the frozen interval [stall start, stall end) were never taken: skip them
        (the counter moves on, so the host sees the gap); later ones are caught up as usual."""
        end = self._stall_until
        self._stall_until = 0
        if self.fw.rate > 0 and self._next_tick < end:
            period = int(round(1e9 / self.fw.rate))
            skipped = -(-(end - self._next_tick) // period)
            self._next_tick += skipped * period
            self._sample = (self._sample + skipped) & 0xFFFFFFFF
        self._next_ctrl = max(self._next_ctrl, end)

    def _wait_ns(self, now: int) -> int:
        waits = [50_000_000]
        if self.fw.rate > 0:
            batch = max(1, int(self.cfg.report_batch)) - 1
            waits.append(self._next_tick + batch * int(round(1e9 / self.fw.rate)) - now)
        if self.fw.traj:
            waits.append(self._next_ctrl - now)
        if self._stall_until > now:
            waits.append(self._stall_until - now)
        if self._reconnect_at is not None:
            waits.append(self._reconnect_at - now)
        return max(0, min(waits))

    def _receive(self, now: int) -> bool:
        """Read and handle what the host sent; True if anything was read."""
        data = self.link.read()
        if not data:
            return False
        before = self._parser.stats.errors
        for msg in self._parser.feed(data):
            self.stats["rx_frames"] += 1
            self._host_quiet_ns = 0
            self._handle(msg, now)
        if self._parser.stats.errors != before:
            self.stats["rx_errors"] += self._parser.stats.errors - before
            self._rx_error = True
        return True

    def _host_silent(self) -> bool:
        """The watchdog's condition: the host said nothing for watchdog_s while we listened."""
        return (self.cfg.watchdog_s > 0 and self.fw.ready and not self.fw.watchdog
                and self._host_quiet_ns > self.cfg.watchdog_s * 1e9)

    def _tick(self, now: int) -> None:
        if self._host_silent() and self.link.connected:
            self._receive(now)              # host frames waiting unread (this thread was late) are not silence
        if self._host_silent():
            self.fw.watchdog = True
            self.fw.traj.clear()
            self.motors.stop()
            self._send(P.Event(0, P.EVENT_CODE["WATCHDOG"], 0xFF, 0))
        if self.fw.traj:
            while self._next_ctrl <= now:
                self.fw.run_trajectory(self._next_ctrl, self.mcu_time_us(self._next_ctrl))
                self._next_ctrl += self.CONTROL_PERIOD_NS
        else:
            self._next_ctrl = now
        if self.fw.rate <= 0:
            return
        period = int(round(1e9 / self.fw.rate))
        if self._next_tick <= now:
            n = (now - self._next_tick) // period + 1
            ts = [self._next_tick + i * period for i in range(n)]
            self._next_tick += n * period
            self._reports(ts)

    def _reports(self, ts: list[int]) -> None:
        """The reports sampled at ts (one tick each, in order). Normally in one go: the motor
        states of all of them in one MotorBank.sample_at call, their counts and status bits as
        arrays, the frames by protocol.encode_reports: the same bytes as `_report` one by one
        (the path taken whenever a fault is being injected, the link is away, the TX buffer
        could fill or the noise block ends within the burst)."""
        n = len(ts)
        noise = self._noise
        i0 = noise.i
        sample_at = getattr(self.motors, "sample_at", None)
        if (sample_at is None or not self.link.connected or self._drop or self._corrupt or self.link.garbage
                or n > noise.left() or not self.link.fits(MAX_REPORT_WIRE * n)):
            for t in ts:
                self._report(t)
            return
        q, moving = sample_at(np.array(ts, dtype=np.int64))
        jit = noise.jit
        mcus, last, off, boot, k = [], self._last_report_us, self._mcu_offset_us, self._boot_ns, self._drift_k
        for i, t in enumerate(ts):
            last = max(last, off + int(((t - boot) * k + jit[i0 + i]) // 1000))
            mcus.append(last)
        # counts: zero + sign * round-half-even(q * cpm + noise), as `_report` rounds them
        counts = self._zero_a + self._sign_a * np.rint(q * self._cpm_a + noise.enc[i0:i0 + n]).astype(np.int64)
        lo, hi = self.fw.lo_a, self.fw.hi_a
        status = np.full(n, self.fw.status_base(), dtype=np.int64)
        status[0] |= self._error_bits()
        status[np.asarray(moving, dtype=bool)] |= P.STATUS_BITS["MOVING"]
        status[((counts <= lo) | (counts >= hi)).any(axis=1)] |= P.STATUS_BITS["AT_LIMIT"]
        try:
            wire = P.encode_reports(self._tx_seq, self._sample, np.array(mcus, dtype=np.int64), counts,
                                    noise.cur[i0:i0 + n], status)
        except P.ProtocolError:            # a field out of range: the one-by-one path says which
            for t in ts:
                self._report(t)
            return
        noise.i = i0 + n
        self._last_report_us = last
        self._rx_error = self._tx_overflow = False
        sample = self._sample
        self._sample = (sample + n) & 0xFFFFFFFF
        self._tx_seq = (self._tx_seq + n) & 0xFFFF
        self.sent.extend(zip([(sample + i) & 0xFFFFFFFF for i in range(n)], mcus,
                             map(tuple, counts.tolist()), ts))
        self.link.out += wire
        self.stats["frames"] += n
        self.stats["reports"] += n

    def _report(self, t_ns: int) -> None:
        sample = self._sample
        self._sample = (self._sample + 1) & 0xFFFFFFFF
        q = self.motors.position_at(t_ns).tolist()
        noise, currents, jitter = self._noise.next()
        # Python floats on four values (numpy per call costs more than the arithmetic);
        # round() is round-half-even as np.round
        counts = tuple(z + g * round(qi * c + e) for qi, c, e, z, g in
                       zip(q, self._cpm_l, noise, self._zero_l, self._sign_l))
        mcu_t = self._mcu_offset_us + int(((t_ns - self._boot_ns) * self._drift_k + jitter) // 1000)
        mcu = max(self._last_report_us, mcu_t)
        self._last_report_us = mcu
        status = self._status(counts)
        self._rx_error = self._tx_overflow = False
        seq = self._next_seq()
        self.sent.append((sample, mcu, counts, t_ns))
        if not self.link.connected:
            self.stats["lost_while_unplugged"] += 1
            return
        if self._drop > 0:
            self._drop -= 1
            self.stats["dropped"] += 1
            return
        frame = P.encode_report(seq, sample, mcu, counts, currents, status)
        if self._corrupt > 0:
            self._corrupt -= 1
            self.stats["corrupted"] += 1
            buf = bytearray(frame)
            i = int(self._rng.integers(1, len(buf) - 1))
            buf[i] ^= int(self._rng.integers(1, 256))
            frame = bytes(buf)
        self._write(frame)
        self.stats["reports"] += 1

    def _status(self, counts: tuple[int, ...]) -> int:
        s = self.fw.status_base()
        s |= P.STATUS_BITS["MOVING"] if self.motors.moving() else 0
        s |= P.STATUS_BITS["AT_LIMIT"] if any(c <= lo or c >= hi for c, (lo, hi) in
                                              zip(counts, self.fw.lim_l)) else 0
        return s | self._error_bits()

    def _error_bits(self) -> int:
        """The link errors latched since the last report (the next report carries them once)."""
        return (P.STATUS_BITS["RX_ERROR"] if self._rx_error else 0) \
            | (P.STATUS_BITS["TX_OVERFLOW"] if self._tx_overflow else 0)

    def _next_seq(self) -> int:
        seq = self._tx_seq
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        return seq

    def _send(self, msg: P.Message) -> None:
        msg = P.with_seq(msg, self._next_seq())
        if self.link.connected:
            self._write(P.encode(msg))

    def _write(self, frame: bytes) -> None:
        if not self.link.write(frame):
            self._tx_overflow = True

    def _flush(self) -> None:
        self.link.flush()

    # --- command handling ------------------------------------------------------------------
    def _handle(self, msg: P.Message, now: int) -> None:
        mcu_rx = max(self._last_rx_us, self.mcu_time_us(now, jitter=True))
        self._last_rx_us = mcu_rx
        self.fw.handle(msg, now, mcu_rx)

    def _on_rate(self, now: int) -> None:
        self._next_tick = now              # reports from now on, at the firmware's new rate

    def _ack(self, msg: P.Message, code: str) -> None:
        """`_send(P.Ack(...))`, encoded straight from the values (one a host command)."""
        seq = self._next_seq()
        if self.link.connected:
            self._write(P.encode_ack(seq, msg.TYPE, msg.seq, P.ACK_CODE[code]))

