"""capture.cameras.align.DepthAligner against librealsense's rs.align(rs.stream.color), bit for
bit, on framesets from a librealsense software_device; the fallback for pairs it does not
reproduce; that its kernel runs without the GIL; the driver's choice of aligner."""

from __future__ import annotations

import math
import zlib
import threading
import time
import types

import numpy as np
import pyrealsense2 as rs
import pytest

from capture.cameras import realsense
from capture.cameras.align import DepthAligner, unsupported_reason
from capture.cameras.base import CameraConfig
from capture.cameras.fake_d435 import FakeD435, FakeD435Config
from capture.cameras.realsense import RealSenseCamera, _intrinsics
from tdcr.camera import Intrinsics
from tdcr.clock import ScaledClock

IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
ZERO5 = (0.0, 0.0, 0.0, 0.0, 0.0)
SMALL = (0.12, -0.25, 0.0011, -0.0017, 0.06)


def _rotation(rx: float, ry: float, rz: float) -> tuple[float, ...]:
    """A depth->colour rotation from small angles, column-major as librealsense keeps it."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    m = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]]) \
        @ np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return tuple(float(v) for v in m.T.ravel())


D435_ROT = _rotation(0.0041, -0.0032, 0.0018)
D435_T = (0.015, 0.0003, 0.0001)


def I(w, h, fx, fy, cx, cy, model="brown_conrady", coeffs=ZERO5) -> Intrinsics:
    return Intrinsics(w, h, fx, fy, cx, cy, model, coeffs)


FAKE = I(640, 480, 612, 611, 314, 238)
CASES = {
    # (a) the fake camera as the fast mode runs it: equal intrinsics, identity extrinsic
    "fake_640": (FAKE, FAKE, IDENTITY, (0.0, 0.0, 0.0)),
    # (b) the fake's wide depth mode: same focal length, ppx + 104
    "fake_848": (I(848, 480, 612, 611, 418, 238), FAKE, IDENTITY, (0.0, 0.0, 0.0)),
    # (c) D435-like pairs: colour as a D435 reports it (zero coeffs) and with small coefficients
    "d435": (I(848, 480, 421.26, 421.26, 424.31, 240.57),
             I(640, 480, 615.18, 615.42, 321.07, 243.29, "inverse_brown_conrady"), D435_ROT, D435_T),
    "d435_coeffs": (I(848, 480, 421.26, 421.26, 424.31, 240.57, "brown_conrady", SMALL),
                    I(640, 480, 615.18, 615.42, 321.07, 243.29, "inverse_brown_conrady", SMALL), D435_ROT, D435_T),
    # the other colour models librealsense handles, and an inverse-distorted depth stream
    "color_modified_bc": (I(848, 480, 421.26, 421.26, 424.31, 240.57),
                          I(640, 480, 615.18, 615.42, 321.07, 243.29, "modified_brown_conrady", SMALL),
                          D435_ROT, D435_T),
    "color_brown_conrady": (I(848, 480, 421.26, 421.26, 424.31, 240.57),
                            I(640, 480, 615.18, 615.42, 321.07, 243.29, "brown_conrady", SMALL), D435_ROT, D435_T),
    "depth_inverse_bc": (I(848, 480, 421.26, 421.26, 424.31, 240.57, "inverse_brown_conrady", SMALL),
                         I(640, 480, 615.18, 615.42, 321.07, 243.29, "none"), D435_ROT, D435_T),
    # librealsense's "special resolution": both corners though depth has more pixels per degree
    "special_640x360": (FAKE, I(640, 360, 612, 611, 314, 178), IDENTITY, (0.0, 0.0, 0.0)),
    # colour with fewer pixels per degree than depth (one corner) and a rotation
    "color_wide": (I(640, 480, 600, 600, 320, 240), I(640, 480, 380, 380, 318, 241), D435_ROT, D435_T),
}


class SoftRig:
    """A software_device with one depth and one colour stream into a plain syncer."""

    def __init__(self, depth: Intrinsics, color: Intrinsics, rotation, translation, unit: float) -> None:
        self.di, self.ci, self.unit = depth, color, unit
        self.dev = rs.software_device()
        self.dev.create_matcher(rs.matchers.default)
        self.ds = self.dev.add_sensor("Stereo Module")
        self.cs = self.dev.add_sensor("RGB Camera")
        rng = rs.option_range()
        rng.min, rng.max, rng.step, rng.default = 0.0, 0.01, 0.0, 0.001
        self.ds.add_option(rs.option.depth_units, rng, True)
        self.ds.set_option(rs.option.depth_units, unit)
        self.cp = rs.video_stream_profile(self.cs.add_video_stream(self._vs(rs.stream.color, 0, color, rs.format.rgb8, 3)))
        self.dp = rs.video_stream_profile(self.ds.add_video_stream(self._vs(rs.stream.depth, 1, depth, rs.format.z16, 2)))
        ext = rs.extrinsics()
        ext.rotation = [float(r) for r in rotation]
        ext.translation = [float(t) for t in translation]
        self.dp.register_extrinsics_to(self.cp, ext)
        self.sync = rs.syncer()
        self.ds.open(self.dp)
        self.cs.open(self.cp)
        self.ds.start(self.sync)
        self.cs.start(self.sync)
        self.align = rs.align(rs.stream.color)
        self.k = 0
        self._color = np.zeros((color.height, color.width, 3), np.uint8)
        self.push(np.zeros((depth.height, depth.width), np.uint16))    # the first set comes unpaired
        while self.sync.try_wait_for_frames(100)[0]:
            pass

    @staticmethod
    def _vs(kind, uid, i: Intrinsics, fmt, bpp):
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = i.width, i.height, i.fx, i.fy, i.cx, i.cy
        intr.model = getattr(rs.distortion, i.model)
        intr.coeffs = [float(c) for c in i.coeffs]
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = kind, 0, uid
        vs.width, vs.height, vs.fps, vs.fmt, vs.bpp = i.width, i.height, 30, fmt, bpp
        vs.intrinsics = intr
        return vs

    def _frame(self, profile, pixels, bpp, unit):
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(pixels)
        f.bpp, f.stride = bpp, pixels.shape[1] * bpp
        f.timestamp, f.domain, f.frame_number, f.profile = self.k * 33.3, rs.timestamp_domain.hardware_clock, self.k, profile
        if unit is not None:
            f.depth_units = unit
        return f

    def push(self, depth: np.ndarray) -> None:
        self.k += 1
        self.ds.on_video_frame(self._frame(self.dp, depth, 2, self.unit))
        self.cs.on_video_frame(self._frame(self.cp, self._color, 3, None))

    def frameset(self, depth: np.ndarray):
        self.push(depth)
        while True:
            ok, fs = self.sync.try_wait_for_frames(1000)
            assert ok, "the syncer gave no frameset"
            if fs.size() == 2:
                fs.keep()
                return fs

    def rs_align(self, fs) -> np.ndarray:
        return np.asanyarray(self.align.process(fs).get_depth_frame().get_data()).copy()

    def aligner(self, fs) -> DepthAligner | None:
        """Built from what the frameset's profiles say, as the driver builds it."""
        d, c = fs.get_depth_frame(), fs.get_color_frame()
        ext = d.get_profile().get_extrinsics_to(c.get_profile())
        return DepthAligner.create(_intrinsics(d.get_profile()), _intrinsics(c.get_profile()),
                                   ext.rotation, ext.translation, d.get_units())

    def close(self) -> None:
        for s in (self.ds, self.cs):
            s.stop()
            s.close()


def scenes(h: int, w: int, seed: int, low: int = 1) -> list[np.ndarray]:
    """Random depths with holes; a near box before a far wall; depths at both ends of 16 bit
    (the low end from `low`: with a translation, a depth of a few units projects to ~1e9 px or
    beyond int32, where rs.align's corner loop runs from INT32_MIN: seconds or more a pixel)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    rand = rng.integers(150, 20000, (h, w)).astype(np.uint16)
    rand[rng.random((h, w)) < 0.15] = 0
    step = np.full((h, w), 9000, np.uint16) + (xx // 3).astype(np.uint16)
    box = (abs(xx - w // 2) < w // 6) & (abs(yy - h // 2) < h // 5)
    step[box] = 2500 + (yy[box] % 7)
    step[(xx - w // 3) ** 2 + (yy - h // 4) ** 2 < 40 ** 2] = 0
    step[:, :6] = 0
    extreme = np.where(rng.random((h, w)) < 0.5, rng.integers(low, low + 11, (h, w)),
                       rng.integers(65000, 65536, (h, w))).astype(np.uint16)
    extreme[rng.random((h, w)) < 0.1] = 0
    extreme[h // 2:, : w // 2] = 65535
    extreme[: h // 3, w // 2:] = low
    return [rand, step, extreme]


@pytest.mark.parametrize("unit", [0.0001, 0.001])
@pytest.mark.parametrize("case", sorted(CASES))
def test_bit_exact_with_rs_align(case, unit):
    di, ci, rot, tr = CASES[case]
    rig = SoftRig(di, ci, rot, tr, unit)
    # depth 1 where the extrinsic is the identity; 0.1 m where it is not (see scenes)
    low = 1 if tr == (0.0, 0.0, 0.0) else int(math.ceil(0.1 / unit))
    try:
        for k, depth in enumerate(scenes(di.height, di.width, zlib.crc32(f"{case}{unit}".encode()), low)):
            fs = rig.frameset(depth)
            al = rig.aligner(fs)
            assert al is not None, unsupported_reason(_intrinsics(fs.get_depth_frame().get_profile()),
                                                      _intrinsics(fs.get_color_frame().get_profile()),
                                                      rot, tr, unit)
            want = rig.rs_align(fs)
            got = al.align(np.asanyarray(fs.get_depth_frame().get_data()))
            assert got.shape == (ci.height, ci.width) and got.dtype == np.uint16
            bad = np.argwhere(got != want)
            assert len(bad) == 0, (f"{case} scene {k}: {len(bad)} of {got.size} pixels differ, first "
                                   f"{bad[:5].tolist()}: got {got[tuple(bad[:5].T)]} want {want[tuple(bad[:5].T)]}")
            assert (want > 0).mean() > 0.2 or k == 2       # a real comparison, not two empty images
    finally:
        rig.close()


def test_fake_pair_is_not_the_identity():
    """rs.align moves a few per cent of the pixels of two equal cameras one to the left or up
    (the top-left corner's float32 round trip truncates just below the integer): so must we."""
    al = DepthAligner(FAKE, FAKE, IDENTITY, (0, 0, 0), 1e-4)
    assert not al.both_corners
    depth = scenes(480, 640, 3)[0]
    got = al.align(depth)
    moved = (got != depth) & (depth > 0)
    assert 0.005 < moved.mean() < 0.2


def test_case_rules():
    assert DepthAligner(FAKE, FAKE, IDENTITY, (0, 0, 0), 1e-4).both_corners is False
    assert DepthAligner(*CASES["fake_848"], 1e-4).both_corners is False
    assert DepthAligner(*CASES["d435"], 1e-4).both_corners is True
    assert DepthAligner(*CASES["special_640x360"], 1e-4).both_corners is True


@pytest.mark.parametrize("depth,color,why", [
    (FAKE, I(640, 480, 612, 611, 314, 238, "kannala_brandt4", SMALL), "colour distortion model"),
    (I(640, 480, 612, 611, 314, 238, "modified_brown_conrady", SMALL), FAKE, "depth distortion model"),
    (I(641, 479, 612, 611, 314, 238), FAKE, "multiple of 8"),
    # pixels per degree that differ in the 7th digit: float32 atan2 could go either way
    (I(640, 480, 612, 611, 314, 238), I(640, 480, 612.0001, 611, 314, 238), "too close"),
])
def test_unsupported_pairs_fall_back_to_rs_align(depth, color, why):
    assert why in unsupported_reason(depth, color, IDENTITY, (0, 0, 0), 1e-4)
    assert DepthAligner.create(depth, color, IDENTITY, (0, 0, 0), 1e-4) is None
    with pytest.raises(ValueError, match=why):
        DepthAligner(depth, color, IDENTITY, (0, 0, 0), 1e-4)


def test_align_checks_shapes_and_fills_out():
    al = DepthAligner(*CASES["fake_848"], 1e-4)
    depth = scenes(480, 848, 5)[1]
    out = np.full((480, 640), 7, np.uint16)
    assert al.align(depth, out) is out
    assert np.array_equal(out, al.align(depth))             # out is cleared first
    with pytest.raises(ValueError):
        al.align(depth[:, :640])
    with pytest.raises(ValueError):
        al.align(depth.astype(np.int32))
    with pytest.raises(ValueError):
        al.align(depth, np.zeros((480, 848), np.uint16))


def _counter_rate(seconds: float) -> float:
    """Pure-Python increments per second (a thread that needs the GIL)."""
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(1000):
            n += 1
    return n / (time.perf_counter() - t0)


def _shared_fraction(work) -> tuple[float, int]:
    """The counter's speed while another thread runs work() in a loop, over its speed alone."""
    solo = max(_counter_rate(0.1) for _ in range(2))
    stop = threading.Event()
    calls = [0]

    def loop():
        while not stop.is_set():
            work()
            calls[0] += 1
    t = threading.Thread(target=loop, daemon=True)
    t.start()
    try:
        while calls[0] < 2:
            time.sleep(0.001)
        shared = _counter_rate(0.3)
    finally:
        stop.set()
        t.join()
    return shared / solo, calls[0]


def test_kernel_releases_the_gil():
    """rs.align holds the GIL for its whole run (a counter thread beside it keeps ~20-45 % of
    its speed, depending on the machine's load); the kernel does not. Two cores and other
    processes on them: the best of three tries counts."""
    al = DepthAligner(*CASES["d435"], 1e-4)
    depth = scenes(480, 848, 7)[1]
    out = np.empty((480, 640), np.uint16)
    al.align(depth, out)                                     # compiled (or loaded from the cache)
    tries = []
    for _ in range(3):
        frac, calls = _shared_fraction(lambda: al.align(depth, out))
        assert calls > 5
        tries.append(frac)
        if frac > 0.5:
            break
    assert max(tries) > 0.5, tries


# ---------------------------------------------------------------- the driver

class _World:
    class camera:
        depth_unit_m = 1e-3

        @staticmethod
        def intrinsics() -> Intrinsics:
            return Intrinsics(640, 480, 612.5, 611.0, 314.25, 238.75, "brown_conrady", (0.01, -0.02, 0.0, 0.0, 0.003))

    def __init__(self) -> None:
        yy, xx = np.mgrid[0:480, 0:640]
        self.depth = (300 + xx // 4 + yy // 8).astype(np.uint16)
        self.depth[(xx - 400) ** 2 + (yy - 100) ** 2 < 900] = 0
        self.depth[200:300, 100:250] = 250

    def observe(self, t_ns: int):
        return types.SimpleNamespace(color=np.zeros((480, 640, 3), np.uint8), depth=self.depth, truth=None)


def _open(monkeypatch, force_rs: bool, depth_width: int = 640):
    if force_rs:
        monkeypatch.setenv(realsense.FORCE_RS_ALIGN_ENV, "1")
    else:
        monkeypatch.delenv(realsense.FORCE_RS_ALIGN_ENV, raising=False)
    clock = ScaledClock(1.0)
    cfg = CameraConfig(stall_timeout_s=0.5, depth_width=depth_width)
    fake = FakeD435(_World(), clock, cfg, FakeD435Config(latency_jitter_s=0.0005), keep_images=True)
    cam = RealSenseCamera(cfg, clock, device=fake)
    cam.open()
    return fake, cam


@pytest.mark.parametrize("depth_width", [640, 848])
def test_driver_uses_the_aligner_and_matches_rs_align(monkeypatch, depth_width):
    got = {}
    for force in (False, True):
        fake, cam = _open(monkeypatch, force, depth_width)
        try:
            assert (cam._stream.aligner is None) == force
            f = None
            for _ in range(5):
                f = cam.read(2.0)
                assert f is not None
            assert f.depth.dtype == np.uint16 and f.depth.shape == (480, 640) and f.depth.flags.c_contiguous
            assert f.color.shape == (480, 640, 3)
            got[force] = f.depth.copy()
        finally:
            cam.close()
            fake.stop()
        assert fake.error is None
    # the world is static: the same aligned depth either way, bit for bit
    assert np.array_equal(got[False], got[True])
    assert (got[False] > 0).mean() > 0.5


def test_driver_frames_own_their_depth(monkeypatch):
    fake, cam = _open(monkeypatch, False)
    try:
        fs = [cam.read(2.0) for _ in range(4)]
        assert all(f is not None for f in fs)
        assert len({id(f.depth) for f in fs}) == 4
        assert not any(np.shares_memory(a.depth, b.depth) for a, b in zip(fs, fs[1:]))
    finally:
        cam.close()
        fake.stop()


def test_kernels_are_warm_before_the_device_is_asked_for(monkeypatch):
    """Loading numba's kernels takes ~0.3-1 s: done before find_device, since a fake D435 whose
    host shows no interest for 5 s of (fast) simulated time ends its producer thread."""
    from capture.cameras import align

    monkeypatch.delenv(realsense.FORCE_RS_ALIGN_ENV, raising=False)
    monkeypatch.setattr(align, "_warmed", False)
    seen = []

    def finder(serial):
        seen.append(align._warmed)
        return None
    cam = RealSenseCamera(CameraConfig(reconnect_timeout_s=0.05), ScaledClock(1.0), device=finder)
    with pytest.raises(Exception, match="no RealSense device"):
        cam.open()
    assert seen and all(seen)
