"""Recordings as camera sources: our MCAP sessions and librealsense .db3 recordings."""

from __future__ import annotations

import gc

import numpy as np
import pyrealsense2 as rs
import pytest

from capture import writer as W
from capture.cameras.base import CameraConfig, CameraError
from capture.cameras.fake_d435 import FakeD435, FakeD435Config
from capture.cameras.realsense import RealSenseCamera
from capture.cameras.replay import McapReplayCamera, RealSenseFileCamera, open_replay
from tdcr import messages as M
from tdcr.camera import Intrinsics
from tdcr.clock import ScaledClock

INTR = Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5, "brown_conrady", (0.1, 0.0, 0.0, 0.0, 0.0))


def _session(path, color_format, n=6, t0=1_765_000_000_000_000_000):
    w = W.RecordingWriter(path, W.WriterConfig(color_format=color_format))
    w.open()
    w.add_metadata("session", {"depth_scale_m": repr(1e-4), "fps": "30"})
    w.write(M.TOPIC_CAMERA_CALIBRATION, W.calibration_message(INTR, t0), t0)
    rng = np.random.default_rng(3)
    sent = []
    for k in range(n):
        t = t0 + k * 33_333_333
        color = np.zeros((48, 64, 3), np.uint8)
        color[:, :, 0] = 40 * k % 256
        color[8:20, 10:30, 1] = 200
        depth = rng.integers(0, 9000, (48, 64)).astype(np.uint16)
        if k == 3:                          # frame 103 lost by the camera, then 104 with the flag
            continue
        w.write(M.TOPIC_COLOR, W.color_message(color, t, w.cfg), t)
        w.write(M.TOPIC_DEPTH, W.depth_message(depth, t), t)
        flags = M.SYNC_FLAGS["FRAME_DROP_BEFORE"] if k == 4 else 0
        w.write(M.TOPIC_FRAME_SYNC, M.FrameSync(timestamp=t, frame_number=100 + k, camera_time_ns=5000 + k,
                                                flags=flags), t)
        sent.append((t, 100 + k, color, depth))
    w.close()
    return sent


@pytest.mark.parametrize("color_format", ["raw", "jpeg"])
def test_camera_replay_mcap(tmp_path, color_format):
    path = tmp_path / "s.mcap"
    sent = _session(path, color_format)
    cam = open_replay(path)
    assert isinstance(cam, McapReplayCamera)
    cam.open()
    got = []
    while (f := cam.read()) is not None:
        got.append(f)
    assert [(f.timestamp_ns, f.frame_number) for f in got] == [(t, fn) for t, fn, _, _ in sent]
    for f, (_, _, color, depth) in zip(got, sent):
        assert np.array_equal(f.depth, depth)                   # depth is lossless
        if color_format == "raw":
            assert np.array_equal(f.color, color)
        else:
            assert np.abs(f.color.astype(int) - color).mean() < 4
        assert f.depth_scale == pytest.approx(1e-4)
    assert [f.dropped_before for f in got] == [0, 0, 0, 1, 0]
    assert cam.intrinsics() == INTR
    assert cam.stats["eof"] and cam.stats["frames"] == 5
    cam.close()


def test_camera_replay_errors(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap at all")
    with pytest.raises(CameraError, match="x.mcap"):
        McapReplayCamera(bad).open()
    with pytest.raises(CameraError, match="cannot replay '.avi'"):
        open_replay(tmp_path / "a.avi")
    with pytest.raises(CameraError, match="no such recording"):
        RealSenseFileCamera(tmp_path / "none.db3").open()


class _World:
    def __init__(self):
        self.camera = type("C", (), {"depth_unit_m": 1e-4, "intrinsics": lambda self: Intrinsics(
            640, 480, 600.0, 600.0, 320.0, 240.0)})()

    def observe(self, t_ns):
        color = np.full((480, 640, 3), (t_ns // 1_000_000) % 256, np.uint8)
        yy, xx = np.mgrid[0:480, 0:640]
        depth = (4000 + 3 * xx + 2 * yy).astype(np.uint16)          # a slanted wall ...
        depth[100:220, 250:400] = 2500                                # ... a box in front of it
        depth[(xx * 7 + yy * 3) % 97 == 0] = 0                        # ... and holes
        return color, depth, None


def _replay_all(path):
    replay = RealSenseFileCamera(path)
    replay.open()
    got = []
    while (f := replay.read()) is not None:
        got.append(f)
    replay.close()
    return replay, got


def test_camera_replay_librealsense_recording(tmp_path, monkeypatch):
    """Record the fake through rs.recorder (2.59 writes .db3) while the driver streams, replay it."""
    path = tmp_path / "fake.db3"
    clock = ScaledClock(1.0)
    fake = FakeD435(_World(), clock, CameraConfig(), FakeD435Config(), keep_images=True)
    rec = rs.recorder(str(path), fake.find_device())
    cam = RealSenseCamera(CameraConfig(), clock, device=lambda serial: rec)
    cam.open()
    live = [cam.read(2.0) for _ in range(12)]
    cam.close()
    fake.stop()
    del rec, cam
    gc.collect()
    replay, got = _replay_all(path)
    assert replay.intrinsics().fx == pytest.approx(600.0)
    assert replay._aligner is not None                     # the live driver's aligner, not rs.align
    by_fn = {f.frame_number: f for f in got}
    common = [f for f in live if f.frame_number in by_fn]
    assert len(common) >= 10
    for f in common:
        r = by_fn[f.frame_number]
        assert r.camera_time_ns == f.camera_time_ns           # same metadata, same mid-exposure
        assert np.array_equal(r.color, f.color) and np.array_equal(r.depth, f.depth)
        assert r.depth_scale == pytest.approx(1e-4, rel=1e-6)
    # the same recording aligned by rs.align gives the same depth
    monkeypatch.setenv("TDCR_RS_ALIGN", "1")
    replay_rs, got_rs = _replay_all(path)
    assert replay_rs._aligner is None
    rs_by_fn = {f.frame_number: f for f in got_rs}
    both = [fn for fn in by_fn if fn in rs_by_fn]
    assert len(both) >= 10
    for fn in both:
        assert np.array_equal(by_fn[fn].depth, rs_by_fn[fn].depth)
    assert (by_fn[both[0]].depth == 0).mean() > 0.01                # holes stayed holes: not trivial
