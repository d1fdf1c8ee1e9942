"""A controller on its own, spoken to with raw pyserial bytes (no host driver).

Tests taking `make_controller` run against the emulator and the firmware built for the PC."""

from __future__ import annotations

import os
import time

import serial

from capture.motors import protocol as P
from capture.motors.fake_controller import FakeController, FakeControllerConfig
from sim.motors import MotorBank


def _exchange(ser, parser, msg, want, timeout_s=1.0):
    ser.write(P.encode(msg))
    deadline = time.monotonic() + timeout_s
    got = []
    while time.monotonic() < deadline:
        got += parser.feed(ser.read(max(1, ser.in_waiting)))
        hits = [m for m in got if isinstance(m, want)]
        if hits:
            return hits[0], got
    raise AssertionError(f"no {want.__name__} in {got}")


def test_handshake_refusals_and_stable_path(make_controller):
    clock, c, _ = make_controller(open=False)
    port = c.port
    assert os.path.realpath(port).startswith("/dev/pts/")
    ser = serial.serial_for_url(port, timeout=0.02)
    parser = P.StreamParser()
    ack, _ = _exchange(ser, parser, P.Move(1, (0, 0, 0, 0), 0), P.Ack)
    assert ack.code_name == "ERR_NOT_READY" and ack.acked_seq == 1
    ack, _ = _exchange(ser, parser, P.Hello(2, major=2), P.Ack)
    assert ack.code_name == "ERR_VERSION"
    info, _ = _exchange(ser, parser, P.Hello(3), P.Info)
    assert (info.major, info.n_motors, info.report_hz) == (1, 4, 0)
    pong, _ = _exchange(ser, parser, P.Ping(4, 99), P.Pong)
    assert pong.token == 99 and pong.mcu_time_us >= info.mcu_time_us
    ack, _ = _exchange(ser, parser, P.SetLimits(5, (10,) * 4, (5,) * 4, 100, 100), P.Ack)
    assert ack.code_name == "ERR_BAD_ARG"
    ack, _ = _exchange(ser, parser, P.Trajectory(6, 0, 0, ((0, (0,) * 4), (0, (1,) * 4))), P.Ack)
    assert ack.code_name == "ERR_TRAJECTORY"
    # a corrupted command is never acted on nor acknowledged: the next report says RX_ERROR
    bad = bytearray(P.encode(P.Move(8, (100, 0, 0, 0), 0)))
    bad[5] ^= 0x40
    ser.write(b"\x13\x37" + bytes(bad))
    _, got = _exchange(ser, parser, P.SetRate(9, 100), P.Ack)
    reports = [m for m in got if isinstance(m, P.EncoderReport)]
    deadline = time.monotonic() + 1.0
    while len(reports) < 5 and time.monotonic() < deadline:
        reports += [m for m in parser.feed(ser.read(max(1, ser.in_waiting))) if isinstance(m, P.EncoderReport)]
    assert reports and reports[0].status & P.STATUS_BITS["RX_ERROR"]
    assert not any(r.status & P.STATUS_BITS["RX_ERROR"] for r in reports[1:])
    got = parser.feed(ser.read(max(1, ser.in_waiting)))
    assert not any(isinstance(m, P.Ack) and m.acked_seq == 8 for m in got)
    _exchange(ser, parser, P.SetRate(10, 0), P.Ack)
    assert parser.stats.errors == 0
    ser.close()
    c.unplug(0.3)
    assert not os.path.lexists(port)
    deadline = time.monotonic() + 2.0
    while not os.path.lexists(port) and time.monotonic() < deadline:
        time.sleep(0.01)
    # a new pty (its number may be reused) at the same path
    assert os.path.realpath(port).startswith("/dev/pts/")
    ser = serial.serial_for_url(port, timeout=0.02)
    info, _ = _exchange(ser, P.StreamParser(), P.Hello(11), P.Info)
    assert info.mcu_time_us > pong.mcu_time_us           # the MCU kept running
    ser.close()


def test_tx_overflow_drops_frames_and_says_so(make_controller):
    """A host that does not read: the controller's transmit buffer fills (the emulator's is made
    small, the firmware's is the USB serial buffer) and whole frames are dropped, counted."""
    clock, c, _ = make_controller(fake_cfg=FakeControllerConfig(tx_buffer_bytes=3000), open=False)
    port = c.port
    ser = serial.serial_for_url(port, timeout=0.02)
    parser = P.StreamParser()
    _exchange(ser, parser, P.Hello(0), P.Info)
    _exchange(ser, parser, P.SetRate(1, 1000), P.Ack)
    time.sleep(1.0)                      # nobody reads: the pty fills, then the TX buffer
    reports = []
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        reports += [m for m in parser.feed(ser.read(4096)) if isinstance(m, P.EncoderReport)]
    ser.close()
    samples = [r.sample for r in reports]
    if c.fake is not None:
        assert c.fake.stats["tx_overflow"] > 0
    jumps = [i for i in range(1, len(samples)) if samples[i] != samples[i - 1] + 1]
    assert jumps, "lost reports must show as a jump in the sample counter"
    assert any(reports[i].status & P.STATUS_BITS["TX_OVERFLOW"] for i in jumps)
    assert parser.stats.errors == 0         # whole frames are dropped, never half of one


def _emulate(burst_path: bool, seed: int = 2) -> tuple[bytes, list, dict]:
    """Wire bytes, truth log and stats of the emulator ticking on a manual clock through moves,
    soft limits, an rx error, a drop and a corruption, with report bursts of 0..16 ticks."""
    import numpy as np

    from sim.motors import MotorConfig
    from tdcr.clock import ManualClock

    clock = ManualClock()
    bank = MotorBank(MotorConfig(), clock)
    fake = FakeController(bank, clock, FakeControllerConfig(report_batch=4, max_counts=(900,) * 4,
                                                            seed=seed))
    if not burst_path:
        fake._reports = lambda ts: [fake._report(t) for t in ts]     # the one-by-one codec path
    fake.link.master = -1               # "connected": frames stay in fake.link.out, read from there
    fake.fw.ready, fake.fw.rate, fake._next_tick = True, 500.0, clock.now_ns()
    rng = np.random.default_rng(seed)
    wire = bytearray()
    for i in range(2500):
        if i % 90 == 0:
            bank.command(rng.uniform(-0.006, 0.006, 4))
        if i == 700:
            fake._rx_error = True
        if i == 1100:
            fake.drop_next(3)
        if i == 1500:
            fake.corrupt_next(2)
        clock.advance(float(rng.choice([0.0005, 0.002, 0.008, 0.031])))
        fake._tick(clock.now_ns())
        wire += fake.link.out
        fake.link.out.clear()
    return bytes(wire), list(fake.sent), dict(fake.stats)


def test_report_bursts_are_the_codecs_bytes():
    """Reports sampled a burst at a time (MotorBank.sample_at, protocol.encode_reports) put the same
    bytes on the wire, log the same truth and count the same as one report at a time through
    P.encode_report: status bits (MOVING, AT_LIMIT, RX_ERROR), noise, timestamps, drops and
    corruptions included."""
    burst, single = _emulate(True), _emulate(False)
    assert burst[0] == single[0] and burst[1] == single[1] and burst[2] == single[2]
    msgs = P.StreamParser().feed(burst[0])
    status = [m.status for m in msgs if isinstance(m, P.EncoderReport)]
    for bit in ("MOVING", "AT_LIMIT", "RX_ERROR"):
        assert any(s & P.STATUS_BITS[bit] for s in status), bit
    assert any(not s & P.STATUS_BITS["MOVING"] for s in status)
    assert burst[2]["dropped"] == 3 and burst[2]["corrupted"] == 2 and len(status) > 10_000
