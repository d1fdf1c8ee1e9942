"""Camera interface: what the capture daemon needs from an RGB-D camera.

Implementations: `realsense.RealSenseCamera` (pyrealsense2; also drives the fake D435, which is a
librealsense software_device, through the same sensor/syncer/align code) and `replay` sources.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tdcr.camera import Intrinsics


class CameraError(RuntimeError):
    """A camera that cannot be used: no such device, no such profile, bad recording (names it)."""


@dataclass
class RGBDFrame:
    """One synchronised colour + aligned-depth pair."""

    frame_number: int                 # colour frame counter from the device
    timestamp_ns: int                 # mid-exposure on the host clock
    camera_time_ns: int               # the same instant on the camera's clock (hardware/global time)
    # colour and depth may be views of the driver's own frame buffers (RealSenseCamera hands
    # them out without a copy, the frames kept alive while the arrays are): treat as read-only
    color: np.ndarray                 # HxWx3 uint8, RGB
    depth: np.ndarray                 # HxW uint16 aligned to colour, in depth units (0 = invalid)
    depth_scale: float                # metres per depth unit
    dropped_before: int = 0           # frames lost between the previous delivered frame and this
    meta: dict = field(default_factory=dict)  # exposure, raw metadata, timestamp domain...


@dataclass(frozen=True)
class CameraConfig:
    serial: str | None = None         # None: the only device connected
    width: int = 640
    height: int = 480
    fps: int = 30
    depth_width: int = 640            # 848x480 allowed; aligned to colour anyway
    depth_height: int = 480
    depth_unit_m: float = 0.0001      # 0.1 mm
    reconnect_timeout_s: float = 10.0  # open() waits this long for the device to appear
    stall_timeout_s: float = 1.0      # no frame for this long (host time): reopen the device
    latency_s: float = 0.030          # readout start -> host arrival, minimum (nominal; calibrate it)
    queue_size: int = 8               # frames buffered for read(); the oldest is dropped when full
    clock_window: int = 900           # frames in the camera-clock fit (30 s at 30 fps)
    clock_offset_quantile: float = 0.0  # line through this quantile of the delays above the
                                        # envelope (0: the envelope itself); latency_s matches it


class Camera(Protocol):
    def open(self) -> None: ...
    def close(self) -> None: ...
    def intrinsics(self) -> Intrinsics: ...
    def depth_scale(self) -> float: ...
    def read(self, timeout_s: float = 1.0) -> RGBDFrame | None:
        """Next frame, or None on timeout; reconnects behind the caller's back if unplugged."""
    @property
    def stats(self) -> dict: ...      # frames, drops, reconnects, ...


class SceneOptics(Protocol):
    """The simulated camera's figures a fake camera streams with."""

    depth_unit_m: float                   # metres per unit of the depth images it renders
    def intrinsics(self) -> Intrinsics: ...


class Scene(Protocol):
    """What a fake camera sees of the simulated world (sim.world.SimWorld), seen from the
    devices layer, which never imports the simulator. `observe(t_ns)` renders the instant t_ns
    on the host clock: colour (HxWx3 uint8 RGB), depth (HxW uint16 in `camera.depth_unit_m`,
    aligned to colour) and the frame's truth, as attributes, keys or a tuple. `warm()` (compile
    the renderer before streaming) is optional."""

    camera: SceneOptics
    def observe(self, t_ns: int) -> object: ...
