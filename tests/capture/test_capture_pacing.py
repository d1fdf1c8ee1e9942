"""PacedClock: fast-mode time that stands at a hold and goes on from there."""

import threading
import time

import pytest

from capture.pacing import PacedClock


def _read(clock) -> tuple[int, int, int]:
    """(wall ns before, clock ns, wall ns after): the reading lies between the two wall instants
    however long the thread is descheduled, so the checks below hold on a loaded machine."""
    w0 = time.monotonic_ns()
    t = clock.now_ns()
    return w0, t, time.monotonic_ns()


def test_runs_at_its_factor_without_holds():
    c = PacedClock(10.0, start_ns=0)
    a0, t0, a1 = _read(c)
    time.sleep(0.05)
    b0, t1, b1 = _read(c)
    assert 10.0 * (b0 - a1) - 2 <= t1 - t0 <= 10.0 * (b1 - a0) + 2
    assert t1 - t0 >= 10.0 * 0.05e9 - 2


def test_stands_at_a_hold_and_goes_on_from_it():
    c = PacedClock(100.0, start_ns=0)
    t_hold = c.now_ns() + 20_000_000                # 20 ms of simulated time ahead
    h = c.hold_at(t_hold)
    time.sleep(0.05)                               # 5 s simulated at 100x: it must stand
    at = c.hold_at(0)                              # a hold in the past holds "now"
    stood = c.now_ns()
    assert stood == t_hold
    c.release(at)
    assert c.now_ns() == t_hold
    c.release(h)
    after = c.now_ns()
    assert after >= stood and after - stood < 5_000_000   # no jump over the time it stood
    time.sleep(0.01)
    assert c.now_ns() > stood + 50_000_000


def test_sleep_waits_out_a_hold_and_now_is_monotonic():
    c = PacedClock(50.0, start_ns=0)
    h = c.hold_at(10_000_000)
    seen = []

    def reader():
        for _ in range(2000):
            seen.append(c.now_ns())

    th = threading.Thread(target=reader)
    th.start()
    threading.Timer(0.05, c.release, args=(h,)).start()
    w0 = time.monotonic()
    c.sleep_until_ns(30_000_000)
    assert time.monotonic() - w0 >= 0.045          # it waited for the release
    assert c.now_ns() >= 30_000_000
    th.join()
    assert all(b >= a for a, b in zip(seen, seen[1:]))


def test_moving_a_hold_and_bad_factor():
    c = PacedClock(100.0, start_ns=0)
    h = c.hold_at(5_000_000)
    time.sleep(0.01)
    assert c.now_ns() == 5_000_000
    h = c.move_hold(h, 8_000_000)
    time.sleep(0.01)
    assert c.now_ns() == 8_000_000
    c.release(h)
    c.release(h)                                   # twice: harmless
    with pytest.raises(ValueError):
        PacedClock(0.0)


def test_set_factor_goes_on_from_the_current_instant():
    clock = PacedClock(2.0)
    a0, a, a1 = _read(clock)
    time.sleep(0.05)
    s0 = time.monotonic_ns()
    clock.set_factor(20.0)
    s1 = time.monotonic_ns()
    b0, b, b1 = _read(clock)
    assert clock.factor == 20.0
    # the time before the change ran at 2x (not re-timed at 20x), the time since at 20x
    assert 2.0 * (s0 - a1) - 2 <= b - a <= 2.0 * (s1 - a0) + 20.0 * (b1 - s0) + 2
    assert b - a >= 2.0 * 0.05e9 - 2
    time.sleep(0.05)
    c0, c, c1 = _read(clock)
    assert 20.0 * (c0 - b1) - 2 <= c - b <= 20.0 * (c1 - b0) + 2
    assert c - b >= 20.0 * 0.05e9 - 2
    tok = clock.hold_at(clock.now_ns())
    held = clock.now_ns()
    clock.set_factor(5.0)
    time.sleep(0.02)
    assert clock.now_ns() == held                  # a hold still stands after the change
    clock.release(tok)
    with pytest.raises(ValueError):
        clock.set_factor(0.0)


class _DeschedulingClock(PacedClock):
    """A paced clock on a loaded machine: each time the fake camera lets the clock go, its
    thread is not run again for 50 ms of wall time (400 ms of simulated time at 8x)."""

    def release(self, token):
        super().release(token)
        if token is not None and threading.current_thread().name == "fake-d435":
            time.sleep(0.05)


def test_fast_mode_loses_no_frame_when_the_camera_thread_is_not_run():
    from fixtures.camera_standins import StandInWorld
    from capture.cameras.base import CameraConfig
    from capture.cameras.fake_d435 import FakeD435
    from capture.cameras.realsense import RealSenseCamera

    clock = _DeschedulingClock(8.0)
    cfg = CameraConfig(stall_timeout_s=5.0)
    fake = FakeD435(StandInWorld(), clock, cfg)
    got = _stream(fake, RealSenseCamera(cfg, clock, device=fake), 15)
    # the clock waited for the camera between frames too: nothing skipped as late, no gap
    assert fake.stats["skipped_late"] == 0, fake.stats
    assert [f.frame_number for f in got] == list(range(got[0].frame_number, got[0].frame_number + 15))
    assert all(f.dropped_before == 0 for f in got[1:])


def _stream(fake, cam, n: int) -> list:
    """The first n frames the driver gives; the fake camera must not have failed meanwhile."""
    cam.open()
    try:
        got = []
        while len(got) < n:
            f = cam.read(5.0)
            assert f is not None, cam.stats
            got.append(f)
    finally:
        cam.close()
        fake.stop()
    assert fake.error is None, fake.error
    return got



class _SlowStampClock(PacedClock):
    """The driver's reader takes 2 ms of wall before it reads the clock (a loaded machine):
    at 8x that is 16 ms of simulated time unless the clock stands until it has stamped."""

    delay_s = 0.002

    def now_ns(self):
        if threading.current_thread().name == "realsense-reader":
            time.sleep(self.delay_s)
        return super().now_ns()


def _paced_camera(host_stamps: bool = True, stamp_delay_s: float = 0.002):
    from fixtures.camera_standins import StandInWorld
    from capture.cameras.base import CameraConfig
    from capture.cameras.fake_d435 import FakeD435, FakeD435Config
    from capture.cameras.realsense import RealSenseCamera

    clock = _SlowStampClock(8.0)
    clock.delay_s = stamp_delay_s
    cfg = CameraConfig(stall_timeout_s=5.0)
    fake = FakeD435(StandInWorld(), clock, cfg, FakeD435Config(latency_jitter_s=0.0))
    cam = RealSenseCamera(cfg, clock, device=fake)
    # wired as capture.rig wires the simulated rig
    fake.downstream_ready = lambda: fake.stats["sent"] - cam.handled <= 1
    fake.host_taken = (lambda: cam.stamped_frame) if host_stamps else (lambda: -1)
    return clock, fake, cam


def _arrival_after_delivery_us(host_stamps: bool = True, n: int = 20, stamp_delay_s: float = 0.002) -> list[float]:
    """Per frame: the driver's arrival stamp minus the fake's modelled delivery instant (its
    readout plus the fixed readout latency), in us."""
    clock, fake, cam = _paced_camera(host_stamps, stamp_delay_s)
    got = _stream(fake, cam, n)
    out = []
    for f in got[2:]:
        ft = fake.frame_truth(f.frame_number)
        readout_host = fake._inc.host_ns(ft.camera_mid_ns + fake.fake.exposure_s * 1e9 / 2)
        out.append((f.meta["arrival_ns"] - readout_host) / 1e3 - fake.fake.readout_latency_s * 1e6)
    return out


def test_fast_mode_stamps_each_frame_at_its_modelled_delivery_instant():
    # the clock stands at a frame's delivery instant until the driver has stamped its arrival,
    # so the arrival is the modelled one to the rounding of the timestamps, however long the
    # driver took in wall time (at 8x, 0.1 ms of wall would be 0.8 ms of simulated time)
    err = _arrival_after_delivery_us()
    assert max(abs(e) for e in err) < 3.0, err


def test_fast_mode_goes_on_when_the_host_never_says_it_stamped():
    # a host that takes frames but never reports it must not stop the clock: the delivery
    # hold ends after TAKEN_WAIT_S of wall time and frames keep coming
    err = _arrival_after_delivery_us(host_stamps=False, n=8)
    assert len(err) == 6


def test_fast_mode_stamps_at_the_delivery_instant_with_a_host_a_frame_behind():
    # a host 10 ms of wall slow to stamp takes frame k-1 from the syncer before frame k is pushed
    # and stamps it after: a wait for the host's frameset count to grow ended there and let the
    # clock run on, stamping frame k up to a frame late (33 ms); the wait is for frame k's number
    err = _arrival_after_delivery_us(stamp_delay_s=0.010)
    assert max(abs(e) for e in err) < 3.0, err
