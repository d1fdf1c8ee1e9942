"""The real serial driver against a controller behind a pty (the same code as on the rig).

Tests taking `make_controller` (tests/devices/conftest.py) run against both the firmware emulator
and the reference firmware built for the PC; `make_rig` ones use the emulator's own fault
injection or truth log."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from capture.motors.base import ControllerConfig
from capture.motors.fake_controller import FakeController, FakeControllerConfig
from capture.motors.serial_controller import ControllerError, SerialController
from sim.motors import MotorBank, MotorConfig
from tdcr.clock import HostClock, ScaledClock
from fixtures.waiting import wait_until

CPM = 200_000.0


@pytest.fixture
def make_rig():
    opened = []

    def make(clock=None, fake_cfg=None, **ctl):
        clock = clock or HostClock()
        bank = MotorBank(MotorConfig(), clock)
        fake = FakeController(bank, clock, fake_cfg or FakeControllerConfig())
        port = fake.start()
        drv = SerialController(ControllerConfig(port=port, **ctl), clock)
        opened.append((drv, fake))
        drv.open()
        return clock, bank, fake, drv

    yield make
    for drv, fake in opened:
        drv.close()
        fake.stop()


def _check_against_sent(fake, samples):
    """Every sample the driver handed out is exactly what the firmware sampled under that number."""
    sent = {s: (mcu, counts) for s, mcu, counts, _ in fake.sent_reports()}
    for s in samples:
        mcu, counts = sent[s.seq]
        assert s.mcu_time_us == mcu and tuple(s.counts) == counts, s


MOVING = 1 << 2


def test_commands_move_the_motors(make_controller):
    clock, c, drv = make_controller()
    target = np.array([0.006, -0.004, 0.0015, 0.0])
    drv.drain()
    seq = drv.move_to(target, max_speed=0.015)
    ack = drv.wait_ack(seq, 1.0)
    assert ack is not None and ack.ok and ack.code_name == "OK"
    clock.sleep(0.1)
    assert wait_until(clock, lambda: not drv.latest().status & MOVING, 3.0)
    clock.sleep(0.1)
    np.testing.assert_allclose(c.positions_m(), target, atol=c.pos_tol_m)
    np.testing.assert_allclose(drv.latest().q, target, atol=3.0 / CPM)  # noise + quantisation
    # the speed cap was honoured (counts/s -> m/s through the encoder resolution): the reported
    # positions over 40 ms windows, so a count of quantisation is 0.1 mm/s
    samples = drv.drain()
    q, t = np.array([s.q for s in samples]), np.array([s.mcu_time_us for s in samples]) * 1e-6
    k = 20
    speed = np.abs(q[k:] - q[:-k]).max(axis=1) / (t[k:] - t[:-k])
    assert 0.014 < speed.max() <= 0.015 * 1.02 + 2.0 / CPM / 0.04, speed.max()


def test_reports_arrive_without_loss_at_500_hz(make_controller):
    clock, c, drv = make_controller()
    drv.drain()
    t0 = clock.now_ns()
    drv.move_to([0.004, 0.002, -0.003, 0.001])
    clock.sleep(2.0)
    # delivery lags sampling on a loaded machine: wait for the samples of the whole window
    assert wait_until(clock, lambda: drv.latest().host_ns >= t0 + 2_000_000_000, 3.0)
    samples = drv.drain()
    seqs = np.array([s.seq for s in samples])
    d = np.diff(seqs)
    assert np.all(d == 1), (d[d != 1], np.flatnonzero(d != 1), drv.stats, drv.events())
    assert drv.stats["lost_reports"] == 0 and drv.stats["crc_errors"] == 0
    assert len(samples) > 0.95 * 2.0 * 500
    # sampled at 500 Hz of the controller's clock, and the mapped times are the sampling's:
    # a report arrives after it was sampled, within the link's few milliseconds
    mcu = np.array([s.mcu_time_us for s in samples])
    assert abs((len(samples) - 1) / ((mcu[-1] - mcu[0]) * 1e-6) - 500.0) < 0.5
    late = np.array([s.arrival_ns - s.host_ns for s in samples])
    assert -1_000_000 < np.median(late) < 3_000_000, np.median(late)
    if c.fake is None:
        return
    fake, bank = c.fake, c.fake.motors
    _check_against_sent(fake, samples)
    when = {s: t for s, _, _, t in fake.sent_reports()}
    true_t = np.array([when[s.seq] for s in samples])
    rate = (len(samples) - 1) / ((true_t[-1] - true_t[0]) * 1e-9)
    assert abs(rate - 500.0) < 0.5
    assert len(samples) > 0.95 * 2.0 * 500
    # counts -> metres against the true motor positions at the instants the firmware sampled
    err = np.array([np.abs(s.q - bank.position_at(when[s.seq])).max() for s in samples])
    assert err.max() < 4.0 / CPM
    # and the mapped host times put the samples where they were taken (clock model, median)
    t_err = np.abs(np.array([s.host_ns - when[s.seq] for s in samples]))
    assert np.median(t_err) < 1_000_000                # early samples use the offset-only fit


def test_fitted_clock_matches_injected_offset_and_drift(make_controller):
    """The emulator's clock has an injected offset and drift; the firmware's (on the PC's own
    clock, no drift) starts 2.5 s before its 32-bit micros() wraps, so the fit spans the wrap."""
    fake_cfg = FakeControllerConfig(mcu_offset_us=123_456_789, mcu_drift_ppm=-60.0, mcu_jitter_us=3.0)
    clock, c, drv = make_controller(fake_cfg=fake_cfg, ping_hz=50.0)
    clock.sleep(4.0)
    model, truth = drv.clock_model(), c.true_clock_model()
    now_mcu = int((clock.now_ns() - truth.b) / truth.a / 1000)
    for mcu in (now_mcu - 3_500_000, now_mcu, now_mcu + 1_000_000):
        assert abs(model.to_host_ns(mcu) - truth.to_host_ns(mcu)) < 200_000      # 0.2 ms
    assert abs(model.drift_ppm - truth.drift_ppm) < 20.0
    assert model.n_samples >= 10


def test_garbage_corruption_and_drops_are_counted_never_misread(make_rig):
    clock, bank, fake, drv = make_rig()
    drv.move_to([0.003, 0.0, 0.0, -0.002])
    clock.sleep(0.2)
    drv.drain()
    for k in range(5):
        fake.inject_garbage(40 + k)
        clock.sleep(0.05)
    fake.inject_garbage(b"\x00\x00\x17\x00" + bytes(range(1, 200)))
    fake.corrupt_next(5)
    clock.sleep(0.1)
    fake.drop_next(3)
    clock.sleep(0.4)
    samples = drv.drain()
    stats = drv.stats
    _check_against_sent(fake, samples)
    # exactly the 5 corrupted and 3 dropped reports are missing: garbage cost no frame at all
    assert stats["lost_reports"] == 8
    assert stats["parse_errors"] >= 5 + 1
    assert len({s.seq for s in samples}) == len(samples)
    kinds = [e[0] for e in drv.events()]
    assert "report_gap" in kinds


def test_unplug_replug_is_survived_and_the_gap_reported(make_controller):
    clock, c, drv = make_controller()
    clock.sleep(0.2)
    before = drv.latest().seq
    c.unplug(0.4)
    assert wait_until(clock, lambda: drv.stats["reconnects"] == 1, 5.0)
    clock.sleep(0.2)
    events = drv.events()
    kinds = [e[0] for e in events]
    assert kinds.index("disconnected") < kinds.index("reconnected")
    gap_ns = next(e[2] for e in events if e[0] == "reconnected")
    assert 0.35e9 < gap_ns < 2.0e9
    gap = next(e for e in events if e[0] == "report_gap")
    assert gap[2] == before + 1 or gap[2] > before and gap[3] >= 150   # ~0.4 s x 500 Hz lost
    assert drv.latest().seq > before + gap[3]
    assert drv.stats["connected"]
    seq = drv.move_to([0.001, 0.001, 0.0, 0.0])
    assert drv.wait_ack(seq, 1.0).ok


def test_stall_gap_and_recovery(make_rig):
    clock, bank, fake, drv = make_rig()
    clock.sleep(0.1)
    fake.stall(0.2)
    clock.sleep(0.5)
    stats = drv.stats
    assert stats["disconnects"] == 0 and 99 <= stats["lost_reports"] <= 101   # 0.2 s at 500 Hz
    # current again (within a moment: a loaded host may be just catching up)
    assert wait_until(clock, lambda: drv.latest().host_ns > clock.now_ns() - 50_000_000, 1.0)


def test_limits_estop_and_refusals(make_controller):
    clock, c, drv = make_controller()
    seq = drv.move_to([0.1, 0.0, 0.0, 0.0])            # 20000 counts, beyond the 5000 soft limit
    ack = drv.wait_ack(seq, 1.0)
    assert ack is not None and not ack.ok and ack.code_name == "ERR_LIMIT"
    assert drv.wait_ack(drv.move_to([0.02, 0.0, 0.0, 0.0]), 1.0).ok
    clock.sleep(0.3)
    drv.estop()
    clock.sleep(0.1)                                    # drivers off: the motor comes to rest
    here = c.positions_m()
    assert 0.003 < here[0] < 0.02                       # it was stopped on its way
    clock.sleep(0.2)
    np.testing.assert_allclose(c.positions_m(), here, atol=c.pos_tol_m)
    assert drv.latest().status & 1                      # ESTOP bit
    ack = drv.wait_ack(drv.move_to([0.0, 0.0, 0.0, 0.0]), 1.0)
    assert ack.code_name == "ERR_ESTOP"
    assert drv.wait_ack(drv.clear(), 1.0).ok
    assert drv.wait_ack(drv.move_to([0.0, 0.0, 0.0, 0.0]), 1.0).ok
    assert wait_until(clock, lambda: not drv.latest().status & MOVING, 3.0)
    drv.events()
    code = c.inject_fault(2, drv)
    assert wait_until(clock, lambda: drv.latest().status & 2, 1.0)       # FAULT bit
    events = drv.events()
    assert any(e[0] == "controller_event" and e[2] == code and e[3] == 2 for e in events), events
    ack = drv.wait_ack(drv.move_to([0.001, 0.0, 0.0, 0.0]), 1.0)
    assert ack.code_name == "ERR_FAULT"
    seen = []                                           # the reader emits it just after the ack
    assert wait_until(clock, lambda: seen.extend(e[:1] + e[2:] for e in drv.events())
                 or ("nack", ack.acked_seq, "position", "ERR_FAULT") in seen, 1.0), seen
    c.end_fault(2)
    assert drv.wait_ack(drv.set_report_rate(5000), 1.0).code_name == "ERR_RATE"
    assert drv.wait_ack(drv.clear(), 1.0).ok
    assert drv.wait_ack(drv.move_to([0.001, 0.0, 0.0, 0.0]), 1.0).ok
    c.press_estop()
    clock.sleep(0.05)
    assert any(e[0] == "controller_event" and e[2] == "ESTOP_INPUT" for e in drv.events())
    assert drv.latest().status & 1
    assert drv.wait_ack(drv.move_to([0.0, 0.0, 0.0, 0.0]), 1.0).code_name == "ERR_ESTOP"


def test_trajectory_lands_on_the_host_timeline(make_controller):
    clock, c, drv = make_controller()
    clock.sleep(0.3)                                   # a few pings into the clock fit
    start = clock.now_ns() + 200_000_000
    times = np.array([0.0, 0.2, 0.4])
    pts = np.array([[0, 0, 0, 0], [0.002, 0, 0, 0], [0.002, 0.001, 0, 0]], float)
    drv.drain()
    for seq in drv.move_trajectory(times, pts, start_ns=start):
        assert drv.wait_ack(seq, 1.0).ok
    clock.sleep_until_ns(start + 700_000_000)
    tol = max(1e-6, c.pos_tol_m)
    np.testing.assert_allclose(c.positions_m(), pts[-1], atol=tol)
    # motor 0 follows the 10 mm/s ramp of the first segment: halfway at start + 0.1 s, where the
    # reports (on the host timeline through the clock model) show it (lag < 20 ms)
    samples = drv.drain()
    t, q = np.array([s.host_ns for s in samples]), np.array([s.q for s in samples])
    t_half = t[np.argmax(q[:, 0] >= 0.001)]
    assert 0.1e9 <= t_half - start < 0.12e9, (t_half - start) * 1e-9
    # 25 waypoints go out as three frames (10 + 10 + 5), the later ones appended
    start2 = clock.now_ns() + 100_000_000
    times2 = np.arange(25) * 0.02
    pts2 = np.outer(np.linspace(0.0, 1.0, 25), [-0.003, 0.002, 0.001, 0.0]) + pts[-1]
    seqs = drv.move_trajectory(times2, pts2, start_ns=start2)
    assert len(seqs) == 3 and all(drv.wait_ack(s, 1.0).ok for s in seqs)
    clock.sleep_until_ns(start2 + 900_000_000)
    np.testing.assert_allclose(c.positions_m(), pts2[-1], atol=tol)


def test_runs_on_a_scaled_clock(make_rig):
    clock, bank, fake, drv = make_rig(clock=ScaledClock(4.0))
    drv.drain()
    drv.move_to([0.004, -0.004, 0.002, 0.0])
    clock.sleep(4.0)                                   # one second of wall time
    samples = drv.drain()
    assert np.all(np.diff([s.seq for s in samples]) == 1) and drv.stats["lost_reports"] == 0
    _check_against_sent(fake, samples)
    when = {s: t for s, _, _, t in fake.sent_reports()}
    true_t = np.array([when[s.seq] for s in samples])
    assert abs((len(samples) - 1) / ((true_t[-1] - true_t[0]) * 1e-9) - 500.0) < 0.5
    err = np.array([np.abs(s.q - bank.position_at(when[s.seq])).max() for s in samples])
    assert err.max() < 4.0 / CPM
    # link delays are 4x longer in host time here and a loaded machine adds more: the fit is
    # coarser than on a real-time clock (typically < 0.5 ms), but never worse than its guarantee,
    # half the longest round trip it accepts (50 ms) plus drift
    truth = fake.true_clock_model()
    assert abs(drv.clock_model().to_host_ns(samples[-1].mcu_time_us)
               - truth.to_host_ns(samples[-1].mcu_time_us)) < 26_000_000


def test_open_errors_name_the_port(tmp_path):
    missing = str(tmp_path / "ttyNOPE")
    with pytest.raises(ControllerError, match="ttyNOPE"):
        SerialController(ControllerConfig(port=missing)).open()
    master, slave = os.openpty()                       # a port where nobody answers
    try:
        cfg = ControllerConfig(port=os.ttyname(slave), handshake_timeout_s=0.1)
        with pytest.raises(ControllerError, match="Hello"):
            SerialController(cfg).open()
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(ControllerError, match="counts_per_m"):
        SerialController(dataclasses.replace(ControllerConfig(), counts_per_m=(0.0,) * 4))


def test_controller_reboot_behind_a_live_port(make_controller):
    """The port stays but the MCU resets: silence -> handshake again, clock refitted, seq monotonic."""
    clock, c, drv = make_controller(silence_timeout_s=0.3)
    clock.sleep(0.3)
    c.reboot()
    assert wait_until(clock, lambda: drv.stats["reconnects"] == 1, 3.0)
    clock.sleep(0.3)
    kinds = [e[0] for e in drv.events()]
    for kind in ("disconnected", "clock_reset", "reconnected", "report_counter_reset"):
        assert kind in kinds, kinds
    samples = drv.recent()
    assert np.all(np.diff([s.seq for s in samples]) >= 1)
    truth = c.true_clock_model()
    # refitted: a few exchanges on the new clock (one alone carries its own delay; on the firmware
    # behind a real pty that is a loaded host's scheduling)
    assert wait_until(clock, lambda: drv.clock_model().n_samples >= 4, 3.0), drv.clock_model()
    last = drv.recent()[-1]
    assert abs(drv.clock_model().to_host_ns(last.mcu_time_us) - truth.to_host_ns(last.mcu_time_us)) < 200_000
    assert drv.wait_ack(drv.move_to([0.002, 0.0, 0.0, 0.0]), 1.0).ok


def test_controller_reboot_is_handshaken_again_on_its_boot_message(make_rig):
    """A reset MCU says BOOT and streams nothing until the next handshake: the driver handshakes
    again on that message, not after its silence timeout (1 s: 27 frames without encoders)."""
    clock, bank, fake, drv = make_rig(silence_timeout_s=1.0)
    clock.sleep(0.3)
    t_boot = clock.now_ns()
    fake.reboot()
    assert wait_until(clock, lambda: drv.stats["reconnects"] == 1, 3.0)
    assert wait_until(clock, lambda: drv.latest() is not None and drv.latest().host_ns > t_boot, 1.0)
    first = min(s.host_ns for s in drv.recent() if s.host_ns > t_boot)
    assert first - t_boot < 0.5e9, (first - t_boot) / 1e9       # the silence timeout is 1 s
    assert any(e[0] == "disconnected" and "BOOT" in str(e[2:]) for e in drv.events())


def test_version_refusal_is_a_clear_error(monkeypatch):
    """A controller of another major version answers Hello with ERR_VERSION: say so, at once."""
    from capture.motors import protocol as P

    clock = HostClock()
    fake = FakeController(MotorBank(clock=clock), clock)
    port = fake.start()
    try:
        # the emulator compares against P.PROTOCOL_MAJOR at run time; the driver's Hello carries
        # the version it was built with (the dataclass default), so this is a firmware 2.x
        monkeypatch.setattr(P, "PROTOCOL_MAJOR", 2)
        t0 = clock.now_ns()
        with pytest.raises(ControllerError, match="ERR_VERSION"):
            SerialController(ControllerConfig(port=port), clock).open()
        assert clock.now_ns() - t0 < 0.5e9
    finally:
        fake.stop()


def test_report_to_sample_conversion_is_the_numpy_formula():
    """The reader's scalar fast path gives exactly sign * (counts - zero) / cpm and mA * 1e-3."""
    from capture.motors import protocol as P
    from capture.motors.base import ClockModel

    cfg = ControllerConfig(port="unused", counts_per_m=(200_000.0, 123_456.7, 5_000.0, 1e6),
                           zero_counts=(0, 17, -300, 2**20), sign=(1, -1, 1, -1))
    drv = SerialController(cfg)
    drv.sync._model = ClockModel(a=1.0 + 3e-5, b=-12345.0, residual_ns=1.0, n_samples=8)
    got = []
    drv.subscribe(got.append)
    rng = np.random.default_rng(5)
    msgs = []
    for k in range(200):
        counts = tuple(int(c) for c in rng.integers(-2**31, 2**31, 4))
        cur = tuple(int(c) for c in rng.integers(-2**15, 2**15, 4)) if k % 7 else (150, P.CURRENT_NOT_MEASURED, 0, 1)
        msgs.append(P.EncoderReport(k, 1000 + k, 7_000_000 + 2000 * k, counts, cur, k & 0xFF))
        drv._dispatch(msgs[-1], 10**9 + k)
    assert len(got) == len(msgs)
    for m, s in zip(msgs, got):
        counts = np.array(m.counts, dtype=np.int64)
        np.testing.assert_array_equal(s.counts, counts)
        np.testing.assert_array_equal(s.q, np.asarray(cfg.sign) * (counts - np.asarray(cfg.zero_counts))
                                      / np.asarray(cfg.counts_per_m, dtype=float))
        if P.CURRENT_NOT_MEASURED in m.current_ma:
            assert s.current is None
        else:
            np.testing.assert_array_equal(s.current, np.array(m.current_ma, dtype=float) * 1e-3)
        assert s.host_ns == drv.clock_model().to_host_ns(m.mcu_time_us) and s.status == m.status
    assert [s.seq for s in got] == list(range(1000, 1200))


def test_host_silence_still_trips_the_watchdog(make_controller):
    """A host that stops pinging (ping_hz=0, nothing else sent) is stopped by the firmware."""
    clock, c, drv = make_controller(fake_cfg=FakeControllerConfig(watchdog_s=0.3), ping_hz=0.0)
    t0 = clock.now_ns()
    drv.move_to([0.024, 0.0, 0.0, 0.0])                 # 1.2 s at the 20 mm/s speed limit
    # a slow open may have let it trip already (an event still on its way): the move resets it
    trips = []
    assert wait_until(clock, lambda: trips.extend(e[1] - t0 for e in drv.events() if e[0] == "controller_event"
                                             and e[2] == "WATCHDOG" and e[1] > t0 + 50_000_000)
                 or trips, c.watchdog_s + 1.7)
    # not before the silence (the emulator counts it from the start of the loop turn in which
    # the move arrived: up to a turn, a few ms, early)
    assert trips[0] > c.watchdog_s * 1e9 - 10_000_000, trips
    clock.sleep(0.1)
    assert drv.latest().status & 0x80                   # WATCHDOG bit
    assert drv.stats["disconnects"] == 0                # the reports kept coming
    here = c.positions_m()
    assert 0.0 < here[0] < 0.023                        # stopped on its way
    clock.sleep(0.2)
    np.testing.assert_allclose(c.positions_m(), here, atol=c.pos_tol_m)
    # the next accepted move resets it
    assert drv.wait_ack(drv.move_to([0.0, 0.0, 0.0, 0.0]), 1.0).ok
    clock.sleep(0.05)
    assert not drv.latest().status & 0x80


def _hold_the_gil(seconds: float) -> None:
    """Keep every other thread of this process off the CPU (a host too loaded to schedule us)."""
    import sys
    import time

    old = sys.getswitchinterval()
    sys.setswitchinterval(100.0)
    try:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pass
    finally:
        sys.setswitchinterval(old)


def test_a_process_that_was_not_scheduled_is_not_a_silent_controller(make_rig):
    """Neither the driver's silence timeout nor the firmware's watchdog counts a stretch in which
    the process did not run (the flake of the tests above on a loaded 2-core host)."""
    clock, bank, fake, drv = make_rig(fake_cfg=FakeControllerConfig(watchdog_s=0.3), silence_timeout_s=0.3)
    clock.sleep(0.3)
    drv.drain()
    for _ in range(2):
        _hold_the_gil(0.8)
        clock.sleep(0.4)
    assert wait_until(clock, lambda: drv.latest().host_ns > clock.now_ns() - 50_000_000, 1.0)
    events = drv.events()
    assert drv.stats["disconnects"] == 0, events
    assert not any(e[0] == "controller_event" and e[2] == "WATCHDOG" for e in events), events
    samples = drv.drain()
    assert np.all(np.diff([s.seq for s in samples]) == 1) and drv.stats["lost_reports"] == 0
    _check_against_sent(fake, samples)


def test_batched_reports_are_the_same_stream(make_rig):
    """report_batch=4: one write per four reports, each still sampled at its own time, none lost."""
    clock, bank, fake, drv = make_rig(fake_cfg=FakeControllerConfig(report_batch=4))
    drv.move_to([0.003, -0.002, 0.001, 0.0])
    clock.sleep(0.2)
    drv.drain()
    t0 = clock.now_ns()
    assert wait_until(clock, lambda: drv.latest().host_ns >= t0 + 1_000_000_000, 3.0)
    samples = drv.drain()
    assert np.all(np.diff([s.seq for s in samples]) == 1) and drv.stats["lost_reports"] == 0
    _check_against_sent(fake, samples)
    when = {s: t for s, _, _, t in fake.sent_reports()}
    true_t = np.array([when[s.seq] for s in samples])
    assert np.all(np.diff(true_t) == 2_000_000)           # the 500 Hz sampling grid, exactly
    # delivered at most a batch (3 periods) after sampling, plus the host's own latency
    assert np.median([s.arrival_ns - when[s.seq] for s in samples]) < 8_000_000


def test_counts_of_is_the_numpy_expression():
    """Targets to counts in Python scalars give zero + sign * np.round(q * cpm) exactly,
    half-way values (round half to even) included; bad targets are refused as before."""
    cfg = ControllerConfig(counts_per_m=(200_000.0, 150_000.3, 99_999.7, 200_000.0),
                           zero_counts=(5, -7, 0, 3), sign=(1, -1, 1, -1))
    drv = SerialController(cfg)
    zero, sign, cpm = (np.asarray(v) for v in (cfg.zero_counts, cfg.sign, cfg.counts_per_m))
    rng = np.random.default_rng(5)
    for k in range(3000):
        q = rng.normal(0.0, 0.01, 4)
        if k % 3 == 0:
            q = np.round(q * 400_000) / 400_000          # many exact halves of a count
        want = tuple(int(c) for c in zero + sign * np.round(q * cpm).astype(np.int64))
        assert drv.counts_of(q) == want
        assert drv.counts_of(list(q)) == want and drv.counts_of(q.reshape(2, 2)) == want
    for bad in ([0.0, 0.0, 0.0], [0.0, float("nan"), 0.0, 0.0], [0.0, 0.0, float("inf"), 0.0]):
        with pytest.raises(ValueError, match="finite values"):
            drv.counts_of(bad)


def test_any_report_rate_up_to_the_maximum_is_accepted(make_controller):
    """docs/serial-protocol.md: SET_RATE refuses only rates above max_report_hz; reports are
    sampled at report_hz (300 Hz does not divide the firmware's 1 kHz control tick)."""
    clock, c, drv = make_controller()
    ack = drv.wait_ack(drv.set_report_rate(300), 1.0)
    assert ack is not None and ack.code_name == "OK", ack
    clock.sleep(0.2)
    drv.drain()
    clock.sleep(1.0)
    mcu = np.array([s.mcu_time_us for s in drv.drain()])
    assert abs((len(mcu) - 1) / ((mcu[-1] - mcu[0]) * 1e-6) - 300.0) < 1.0
