"""The RealSense driver against the fake D435 (a librealsense software_device): intrinsics,
aligned depth, mid-exposure timestamps, drops, stalls, unplug/replug, fast mode."""

from __future__ import annotations

import time

import numpy as np
import pytest

from capture.cameras.base import CameraConfig, CameraError
from capture.cameras.fake_d435 import FakeD435, FakeD435Config
from capture.cameras.realsense import RealSenseCamera
from tdcr.clock import ScaledClock

from fixtures.camera_standins import INTR, StandInWorld

def rig(cfg: CameraConfig | None = None, fake_cfg: FakeD435Config | None = None, factor: float = 1.0,
        keep_images: bool = False):
    clock = ScaledClock(factor)
    cfg = cfg or CameraConfig(stall_timeout_s=0.4)
    fake_cfg = fake_cfg or FakeD435Config(latency_jitter_s=0.0005)
    fake = FakeD435(StandInWorld(), clock, cfg, fake_cfg, keep_images=keep_images)
    cam = RealSenseCamera(cfg, clock, device=fake)
    return clock, fake, cam


@pytest.fixture
def opened(request):
    made = []

    def make(*a, **kw):
        clock, fake, cam = rig(*a, **kw)
        made.append((fake, cam))
        cam.open()
        return clock, fake, cam
    yield make
    for fake, cam in made:
        cam.close()
        fake.stop()
        assert fake.error is None, fake.error


def frames(cam, n, timeout_s=2.0):
    out = []
    while len(out) < n:
        f = cam.read(timeout_s)
        assert f is not None, f"no frame after {len(out)} (stats {cam.stats})"
        out.append(f)
    return out


def test_camera_intrinsics_depth_unit_extrinsics(opened):
    _, fake, cam = opened(keep_images=True)
    got = cam.intrinsics()
    assert (got.width, got.height, got.model) == (INTR.width, INTR.height, INTR.model)
    assert (got.fx, got.fy, got.cx, got.cy) == pytest.approx((INTR.fx, INTR.fy, INTR.cx, INTR.cy), rel=1e-7)
    assert got.coeffs == pytest.approx(INTR.coeffs, abs=1e-8)      # librealsense keeps float32
    assert cam.depth_scale() == pytest.approx(1e-4, rel=1e-6)       # the driver set 0.1 mm
    assert cam.extrinsics_depth_to_color_rotation == (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)
    for f in frames(cam, 5):
        ft = fake.frame_truth(f.frame_number)
        assert ft is not None and ft.depth_unit_m == pytest.approx(1e-4, rel=1e-6)
        assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
        assert np.array_equal(f.color, ft.color)                     # the very frame the fake rendered
        assert fake.truth(f.frame_number) == {"t_ns": ft.host_mid_ns}
        assert f.depth_scale == pytest.approx(1e-4, rel=1e-6)


@pytest.mark.parametrize("depth_width", [640, 848])
def test_camera_aligned_depth(opened, depth_width):
    _, fake, cam = opened(CameraConfig(depth_width=depth_width), keep_images=True)
    world = StandInWorld()
    for f in frames(cam, 3):
        ft = fake.frame_truth(f.frame_number)
        want = world.observe(ft.host_mid_ns).depth.astype(np.int64) * 10    # mm -> 0.1 mm
        assert f.depth.shape == (480, 640)
        got = f.depth.astype(np.int64)
        both = (got > 0) & (want > 0)
        exact = both & (got == want)
        assert exact.sum() > 0.99 * both.sum()
        # the rest is rs.align's splatting: a pixel takes a direct neighbour's depth, never more
        pad = np.pad(want, 1)
        near = np.zeros_like(both)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                near |= got == pad[1 + dy:1 + dy + 480, 1 + dx:1 + dx + 640]
        assert near[both].all()
        assert both.sum() > 0.9 * (want > 0).sum()                      # rs.align leaves few gaps
        hole = want == 0
        assert (got[hole] == 0).mean() > 0.8                            # holes stay holes (edges splat)


def test_camera_mid_exposure_timestamps(opened):
    _, fake, cam = opened(CameraConfig(latency_s=FakeD435Config().readout_latency_s))
    got = frames(cam, 75)
    errs, prev = [], None
    for f in got:
        ft = fake.frame_truth(f.frame_number)
        assert abs(f.camera_time_ns - ft.camera_mid_ns) < 1000       # metadata us resolution
        errs.append(f.timestamp_ns - ft.host_mid_ns)
        if prev is not None:
            # a loaded host makes the fake skip frames; each one is accounted for
            assert f.dropped_before == f.frame_number - prev - 1
        prev = f.frame_number
    errs = np.abs(np.array(errs[30:])) / 1e6
    # the residual bias is the software part of the latency (push, syncer, thread wake-ups)
    assert np.median(errs) < 2.0, errs
    assert np.percentile(errs, 90) < 4.0, errs
    # not arrival time: the mapping is smooth even though arrivals jitter
    assert cam.stats["clock"]["n"] >= 75


def test_camera_forced_drops_counted(opened):
    _, fake, cam = opened()
    frames(cam, 5)
    fake.drop_frames(3)
    got = frames(cam, 6)
    assert [f.dropped_before for f in got].count(3) == 1 and sum(f.dropped_before for f in got) == 3
    i = next(i for i, f in enumerate(got) if f.dropped_before)
    assert got[i].frame_number == got[i - 1].frame_number + 4 if i else True
    fake.drop_frames(1, stream="color")           # depth alone reaches the syncer: a lost pair
    got = frames(cam, 5)
    assert sum(f.dropped_before for f in got) == 1
    st = cam.stats
    assert st["device_drops"] == 4 and st["drops"] == 4 and st["reconnects"] == 0


def test_camera_short_stall_is_drops_not_reconnect(opened):
    _, fake, cam = opened()
    frames(cam, 3)
    fake.stall(0.2)                               # < stall_timeout_s = 0.4
    got = frames(cam, 10)
    lost = sum(f.dropped_before for f in got)
    assert 4 <= lost <= 8
    assert cam.stats["reconnects"] == 0 and cam.stats["device_drops"] == lost


@pytest.mark.timing
def test_camera_long_stall_reopens_and_keeps_the_clock(opened):
    _, fake, cam = opened(CameraConfig(stall_timeout_s=0.3, latency_s=FakeD435Config().readout_latency_s))
    frames(cam, 40)
    st0 = cam.stats
    fake.stall(0.6)                               # > stall_timeout_s: the driver reopens the device
    got = frames(cam, 12, timeout_s=3.0)
    got = got[next(i for i, f in enumerate(got) if f.dropped_before):]   # skip what was queued before
    assert got[0].meta.get("reconnected") is True and "device_restarted" not in got[0].meta
    assert 14 <= got[0].dropped_before <= 22      # counted from the frame counter, which went on
    ft = fake.frame_truth(got[0].frame_number)
    assert abs(got[0].timestamp_ns - ft.host_mid_ns) < 4_000_000    # the clock fit survived
    st = cam.stats
    assert st["reconnects"] >= 1 and st["reconnect_drops"] == 0
    assert st["device_drops"] - st0["device_drops"] >= got[0].dropped_before


@pytest.mark.timing
def test_camera_disappear_reappear(opened):
    _, fake, cam = opened()
    before = frames(cam, 5)
    fake.disappear(0.8)
    t0 = time.monotonic()
    queued = frames(cam, 12, timeout_s=5.0)       # what was queued before the unplug, then after
    i = next(i for i, f in enumerate(queued) if f.meta.get("reconnected"))
    assert time.monotonic() - t0 > 0.6
    got, last_before = queued[i], (before + queued[:i])[-1]
    assert got.meta.get("device_restarted") is True
    assert got.frame_number < last_before.frame_number      # the replugged device restarted its counter
    assert 20 <= got.dropped_before <= 40                   # ~0.8-1 s of frames at 30 fps
    after = queued[i + 1:] + frames(cam, 2)
    assert all(f.dropped_before == 0 for f in after)
    assert all(b.timestamp_ns > a.timestamp_ns for a, b in zip([got] + after, after))
    st = cam.stats
    assert st["reconnects"] == 1 and st["connected"] and fake.stats["replugs"] == 1


def test_camera_fast_mode_runs_faster_than_wall_time(opened):
    _, fake, cam = opened(CameraConfig(stall_timeout_s=2.0), factor=2.0)
    frames(cam, 30)
    t0 = time.monotonic()
    got = frames(cam, 40)
    wall = time.monotonic() - t0
    span = (got[-1].timestamp_ns - got[0].timestamp_ns) / 1e9
    counted = got[-1].frame_number - got[0].frame_number
    assert span == pytest.approx(counted / 30, rel=0.01), cam.stats     # host time, not wall time
    assert wall < span / 1.5
    # a loaded host may lose frames at 2x; if so they are all accounted for
    assert sum(f.dropped_before for f in got[1:]) == counted - (len(got) - 1)


def test_camera_queue_overflow_counts_and_carries(opened):
    _, fake, cam = opened(CameraConfig(queue_size=4))
    got = frames(cam, 2)
    deadline = time.monotonic() + 5.0             # ~15 frames arrive (0.5 s, longer on a busy machine), 4 fit
    while cam.stats["frames"] < len(got) + 14 and time.monotonic() < deadline:
        time.sleep(0.02)
    fake.stall(30.0)                              # then nothing more
    while (f := cam.read(0.5)) is not None:
        got.append(f)
    st = cam.stats
    assert st["queue_drops"] >= 8 and st["queue_depth"] == 0
    # every frame lost, in the queue or before it, is reported by the frame after it
    assert sum(f.dropped_before for f in got) == st["drops"]
    assert sum(f.dropped_before for f in got) == got[-1].frame_number - got[0].frame_number - (len(got) - 1)


def test_camera_errors_name_the_problem():
    clock, fake, _ = rig()
    fake.unplug()
    cam = RealSenseCamera(CameraConfig(reconnect_timeout_s=0.3), clock, device=fake)
    with pytest.raises(CameraError, match="no RealSense device 000000435001"):
        cam.open()
    fake.replug()
    cam = RealSenseCamera(CameraConfig(fps=25), clock, device=fake)
    with pytest.raises(CameraError, match=r"profile 640x480@25.*offers.*640x480@30"):
        cam.open()
    fake.stop()


@pytest.mark.timing
def test_camera_60fps_and_serial_selection(opened):
    _, fake, cam = opened(CameraConfig(fps=60, serial="000000435001"))
    frames(cam, 60, timeout_s=5.0)                # the clock fit converges over the first second
    got = frames(cam, 30, timeout_s=5.0)
    counted = got[-1].frame_number - got[0].frame_number
    span = (got[-1].timestamp_ns - got[0].timestamp_ns) / 1e9
    assert span == pytest.approx(counted / 60, rel=0.01)
    assert cam.stats["fps"] == pytest.approx(60, rel=0.05) or cam.stats["drops"] > 0


def test_camera_wrong_serial_and_no_device():
    clock, fake, _ = rig()
    with pytest.raises(CameraError, match="no RealSense device 123456789012"):
        RealSenseCamera(CameraConfig(serial="123456789012", reconnect_timeout_s=0.2), clock, device=fake).open()
    fake.stop()
    # no device argument: librealsense's own context (no camera on a CI machine)
    import pyrealsense2 as rs
    if len(rs.context().query_devices()) == 0:
        with pytest.raises(CameraError, match=r"no RealSense device \(any\)"):
            RealSenseCamera(CameraConfig(reconnect_timeout_s=0.2), clock).open()


def test_camera_fake_thread_ends_when_idle_and_comes_back():
    clock, fake, cam = rig()
    fake.IDLE_EXIT_S = 0.3
    cam.open()
    frames(cam, 3)
    cam.close()
    t0 = time.monotonic()
    while fake._thread is not None and time.monotonic() - t0 < 3.0:
        time.sleep(0.05)
    assert fake._thread is None
    cam = RealSenseCamera(CameraConfig(), clock, device=fake)
    cam.open()
    assert len(frames(cam, 3)) == 3
    cam.close()
    fake.stop()
    assert fake.error is None


class _FlakyWorld(StandInWorld):
    fail = 0

    def observe(self, t_ns):
        if self.fail > 0:
            self.fail -= 1
            raise ValueError("no truth at this instant")
        return super().observe(t_ns)


def test_camera_world_failure_loses_frames_not_the_camera():
    clock = ScaledClock(1.0)
    world = _FlakyWorld()
    fake = FakeD435(world, clock, CameraConfig(), FakeD435Config())
    cam = RealSenseCamera(CameraConfig(), clock, device=fake)
    cam.open()
    try:
        frames(cam, 3)
        world.fail = 3
        got = frames(cam, 8)
        assert fake.stats["render_errors"] == 3 and fake.error is None
        assert sum(f.dropped_before for f in got) >= 3
        world.fail = 10 ** 6                      # a world that never answers: the fake gives up
        t0 = time.monotonic()
        while fake.error is None and time.monotonic() - t0 < 5.0:
            time.sleep(0.05)
        assert isinstance(fake.error, ValueError)
    finally:
        cam.close()
        fake.stop()


def test_float32_depth_unit_is_not_a_conversion():
    """The depth_units option is a float32: 1e-4 reads back as 9.9999997e-05. Skipping the
    rescale there must give exactly the converted values; a real change of unit must not skip."""
    from capture.cameras.fake_d435 import _same_unit

    unit = float(np.float32(1e-4))
    d = np.arange(0, 65536, dtype=np.int64)
    conv = np.rint(d * 1e-4 / unit)
    assert _same_unit(unit, 1e-4) and np.array_equal(conv, d)
    assert not _same_unit(1e-4, 1e-3) and not _same_unit(1e-4, 1e-4 * (1 + 2e-5))


def test_camera_frames_held_long_stay_intact_and_starve_nothing(opened):
    """The driver hands out librealsense's own buffers (no copy): a consumer holding many
    frames (the daemon's queues hold up to ~40) keeps each one's pixels as they were read,
    and the device and the aligner go on delivering (without frame.keep(), a few dozen held
    frames make rs.align fail for want of buffers)."""
    _, fake, cam = opened(CameraConfig(queue_size=64, stall_timeout_s=0.4))
    held = []
    for f in frames(cam, 60, timeout_s=3.0):               # a reader that failed raises here
        held.append((f, f.color.copy(), f.depth.copy()))
    numbers = [f.frame_number for f, _, _ in held]
    assert all(b > a for a, b in zip(numbers, numbers[1:]))
    assert cam.stats["reconnects"] == 0
    more = frames(cam, 5)                                  # still delivering with 60 held
    assert more[0].frame_number > numbers[-1]
    for f, color, depth in held:
        assert np.array_equal(f.color, color) and np.array_equal(f.depth, depth)
        assert f.color.dtype == np.uint8 and f.depth.dtype == np.uint16
    held[0][0].depth[0, 0] += 1                            # a consumer may still write its frame
