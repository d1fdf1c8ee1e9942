"""The fake D435: a librealsense software_device fed by the simulated world.

It sits beneath the real driver (`realsense.RealSenseCamera`), which opens its sensors, starts
them into an `rs.syncer` and aligns depth to colour exactly as it does with a D435 on USB. What
the fake models is what the driver has to cope with on the rig:

- a hardware clock that starts at 0 on power-up and runs `drift_ppm` fast or slow against the
  host clock; frames are exposed on that clock's grid (frame k reads out at k/fps camera time, so
  the frame counter and the hardware timestamps agree, as they do on the device);
- per-frame metadata: sensor_timestamp (mid-exposure, us), frame_timestamp (readout start, us),
  actual_exposure (us), frame_counter; the us counters wrap at 2**32 like the D435's;
- transfer latency: a frame reaches librealsense `readout_latency_s` plus an exponential jitter
  after its readout starts;
- a writable depth_units option (the driver sets 0.1 mm); depth is converted from the world's
  unit to the one set;
- a depth stream at 640x480 (the world's aligned geometry) or 848x480 (same focal length,
  wider field: the extra columns are invalid), registered to colour with an identity rotation;
- faults on request: drop frames (both streams or one), stall, unplug/replug (a replugged device
  is a new software_device whose clock and frame counter restart from 0).

The truth of every rendered frame is kept by frame number (`truth(frame_number)`) for /sim/truth.
The world is a `capture.cameras.base.Scene` (on the simulated rig a sim.world.SimWorld, wired in
by capture.sim_rig): `camera` (intrinsics and depth unit) and `observe(t_ns)`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pyrealsense2 as rs

from capture.cameras.base import CameraConfig, CameraError, Scene
from tdcr.camera import Intrinsics
from tdcr.clock import Clock

log = logging.getLogger(__name__)

COLOR_FPS = (6, 15, 30, 60)
DEPTH_WIDTHS = (640, 848)
WRAP_US = 1 << 32
PACE_WAIT_S = 2.0           # fast mode: longest wall wait for the host to take earlier frames
DELIVERY_YIELD_S = 0.0003   # wall time the producer sleeps after a delivery (releases the GIL)
TAKEN_WAIT_S = 0.1          # fast mode: longest wall wait for the host to stamp a delivered frame


@dataclass(frozen=True)
class FakeD435Config:
    serial: str = "000000435001"
    name: str = "Intel RealSense D435 (simulated)"
    firmware: str = "5.16.0.1"
    usb_type: str = "3.2"             # the USB link librealsense reports (a D435 on USB 2 says "2.1")
    exposure_s: float = 0.010         # colour and depth exposure (mid-exposure = readout - exposure/2)
    readout_latency_s: float = 0.030  # readout start -> frame in librealsense, minimum (USB, ISP)
    latency_jitter_s: float = 0.001   # mean of the exponential extra latency
    drift_ppm: float = 40.0           # camera clock rate error vs the host clock
    drop_probability: float = 0.0     # random whole-frame drops (USB)
    max_lag_frames: int | None = 6    # renderer this far behind: skip frames as a camera would
    max_late_s: float = 0.200         # a frame rendered this late after its delivery time is lost
                                      # (a host hiccup of the simulation up to this is absorbed:
                                      # a real camera's frames do not depend on the host's load)
    truth_frames: int = 900           # truth kept for this many recent frames
    seed: int = 0
    wrap_us: int = WRAP_US            # the metadata us counters wrap here

    def __post_init__(self) -> None:
        for name in ("exposure_s", "readout_latency_s", "latency_jitter_s"):
            if not getattr(self, name) >= 0:
                raise CameraError(f"FakeD435Config.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.drop_probability < 1:
            raise CameraError(f"FakeD435Config.drop_probability must be in [0, 1), got {self.drop_probability}")
        if abs(self.drift_ppm) > 1000:
            raise CameraError(f"FakeD435Config.drift_ppm must be within +-1000, got {self.drift_ppm}")


@dataclass
class FrameTruth:
    """What the fake knows about one frame it rendered."""

    frame_number: int
    host_mid_ns: int          # mid-exposure on the host clock (what the driver must recover)
    camera_mid_ns: int        # mid-exposure on the camera clock
    exposure_s: float
    depth_unit_m: float       # the unit of the depth it sent
    truth: Any                # the world's truth for this instant
    color: np.ndarray | None = None   # what was sent (kept only with keep_images)
    depth: np.ndarray | None = None


def _rs_intrinsics(i: Intrinsics, width: int | None = None, shift_x: float = 0.0) -> rs.intrinsics:
    out = rs.intrinsics()
    out.width = int(width or i.width)
    out.height = int(i.height)
    out.fx, out.fy = float(i.fx), float(i.fy)
    out.ppx, out.ppy = float(i.cx + shift_x), float(i.cy)
    out.model = getattr(rs.distortion, i.model, rs.distortion.brown_conrady)
    out.coeffs = [float(c) for c in i.coeffs]
    return out


def _world_intrinsics(world: Any) -> tuple[Intrinsics, float]:
    cam = getattr(world, "camera", None)
    if cam is None:
        raise CameraError("FakeD435: the world has no 'camera' (intrinsics and depth unit)")
    intr = cam.intrinsics() if callable(getattr(cam, "intrinsics", None)) else getattr(cam, "intrinsics", None)
    if not isinstance(intr, Intrinsics):
        raise CameraError(f"FakeD435: world.camera.intrinsics must give an Intrinsics, got {type(intr).__name__}")
    unit = float(getattr(cam, "depth_unit_m", 1e-4))
    return intr, unit


def _unpack(obs: Any) -> tuple[np.ndarray, np.ndarray, Any]:
    if isinstance(obs, tuple):
        color, depth, truth = (obs + (None,))[:3] if len(obs) == 2 else obs[:3]
    elif isinstance(obs, dict):
        color, depth, truth = obs["color"], obs["depth"], obs.get("truth")
    else:
        color, depth, truth = obs.color, obs.depth, getattr(obs, "truth", None)
    return color, depth, truth


class _Incarnation:
    """One plug-in of the device: a software_device, its two sensors and its own clock."""

    def __init__(self, fake: "FakeD435", boot_host_ns: int) -> None:
        f = fake.fake
        intr = fake.intrinsics
        self.boot_host_ns = boot_host_ns
        self.rate = 1.0 + f.drift_ppm * 1e-6          # camera ns per host ns
        self.dev = rs.software_device()
        self.dev.create_matcher(rs.matchers.default)   # before the sensors: the syncer needs it
        self.depth = self.dev.add_sensor("Stereo Module")
        self.color = self.dev.add_sensor("RGB Camera")
        for info, value in ((rs.camera_info.name, f.name), (rs.camera_info.serial_number, f.serial),
                            (rs.camera_info.firmware_version, f.firmware),
                            (rs.camera_info.usb_type_descriptor, f.usb_type),
                            (rs.camera_info.product_line, "D400"), (rs.camera_info.product_id, "0B07")):
            self.dev.register_info(info, value)
        rng = rs.option_range()
        rng.min, rng.max, rng.step, rng.default = 0.0, 0.01, 0.0, 0.001
        self.depth.add_option(rs.option.depth_units, rng, True)
        self.depth.set_option(rs.option.depth_units, 0.001)     # the D435's power-up default
        self.profiles: dict[int, tuple[str, int, int, int]] = {}   # uid -> (stream, width, height, fps)
        color_profiles = []
        uid = 0
        for fps in COLOR_FPS:
            vs = self._stream(rs.stream.color, uid, intr.width, intr.height, fps, rs.format.rgb8, 3,
                              _rs_intrinsics(intr))
            color_profiles.append(rs.video_stream_profile(self.color.add_video_stream(vs)))
            self.profiles[uid] = ("color", intr.width, intr.height, fps)
            uid += 1
        ident = rs.extrinsics()
        ident.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        ident.translation = [0.0, 0.0, 0.0]
        for width in sorted({intr.width, *DEPTH_WIDTHS}):
            if width < intr.width:
                continue
            for fps in COLOR_FPS:
                shift = (width - intr.width) / 2
                vs = self._stream(rs.stream.depth, uid, width, intr.height, fps, rs.format.z16, 2,
                                  _rs_intrinsics(intr, width, shift))
                p = rs.video_stream_profile(self.depth.add_video_stream(vs))
                for cp in color_profiles:
                    p.register_extrinsics_to(cp, ident)
                    cp.register_extrinsics_to(p, ident)
                self.profiles[uid] = ("depth", width, intr.height, fps)
                uid += 1
        self.next_k: int | None = None
        self.fps: int | None = None

    @staticmethod
    def _stream(kind: Any, uid: int, w: int, h: int, fps: int, fmt: Any, bpp: int, intr: Any) -> Any:
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = kind, 0, uid
        vs.width, vs.height, vs.fps, vs.fmt, vs.bpp = w, h, fps, fmt, bpp
        vs.intrinsics = intr
        return vs

    def camera_ns(self, host_ns: int) -> float:
        return (host_ns - self.boot_host_ns) * self.rate

    def host_ns(self, camera_ns: float) -> int:
        return self.boot_host_ns + int(round(camera_ns / self.rate))

    def active(self) -> tuple[Any, Any]:
        def first(sensor: Any) -> Any:
            try:
                streams = sensor.get_active_streams()
            except RuntimeError:
                return None
            return rs.video_stream_profile(streams[0]) if streams else None
        return first(self.depth), first(self.color)


class FakeD435:
    """A simulated D435 on the injected clock. Pass it as `device` to RealSenseCamera.

    Its producer thread starts when the driver first looks for the device and ends by itself
    after IDLE_EXIT_S of host time with no sensor streaming (or at stop())."""

    IDLE_EXIT_S = 5.0
    MAX_RENDER_FAILURES = 30          # consecutive world.observe failures before the fake gives up

    def __init__(self, world: Scene, clock: Clock, cfg: CameraConfig | None = None,
                 fake: FakeD435Config | None = None, *, keep_images: bool = False) -> None:
        self.world = world
        self.clock = clock
        self.cfg = cfg or CameraConfig()
        self.fake = fake or FakeD435Config(serial=self.cfg.serial or FakeD435Config.serial)
        if self.cfg.serial and self.cfg.serial != self.fake.serial:
            self.fake = replace(self.fake, serial=self.cfg.serial)
        self.intrinsics, self.world_depth_unit = _world_intrinsics(world)
        self.keep_images = keep_images
        self._rng = np.random.default_rng(self.fake.seed)
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._demand_ns = clock.now_ns()
        self._inc: _Incarnation | None = _Incarnation(self, clock.now_ns())
        self._replug_at_ns: int | None = None
        self._stall_until_ns = 0
        self._drop = {"both": 0, "color": 0, "depth": 0}
        self._truth: OrderedDict[int, FrameTruth] = OrderedDict()
        self.error: BaseException | None = None
        self.stats = {"rendered": 0, "sent": 0, "dropped_injected": 0, "dropped_random": 0,
                      "skipped_late": 0, "stalled": 0, "unplugs": 0, "replugs": 0, "render_errors": 0,
                      "push_errors": 0}
        self._render_failures = 0
        # fast mode only: a callable saying whether the host has taken what was delivered (the
        # simulated rig wires the driver's counters here), so the held clock waits for the host
        self.downstream_ready: Any = None
        # fast mode: () -> int, the frame number of the last frameset the host has taken and
        # stamped; the clock stands at a frame's delivery instant until it reaches that frame's
        # number, so the arrival time is exact
        self.host_taken: Any = None
        self._warmed = False
        self._ahead: int | None = None          # fast mode: the hold kept between two frames

    # ------------------------------------------------------------ what the driver calls
    @property
    def serial(self) -> str:
        return self.fake.serial

    def find_device(self, serial: str | None = None) -> Any:
        """The plugged-in software_device, or None while unplugged (or another serial asked)."""
        self.start()
        self._maybe_replug()
        with self._lock:
            if self._inc is None or (serial is not None and serial != self.fake.serial):
                return None
            return self._inc.dev

    # ------------------------------------------------------------ lifecycle
    def warm(self) -> None:
        """Render once before streaming: the world's first render compiles its kernels (seconds
        with numba), which must not count as the device stalling."""
        if self._warmed:
            return
        self._warmed = True
        warm = getattr(self.world, "warm", None)
        try:
            if callable(warm):
                warm()
            elif callable(getattr(self.world, "snapshot", None)):   # leaves motors and hysteresis alone
                self.world.snapshot(np.zeros(4))
            else:
                _unpack(self.world.observe(int(self.clock.now_ns())))
        except Exception:                       # a world that cannot render says so per frame
            log.debug("fake D435: warm-up render failed", exc_info=True)

    def start(self) -> None:
        self.warm()
        with self._lock:
            self._demand_ns = self.clock.now_ns()
            if self._thread is None:
                self._stop.clear()
                self._thread = threading.Thread(target=self._run, name="fake-d435", daemon=True)
                self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        t = self._thread
        if t is not None:
            t.join(timeout=5.0)
        self._thread = None

    # ------------------------------------------------------------ faults
    def drop_frames(self, n: int = 1, stream: str = "both") -> None:
        """Lose the next n frames of `stream` ("both", "color" or "depth") on the way to the host."""
        if stream not in self._drop:
            raise CameraError(f"drop_frames: stream must be one of {sorted(self._drop)}, got {stream!r}")
        with self._lock:
            self._drop[stream] += int(n)

    def stall(self, seconds: float) -> None:
        """Send nothing for `seconds` of host time (the frames exposed meanwhile are lost)."""
        with self._lock:
            self._stall_until_ns = self.clock.now_ns() + int(seconds * 1e9)

    def unplug(self) -> None:
        with self._lock:
            if self._inc is not None:
                self.stats["unplugs"] += 1
                log.info("fake D435 %s unplugged", self.fake.serial)
            self._inc = None
            self._replug_at_ns = None

    def replug(self) -> None:
        with self._lock:
            if self._inc is None:
                self._inc = _Incarnation(self, self.clock.now_ns())
                self._truth.clear()      # frame numbers restart: old truth would be ambiguous
                self.stats["replugs"] += 1
                log.info("fake D435 %s plugged in", self.fake.serial)
            self._replug_at_ns = None
        self._wake.set()

    def disappear(self, seconds: float) -> None:
        """Unplug now and plug back in after `seconds` of host time."""
        self.unplug()
        with self._lock:
            self._replug_at_ns = self.clock.now_ns() + int(seconds * 1e9)

    @property
    def connected(self) -> bool:
        return self._inc is not None

    # ------------------------------------------------------------ truth
    def frame_truth(self, frame_number: int) -> FrameTruth | None:
        with self._lock:
            return self._truth.get(int(frame_number))

    def truth(self, frame_number: int) -> Any:
        """The world's truth of a delivered frame (None once it is older than truth_frames)."""
        ft = self.frame_truth(frame_number)
        return None if ft is None else ft.truth

    truth_for = truth

    # ------------------------------------------------------------ producer
    def _maybe_replug(self) -> None:
        at = self._replug_at_ns
        if at is not None and self.clock.now_ns() >= at:
            self.replug()

    def _sleep_until(self, t_ns: int) -> bool:
        """Wait on the injected clock; False if stopped or woken by a fault."""
        while not self._stop.is_set():
            dt = t_ns - self.clock.now_ns()
            if dt <= 0:
                return True
            if self._wake.wait(min(dt * 1e-9 / self.clock.factor, 0.05)):
                self._wake.clear()
                return False
        return False

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._maybe_replug()
                with self._lock:
                    inc = self._inc
                if inc is None:
                    self._release_ahead()         # unplugged: nothing to wait for
                    with self._lock:
                        if self._replug_at_ns is None and \
                                self.clock.now_ns() - self._demand_ns > self.IDLE_EXIT_S * 1e9:
                            self._thread = None
                            return
                    self._sleep_until(self.clock.now_ns() + 20_000_000)
                    continue
                dprof, cprof = inc.active()
                if dprof is None and cprof is None:
                    inc.next_k = None
                    self._release_ahead()         # not streaming: the clock runs free
                    with self._lock:      # nobody streams or asked for the device: end the thread
                        if self.clock.now_ns() - self._demand_ns > self.IDLE_EXIT_S * 1e9:
                            self._thread = None
                            return
                    self._sleep_until(self.clock.now_ns() + 50_000_000)
                    continue
                self._demand_ns = self.clock.now_ns()
                self._one_frame(inc, dprof, cprof)
        except BaseException as exc:  # surfaced to tests; the driver sees a stalled device
            self.error = exc
            log.exception("fake D435 producer failed")
        finally:
            self._release_ahead()

    def _one_frame(self, inc: _Incarnation, dprof: Any, cprof: Any) -> None:
        """One frame; on a clock that can be held (capture.pacing.PacedClock, fast mode) the
        clock stands at the frame's delivery time until it is rendered and delivered, so no
        frame is lost to a slow renderer: simulated time waits for the world. Between frames
        a hold at the next frame's readout stays, so a producer thread the OS does not run for
        a while (a loaded machine) cannot let the clock run past frames it has not rendered."""
        hold = getattr(self.clock, "hold_at", None)
        if hold is None:
            self._frame(inc, dprof, cprof, None)
            return
        tokens: list[int] = []

        def hold_here(t_ns: int) -> None:
            tokens.append(hold(t_ns))
            self._release_ahead()               # this frame's own hold takes over

        try:
            self._frame(inc, dprof, cprof, hold_here)
        finally:
            self._hold_ahead(inc)
            for tok in tokens:
                self.clock.release(tok)

    def _hold_ahead(self, inc: _Incarnation) -> None:
        """Hold the clock at the next frame's readout until that frame is planned (fast mode)."""
        old, self._ahead = self._ahead, None
        with self._lock:
            current = self._inc is inc
        if current and inc.next_k is not None and inc.fps and not self._stop.is_set():
            self._ahead = self.clock.hold_at(inc.host_ns(inc.next_k * 1e9 / inc.fps))
        self.clock.release(old)

    def _release_ahead(self) -> None:
        tok, self._ahead = self._ahead, None
        if tok is not None:
            self.clock.release(tok)

    def _frame(self, inc: _Incarnation, dprof: Any, cprof: Any, hold: Any) -> None:
        f = self.fake
        fps = (cprof or dprof).fps()
        if fps != inc.fps:
            inc.fps, inc.next_k = fps, None
        period_cam = 1e9 / fps
        now_cam = inc.camera_ns(self.clock.now_ns())
        exposure_ns = f.exposure_s * 1e9
        k = inc.next_k
        if k is None or k * period_cam < now_cam - period_cam * 1e3:
            k = int(math.ceil((now_cam + exposure_ns) / period_cam))
        readout_cam = k * period_cam
        mid_cam = readout_cam - exposure_ns / 2
        mid_host = inc.host_ns(mid_cam)
        push_host = inc.host_ns(readout_cam) + int((f.readout_latency_s + self._rng.exponential(f.latency_jitter_s)
                                                    if f.latency_jitter_s > 0 else f.readout_latency_s) * 1e9)
        lag = (self.clock.now_ns() - push_host) * fps * 1e-9
        if f.max_lag_frames is not None and lag > f.max_lag_frames:
            skip = int(lag)
            self.stats["skipped_late"] += skip
            inc.next_k = k + skip
            return
        if hold is not None:
            hold(push_host)
        if not self._sleep_until(mid_host):       # the world can show an instant once it has passed
            return                                 # a fault or stop: re-plan this frame
        inc.next_k = k + 1
        with self._lock:
            if self._inc is not inc:
                return
            if self.clock.now_ns() < self._stall_until_ns:
                self.stats["stalled"] += 1
                return
            drop_both = self._drop["both"] > 0
            if drop_both:
                self._drop["both"] -= 1
            drop_c = self._drop["color"] > 0 and cprof is not None
            if drop_c:
                self._drop["color"] -= 1
            drop_d = self._drop["depth"] > 0 and dprof is not None
            if drop_d:
                self._drop["depth"] -= 1
        if drop_both or (drop_c and drop_d):
            self.stats["dropped_injected"] += 1
            return
        if f.drop_probability > 0 and self._rng.random() < f.drop_probability:
            self.stats["dropped_random"] += 1
            return
        unit = float(inc.depth.get_option(rs.option.depth_units))
        try:
            color, depth = self._render(mid_host, k, mid_cam, unit)
            self._render_failures = 0
        except CameraError:
            raise                                  # a world that does not fit this camera: fatal
        except Exception:                          # one bad instant of the world loses one frame
            self.stats["render_errors"] += 1
            self._render_failures += 1
            if self._render_failures >= self.MAX_RENDER_FAILURES:
                raise
            log.exception("fake D435: world.observe failed for frame %d; frame lost", k)
            return
        if self.clock.now_ns() - push_host > max(2 * period_cam, f.max_late_s * 1e9):
            # rendered far too late: a camera loses such a frame rather than send it this late
            self.stats["skipped_late"] += 1
            return
        meta = {rs.frame_metadata_value.sensor_timestamp: int(mid_cam // 1000) % f.wrap_us,
                rs.frame_metadata_value.frame_timestamp: int(readout_cam // 1000) % f.wrap_us,
                rs.frame_metadata_value.actual_exposure: int(round(f.exposure_s * 1e6)),
                rs.frame_metadata_value.frame_counter: k}
        ts_ms = readout_cam / 1e6
        # the frames are built (pixel copies) before their delivery time, so that delivery is
        # the modelled instant and not the copying after it
        pushes = []
        if dprof is not None and not drop_d:
            d = depth
            w = dprof.width()
            if w != d.shape[1]:
                pad = (w - d.shape[1]) // 2
                d = np.zeros((d.shape[0], w), np.uint16)
                d[:, pad:pad + depth.shape[1]] = depth
            pushes.append((inc.depth, _software_frame(dprof, d, 2, k, ts_ms, unit)))
        if cprof is not None and not drop_c:
            pushes.append((inc.color, _software_frame(cprof, color, 3, k, ts_ms, None)))
        if not self._sleep_until(push_host):
            if self._stop.is_set():
                return
        with self._lock:
            if self._inc is not inc:
                return
        if hold is not None and self.downstream_ready is not None:
            # fast mode: the clock stands here; let the host take the previous frames first
            self._wait_wall(self.downstream_ready, PACE_WAIT_S, 0.0005)
        for sensor, frame in pushes:
            self._push(sensor, frame, k, meta)
        if hold is None or self.host_taken is None:
            time.sleep(DELIVERY_YIELD_S)   # a device is not the host: let the driver take the frame now
        else:
            # by frame number, not by a count: a frameset the host took just before this one
            # but stamps after the push must not end the wait
            self._wait_wall(lambda: self.host_taken() >= k, TAKEN_WAIT_S, 0.00005)
        self.stats["sent"] += 1

    def _wait_wall(self, done: Any, timeout_s: float, poll_s: float) -> None:
        """Poll `done()` for up to timeout_s of wall time (fast mode: the clock stands meanwhile)."""
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline and not self._stop.is_set():
            time.sleep(poll_s)

    def _push(self, sensor: Any, frame: Any, k: int, meta: dict) -> None:
        try:
            for key, value in meta.items():
                sensor.set_metadata(key, int(value))
            sensor.on_video_frame(frame)
        except RuntimeError as exc:                # the driver stopped the sensor meanwhile
            self.stats["push_errors"] += 1
            log.debug("fake D435: frame %d not delivered: %s", k, exc)

    def _render(self, mid_host: int, k: int, mid_cam: float, unit: float) -> tuple[np.ndarray, np.ndarray]:
        color, depth, truth = _unpack(self.world.observe(int(mid_host)))
        if dataclasses.is_dataclass(truth) and hasattr(truth, "frame_number"):
            truth = dataclasses.replace(truth, frame_number=int(k))   # the world cannot know it
        color = np.ascontiguousarray(color, dtype=np.uint8)
        depth = np.asarray(depth)
        h, w = self.intrinsics.height, self.intrinsics.width
        if color.shape != (h, w, 3) or depth.shape != (h, w):
            raise CameraError(f"world.observe gave colour {color.shape} / depth {depth.shape}, "
                              f"the camera is {w}x{h}")
        if not _same_unit(unit, self.world_depth_unit):
            metres = depth.astype(np.float64) * self.world_depth_unit
            conv = np.rint(metres / unit)
            depth = np.where((depth > 0) & (conv <= 65535), conv, 0).astype(np.uint16)
        else:
            depth = np.ascontiguousarray(depth, dtype=np.uint16)
        self.stats["rendered"] += 1
        ft = FrameTruth(k, int(mid_host), int(mid_cam), self.fake.exposure_s, unit, truth,
                        color if self.keep_images else None, depth if self.keep_images else None)
        with self._lock:
            self._truth[k] = ft
            while len(self._truth) > self.fake.truth_frames:
                self._truth.popitem(last=False)
        return color, depth


def _same_unit(unit: float, world_unit: float) -> bool:
    """True when converting 16-bit depth from world_unit to unit changes no value: the option is
    a float32 (0.0001 reads back as 9.9999997e-05), and rescaling every frame by 1 + 2.5e-8 would
    cost ~1 ms a frame to round each pixel back to itself."""
    return abs(world_unit / unit - 1.0) * 65535 < 0.5


def _software_frame(profile: Any, pixels: np.ndarray, bpp: int, k: int, ts_ms: float,
                    unit: float | None) -> Any:
    frame = rs.software_video_frame()
    frame.pixels = np.ascontiguousarray(pixels)
    frame.bpp = bpp
    frame.stride = pixels.shape[1] * bpp
    frame.timestamp = ts_ms
    frame.domain = rs.timestamp_domain.hardware_clock
    frame.frame_number = k
    frame.profile = profile
    if unit is not None:
        frame.depth_units = unit
    return frame
