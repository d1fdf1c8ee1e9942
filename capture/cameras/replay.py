"""Recordings as a camera, for debugging without the rig (a laptop, CI).

- `McapReplayCamera`: one of our MCAP sessions: /camera/color (foxglove.CompressedImage jpeg or
  RawImage rgb8), /camera/depth (RawImage 16UC1), /camera/calibration (intrinsics), and, when
  present, /rig/frame_sync for frame numbers and camera times; the depth unit comes from the
  `session` metadata (depth_scale_m). Colour and depth are paired by timestamp.
- `RealSenseFileCamera`: a librealsense recording (.bag from older SDKs, .db3 from 2.56 on)
  played through rs.config.enable_device_from_file + rs.pipeline, aligned like the live camera.

Frames keep their recorded timestamps (a replay does not pretend to be live). With
`realtime=True` read() paces them on the injected clock at the recorded rate. At the end of the
file read() returns None and `stats["eof"]` is True. The raw file is only ever read.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pyrealsense2 as rs

from capture.cameras.base import CameraError, Intrinsics, RGBDFrame
from capture.cameras.realsense import _intrinsics, choose_aligner, frame_camera_time
from tdcr import messages as M
from tdcr.clock import Clock, HostClock
from tdcr.recording import Recording, RecordingError, codecs, iter_frames, open_recording

log = logging.getLogger(__name__)

REALSENSE_SUFFIXES = (".bag", ".db3")


class _Pacer:
    """Sleep so that recorded times come out at the recorded rate on the injected clock."""

    def __init__(self, clock: Clock, realtime: bool) -> None:
        self.clock, self.realtime = clock, realtime
        self._anchor: tuple[int, int] | None = None

    def wait(self, t_ns: int) -> None:
        if not self.realtime:
            return
        if self._anchor is None:
            self._anchor = (t_ns, self.clock.now_ns())
            return
        self.clock.sleep_until_ns(self._anchor[1] + (t_ns - self._anchor[0]))


# ---------------------------------------------------------------- MCAP sessions

def _intrinsics_of(cal: Any, where: str) -> Intrinsics:
    return codecs.decode_calibration(cal, where)


class McapReplayCamera:
    """A recorded session as a Camera (read through the recording layer: a truncated or
    damaged recording gives the frames it holds)."""

    def __init__(self, path: str | Path, clock: Clock | None = None, *, realtime: bool = False,
                 depth_scale_m: float | None = None) -> None:
        self.path = Path(path)
        self.clock = clock or HostClock()
        self._pacer = _Pacer(self.clock, realtime)
        self._depth_scale = depth_scale_m
        self._intr: Intrinsics | None = None
        self._rec: Recording | None = None
        self._it: Iterator[RGBDFrame] | None = None
        self._stats = {"frames": 0, "read": 0, "drops": 0, "unpaired": 0, "reconnects": 0, "eof": False}

    def open(self) -> None:
        try:
            self._rec = open_recording(self.path)
        except RecordingError as exc:
            raise CameraError(f"not a readable MCAP recording: {exc}") from None
        if self._depth_scale is None and "depth_scale_m" in self._rec.session:
            self._depth_scale = float(self._rec.session["depth_scale_m"])
        if self._depth_scale is None or not self._depth_scale > 0:
            raise CameraError(f"{self.path}: no depth unit (session metadata 'depth_scale_m'); pass depth_scale_m")
        self._it = self._frames(self._rec)

    def _frames(self, rec: Recording) -> Iterator[RGBDFrame]:
        index = 0
        try:
            for f in iter_frames(rec):
                if self._intr is None and rec.camera_calibration is not None:
                    self._intr = _intrinsics_of(rec.camera_calibration, f"{self.path}: /camera/calibration")
                color, _ = f.decode_color("rgb")
                s = f.sync
                fn = int(s.frame_number) if s is not None else index
                cam_t = int(s.camera_time_ns) if s is not None else f.timestamp
                dropped = int(bool(s.flags & M.SYNC_FLAGS["FRAME_DROP_BEFORE"])) if s is not None else 0
                index += 1
                self._stats["unpaired"] = rec.incomplete_frames
                yield RGBDFrame(frame_number=fn, timestamp_ns=f.timestamp, camera_time_ns=cam_t,
                                color=np.array(color, np.uint8, copy=True),
                                depth=np.array(f.depth, np.uint16, copy=True),
                                depth_scale=float(self._depth_scale), dropped_before=dropped,
                                meta={"source": str(self.path), "frame_sync": s is not None})
        except RecordingError as exc:
            raise CameraError(str(exc)) from None
        self._stats["unpaired"] = rec.incomplete_frames

    def close(self) -> None:
        self._it = None

    def intrinsics(self) -> Intrinsics:
        if self._intr is None:
            raise CameraError(f"{self.path}: no /camera/calibration read yet (call read() first, or the "
                              "recording has none)")
        return self._intr

    def depth_scale(self) -> float:
        if self._depth_scale is None:
            raise CameraError(f"{self.path}: replay not open")
        return float(self._depth_scale)

    def read(self, timeout_s: float = 1.0) -> RGBDFrame | None:
        if self._it is None:
            if self._stats["eof"]:
                return None
            raise CameraError(f"{self.path}: replay not open")
        frame = next(self._it, None)
        if frame is None:
            self._stats["eof"] = True
            self._it = None
            return None
        self._pacer.wait(frame.timestamp_ns)
        self._stats["frames"] += 1
        self._stats["read"] += 1
        self._stats["drops"] += frame.dropped_before
        return frame

    @property
    def stats(self) -> dict:
        return dict(self._stats, queue_depth=0)


# ---------------------------------------------------------------- librealsense recordings

class RealSenseFileCamera:
    """A .bag/.db3 librealsense recording as a Camera, depth aligned to colour."""

    def __init__(self, path: str | Path, clock: Clock | None = None, *, realtime: bool = False) -> None:
        self.path = Path(path)
        self.clock = clock or HostClock()
        self.realtime = realtime
        self._pipe: Any = None
        self._align = rs.align(rs.stream.color)
        self._aligner: Any = None             # DepthAligner where it reproduces rs.align
        self._intr: Intrinsics | None = None
        self._scale: float | None = None
        self._prev: dict = {}
        self._last_fn: int | None = None
        self._stats = {"frames": 0, "read": 0, "drops": 0, "unpaired": 0, "reconnects": 0, "eof": False}

    def open(self) -> None:
        if self.path.suffix not in REALSENSE_SUFFIXES:
            raise CameraError(f"{self.path}: a librealsense recording ends in {' or '.join(REALSENSE_SUFFIXES)}")
        if not self.path.is_file():
            raise CameraError(f"{self.path}: no such recording")
        cfg = rs.config()
        try:
            cfg.enable_device_from_file(str(self.path), repeat_playback=False)
            cfg.enable_stream(rs.stream.depth)
            cfg.enable_stream(rs.stream.color)
            self._pipe = rs.pipeline()
            profile = self._pipe.start(cfg)
        except RuntimeError as exc:
            raise CameraError(f"{self.path}: cannot play recording (needs depth and colour): {exc}") from exc
        profile.get_device().as_playback().set_real_time(self.realtime)
        cprof = profile.get_stream(rs.stream.color).as_video_stream_profile()
        dprof = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        self._intr = _intrinsics(cprof)
        self._scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        ext = dprof.get_extrinsics_to(cprof)
        self._aligner, how = choose_aligner(_intrinsics(dprof), self._intr, tuple(float(r) for r in ext.rotation),
                                            tuple(float(t) for t in ext.translation), self._scale)
        log.info("%s: depth aligned to colour by %s", self.path, how)

    def close(self) -> None:
        if self._pipe is not None:
            try:
                self._pipe.stop()
            except RuntimeError:
                pass
        self._pipe = None

    def intrinsics(self) -> Intrinsics:
        if self._intr is None:
            raise CameraError(f"{self.path}: replay not open")
        return self._intr

    def depth_scale(self) -> float:
        if self._scale is None:
            raise CameraError(f"{self.path}: replay not open")
        return self._scale

    def _depth_of(self, depth: Any) -> np.ndarray:
        """The frame's depth aligned to colour (by rs.align already, or here), a copy of its own."""
        raw = np.asanyarray(depth.get_data())
        if self._aligner is None:
            return np.array(raw, dtype=np.uint16, copy=True)
        self._aligner = self._aligner.for_units(float(depth.get_units()))    # as rs.align: the frame's unit
        if self._aligner is None:
            raise CameraError(f"{self.path}: depth unit {depth.get_units()} cannot be aligned here")
        return self._aligner.align(raw)

    def read(self, timeout_s: float = 1.0) -> RGBDFrame | None:
        if self._pipe is None:
            if self._stats["eof"]:
                return None
            raise CameraError(f"{self.path}: replay not open")
        wait_ms = int(max(timeout_s, 0.05) * 1000 / self.clock.factor) if self.realtime else 2000
        while True:
            ok, fs = self._pipe.try_wait_for_frames(wait_ms)
            if not ok:
                if not self.realtime:          # nothing within 2 s of a non-real-time playback: the end
                    self._stats["eof"] = True
                    self.close()
                return None
            if self._aligner is None:
                aligned = self._align.process(fs)
                color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
            else:
                color, depth = fs.get_color_frame(), fs.get_depth_frame()
            if color and depth:
                break
            self._stats["unpaired"] += 1
        cam_mid, delay_ns, meta = frame_camera_time(color, self._prev)
        fn = int(color.get_frame_number())
        dropped = fn - self._last_fn - 1 if self._last_fn is not None and fn > self._last_fn + 1 else 0
        self._last_fn = fn
        domain = color.get_frame_timestamp_domain()
        # global/system time is already the host's wall clock; a hardware clock cannot be mapped here
        if domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            t_ns = int(round(color.get_timestamp() * 1e6)) - delay_ns      # readout -> mid-exposure
            meta["time_mapping"] = "recorded global time"
        else:
            t_ns = cam_mid
            meta["time_mapping"] = "camera clock (unmapped)"
        meta["source"] = str(self.path)
        self._stats["frames"] += 1
        self._stats["read"] += 1
        self._stats["drops"] += dropped
        return RGBDFrame(frame_number=fn, timestamp_ns=t_ns, camera_time_ns=cam_mid,
                         color=np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True),
                         depth=self._depth_of(depth),
                         depth_scale=float(depth.get_units()), dropped_before=dropped, meta=meta)

    @property
    def stats(self) -> dict:
        return dict(self._stats, queue_depth=0)


def open_replay(path: str | Path, clock: Clock | None = None, *, realtime: bool = False) -> Any:
    """The replay camera for a file: .mcap -> McapReplayCamera, .bag/.db3 -> RealSenseFileCamera."""
    p = Path(path)
    if p.suffix == ".mcap":
        return McapReplayCamera(p, clock, realtime=realtime)
    if p.suffix in REALSENSE_SUFFIXES:
        return RealSenseFileCamera(p, clock, realtime=realtime)
    raise CameraError(f"{p}: cannot replay {p.suffix!r} files (want .mcap, .bag or .db3)")
