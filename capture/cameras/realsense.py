"""The D435 driver on pyrealsense2, the same code for a real camera and for the fake one.

No rs.pipeline: the driver opens the depth and colour sensors with the chosen profiles and
starts both into one `rs.syncer`, because that is what a librealsense software_device (the fake
D435) supports; so the fake runs exactly the syncer, intrinsics and metadata code that the real
camera runs. Depth is aligned to colour by `capture.cameras.align.DepthAligner` (rs.align's
result bit for bit, without holding the interpreter lock) where it reproduces rs.align for the
stream pair, else by `rs.align` itself (`TDCR_RS_ALIGN=1` forces rs.align).

Time. Each frame's mid-exposure is read on the camera's clock from metadata (sensor_timestamp,
else frame_timestamp - exposure/2, else the frame timestamp) and mapped to the host clock by a
line (offset + drift) fitted to the camera times against the host arrival times: the lower
envelope of those points (arrival = true time + latency >= true time + minimum latency), never
one arrival time alone. The minimum latency itself (readout start -> arrival) cannot be seen
from one-way timing; it is `CameraConfig.latency_s`, a calibrated constant.

Drops are gaps in the colour frame counter; a device that stops delivering for
`stall_timeout_s` is closed and looked for again (USB replug) until it is back.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import pyrealsense2 as rs

from capture.cameras.align import DepthAligner, unsupported_reason
from capture.cameras.align import warm as align_kernels_warm
from capture.cameras.base import CameraConfig, CameraError, RGBDFrame
from tdcr.camera import Intrinsics
from tdcr.clock import Clock

log = logging.getLogger(__name__)

META = rs.frame_metadata_value
WRAP_US = 1 << 32           # D435 metadata microsecond counters are 32 bit
# set (to anything but "" or "0") to align with rs.align even where DepthAligner reproduces it
FORCE_RS_ALIGN_ENV = "TDCR_RS_ALIGN"


# ---------------------------------------------------------------- camera clock -> host clock

def unwrap(prev: int | None, raw: int, wrap: int = WRAP_US) -> int:
    """Continue a wrapping counter: the value nearest `prev` congruent to raw modulo wrap."""
    if prev is None:
        return int(raw)
    base = prev - (prev % wrap)
    cand = base + int(raw)
    if cand - prev > wrap // 2:
        cand -= wrap
    elif prev - cand > wrap // 2:
        cand += wrap
    return cand


def lower_envelope(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Line y = a*x + b below every point with the least total gap to them.

    The minimiser of sum(y - a x - b) subject to y >= a x + b is the edge of the points' lower
    convex hull above mean(x) (the classic skew estimate for one-way delays).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    order = np.argsort(x, kind="stable")
    xs, ys = x[order], y[order]
    hull = _lower_hull(xs, ys)
    if len(hull) == 1 or xs[hull[-1]] == xs[hull[0]]:
        return 1.0, float(np.min(y - x))
    xm = float(np.mean(x))
    for i0, i1 in zip(hull[:-1], hull[1:]):
        if xs[i1] >= xm:
            break
    a = float((ys[i1] - ys[i0]) / (xs[i1] - xs[i0]))
    return a, float(ys[i0] - a * xs[i0])


def _lower_hull(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """Vertices of the lower convex hull of points sorted by x (collinear points dropped), by
    divide and conquer on whole arrays: a hull has a handful of vertices, so this is a few numpy
    passes where a point-by-point monotone chain spent ~5 ms of Python on a 900-frame window."""
    n = len(xs)
    if n == 0:
        return []
    # the chain starts at the lowest of the leftmost points and ends at the lowest rightmost one
    left = np.flatnonzero(xs == xs[0])
    first = int(left[np.argmin(ys[left])])
    right = np.flatnonzero(xs == xs[-1])
    last = int(right[np.argmin(ys[right])])
    if first == last:
        return [first]
    # iterative in-order walk: (i, j, candidates) -> the vertices strictly between i and j
    pending: list = [("edge", first, last, np.arange(n))]
    result: list[int] = [first]
    while pending:
        item = pending.pop()
        if item[0] == "vertex":
            result.append(item[1])
            continue
        _, i, j, cand = item
        cross = (xs[j] - xs[i]) * (ys[cand] - ys[i]) - (ys[j] - ys[i]) * (xs[cand] - xs[i])
        below = cross < 0
        if not below.any():
            continue
        sub = cand[below]
        k = int(sub[np.argmin(cross[below])])
        # in order: the part left of k, k itself, the part right of k (a stack: pushed reversed)
        pending.append(("edge", k, j, sub))
        pending.append(("vertex", k))
        pending.append(("edge", i, k, sub))
    result.append(last)
    return result


class CameraClockModel:
    """host = a * camera + b, fitted online to (camera time, arrival) pairs of recent frames."""

    MAX_DRIFT = 3e-4        # a real crystal is within ~100 ppm; a steeper hull edge is noise
    MIN_SPAN_NS = 4_000_000_000   # a hull slope over a shorter span is noisier than a crystal's drift

    def __init__(self, window: int = 900, refit_every: int = 10, offset_quantile: float = 0.0) -> None:
        if not 0 <= offset_quantile < 1:
            raise CameraError(f"clock offset quantile must be in [0, 1), got {offset_quantile}")
        self.offset_quantile = float(offset_quantile)
        # the window as offsets from (x0, y0), each point stored twice (at i and i + window) so
        # the window is always one chronological slice: a refit reads it without a conversion
        self._window = int(window)
        self._xy = np.zeros((2, 2 * self._window), dtype=np.int64)
        self._len = 0                 # points in the window
        self._head = 0                # where the next point goes (mod window)
        self._refit_every = refit_every
        self._since = 0
        self.x0 = self.y0 = 0
        self.a, self.b = 1.0, 0.0     # on x - x0 -> y - y0
        self.n = 0
        self.good = False             # a hull slope has been accepted since the last reset

    def reset(self) -> None:
        self._len = self._head = 0
        self.n = 0
        self.a, self.b = 1.0, 0.0
        self.good = False

    def add(self, camera_ns: int, arrival_ns: int) -> None:
        if not self._len:
            self.x0, self.y0 = int(camera_ns), int(arrival_ns)
        h, w = self._head, self._window
        self._xy[0, h] = self._xy[0, h + w] = int(camera_ns) - self.x0
        self._xy[1, h] = self._xy[1, h + w] = int(arrival_ns) - self.y0
        self._head = (h + 1) % w
        self._len = min(self._len + 1, w)
        self.n += 1
        self._since += 1
        if self.n <= 2 * self._refit_every or self._since >= self._refit_every:
            self._fit()

    def _fit(self) -> None:
        self._since = 0
        xf, yf = self._window_points()
        if len(xf) >= 8 and xf.max() - xf.min() >= self.MIN_SPAN_NS:
            a, b = lower_envelope(xf, yf)
            if abs(a - 1.0) <= self.MAX_DRIFT:
                self.a, self.b, self.good = a, b + self._lift(xf, yf, a, b), True
                return
            # a bent floor (a transient of late frames): keep the last good slope, lower the line
            a = self.a if self.good else 1.0
            self.a, self.b = a, float(np.min(yf - a * xf))
            return
        self.a, self.b = 1.0, float(np.min(yf - xf))

    def _window_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The window's (camera, arrival) offsets from (x0, y0), oldest first, as float64."""
        start = self._head if self._len == self._window else 0
        xy = self._xy[:, start:start + self._len].astype(np.float64)
        return xy[0], xy[1]

    def _lift(self, x: np.ndarray, y: np.ndarray, a: float, b: float) -> float:
        """Raise the envelope to the offset_quantile of the points' excess over it: the
        minimum of N delivery delays keeps falling as N grows (an extreme value), a low
        quantile does not, so a latency calibrated once holds for short and long windows."""
        if self.offset_quantile <= 0:
            return 0.0
        return float(np.quantile(y - (a * x + b), self.offset_quantile))

    def to_host(self, camera_ns: int) -> int:
        return self.y0 + int(round(self.a * (int(camera_ns) - self.x0) + self.b))

    def drift_ppm(self) -> float:
        return (self.a - 1.0) * 1e6

    def as_dict(self) -> dict:
        return {"n": self.n, "drift_ppm": self.drift_ppm(), "offset_ns": self.to_host(0) if self.n else 0}


# ---------------------------------------------------------------- device lookup

def _serial_of(dev: Any) -> str | None:
    try:
        return dev.get_info(rs.camera_info.serial_number)
    except RuntimeError:
        return None


def _context_finder(serial: str | None) -> Any:
    """The connected device with this serial (or the only one), from a fresh rs.context."""
    devices = list(rs.context().query_devices())
    if serial is None:
        if len(devices) > 1:
            raise CameraError(f"{len(devices)} RealSense devices connected "
                              f"({', '.join(str(_serial_of(d)) for d in devices)}); name one by serial")
        return devices[0] if devices else None
    for d in devices:
        if _serial_of(d) == serial:
            return d
    return None


def _finder(device: Any) -> Callable[[str | None], Any]:
    if device is None:
        return _context_finder
    if hasattr(device, "find_device"):
        return device.find_device                  # e.g. FakeD435
    if isinstance(device, rs.device):
        return lambda serial: device
    if callable(device):
        return device
    raise CameraError(f"device must be None, an rs.device, a callable or have find_device(); got {type(device).__name__}")


def _pick_profile(sensor: Any, kind: Any, fmt: Any, w: int, h: int, fps: int) -> Any:
    seen = []
    for p in sensor.get_stream_profiles():
        if p.stream_type() != kind:
            continue
        v = p.as_video_stream_profile()
        seen.append(f"{v.width()}x{v.height()}@{p.fps()} {p.format()}")
        if p.format() == fmt and v.width() == w and v.height() == h and p.fps() == fps:
            return p
    raise CameraError(f"no {kind} profile {w}x{h}@{fps} {fmt}; the device offers: {', '.join(seen) or 'none'}")


def _sensor_for(dev: Any, kind: Any) -> Any:
    for s in dev.query_sensors():
        if any(p.stream_type() == kind for p in s.get_stream_profiles()):
            return s
    raise CameraError(f"device {_serial_of(dev)} has no sensor with a {kind} stream")


def _try_set(sensor: Any, option: Any, value: float) -> bool:
    try:
        if sensor.supports(option) and not sensor.is_option_read_only(option):
            sensor.set_option(option, value)
            return True
    except RuntimeError as exc:
        log.warning("cannot set %s=%s: %s", option, value, exc)
    return False


def force_rs_align() -> bool:
    return os.environ.get(FORCE_RS_ALIGN_ENV, "") not in ("", "0")


def choose_aligner(depth: Intrinsics, color: Intrinsics, rotation: tuple[float, ...],
                   translation: tuple[float, ...], scale: float) -> tuple[DepthAligner | None, str]:
    """DepthAligner for a depth/colour pair where it reproduces rs.align (None: use rs.align),
    and what was chosen and why, for the log. The live driver and the replay of librealsense
    recordings align the same way."""
    if force_rs_align():
        return None, f"rs.align ({FORCE_RS_ALIGN_ENV} set)"
    why = unsupported_reason(depth, color, rotation, translation, scale)
    if why is not None:
        return None, f"rs.align (DepthAligner does not reproduce it here: {why})"
    return (DepthAligner(depth, color, rotation, translation, scale),
            "DepthAligner (numba, without the GIL; rs.align's result bit for bit)")


def _intrinsics(profile: Any) -> Intrinsics:
    i = profile.as_video_stream_profile().get_intrinsics()
    model = getattr(i.model, "name", str(i.model).split(".")[-1])
    return Intrinsics(i.width, i.height, float(i.fx), float(i.fy), float(i.ppx), float(i.ppy),
                      model, tuple(float(c) for c in i.coeffs))


@dataclass
class _Stream:
    """One opened device: sensors, syncer, aligner; what a reconnect throws away."""

    dev: Any
    serial: str | None
    depth: Any
    color: Any
    syncer: Any
    align: Any
    intrinsics: Intrinsics
    depth_intrinsics: Intrinsics
    depth_scale: float
    extrinsics_rotation: tuple[float, ...]
    # depth -> colour without the GIL (capture.cameras.align), None: rs.align (`align`) does it
    aligner: DepthAligner | None = None
    extrinsics_translation: tuple[float, ...] = (0.0, 0.0, 0.0)
    aligned_once: bool = False        # the aligner has seen the stream's first frameset


# ---------------------------------------------------------------- the driver

class RealSenseCamera:
    """Camera (capture.cameras.base) on pyrealsense2; `device` may be a FakeD435."""

    def __init__(self, cfg: CameraConfig | None = None, clock: Clock | None = None, device: Any = None) -> None:
        if clock is None:
            from tdcr.clock import HostClock
            clock = HostClock()
        self.cfg = cfg or CameraConfig()
        self.clock = clock
        self._find = _finder(device)
        self._serial = self.cfg.serial
        if self._serial is None and hasattr(device, "serial"):
            self._serial = device.serial
        self._period_ns = 1e9 / self.cfg.fps
        self._stream: _Stream | None = None
        self._info: _Stream | None = None
        self._queue: deque[RGBDFrame] = deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._clock_model = CameraClockModel(self.cfg.clock_window, offset_quantile=self.cfg.clock_offset_quantile)
        self._last_fn: int | None = None
        self._last_host_ns: int | None = None
        self._last_cam_ns: int | None = None
        self._ts_prev: dict[str, int] = {}
        self._after_reconnect = False
        self._fps_times: deque[int] = deque(maxlen=64)
        self._error: BaseException | None = None
        self._stats = {"frames": 0, "read": 0, "drops": 0, "device_drops": 0, "queue_drops": 0,
                       "reconnect_drops": 0, "unpaired": 0, "reconnects": 0, "stalls": 0}
        self._removed = threading.Event()
        self._ctx: Any = None
        self.handled = 0                  # framesets taken from the syncer (paired or not)
        self.received = 0                 # ... of which the arrival time has been taken
        # frame number of the last frameset whose arrival time has been taken (-1: none since
        # the device was opened): the simulated camera in fast mode waits for its frame's number
        # here, which a count cannot tell apart from the frameset before it
        self.stamped_frame = -1
        self._latency_ns = int(round(self.cfg.latency_s * 1e9))
        for name, v in (("fps", self.cfg.fps), ("width", self.cfg.width), ("height", self.cfg.height)):
            if v <= 0:
                raise CameraError(f"CameraConfig.{name} must be > 0, got {v}")

    # ------------------------------------------------------------ Camera interface
    def open(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        deadline = self.clock.now_ns() + int(self.cfg.reconnect_timeout_s * 1e9)
        while True:
            try:
                if self._connect():
                    break
            except CameraError:
                raise
            except RuntimeError as exc:
                log.debug("opening camera: %s", exc)
            if self.clock.now_ns() >= deadline:
                raise CameraError(f"no RealSense device {self._serial or '(any)'} found within "
                                  f"{self.cfg.reconnect_timeout_s} s")
            self.clock.sleep(0.1)
        self._watch_removal()
        self._thread = threading.Thread(target=self._run, name="realsense-reader", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._thread = None
        self._teardown()
        if self._ctx is not None:
            try:
                self._ctx.set_devices_changed_callback(lambda info: None)
            except RuntimeError:
                pass
            self._ctx = None

    def intrinsics(self) -> Intrinsics:
        info = self._info
        if info is None:
            raise CameraError("camera is not open: no intrinsics yet")
        return info.intrinsics

    def depth_scale(self) -> float:
        info = self._info
        if info is None:
            raise CameraError("camera is not open: no depth scale yet")
        return info.depth_scale

    def read(self, timeout_s: float = 1.0) -> RGBDFrame | None:
        wall = max(timeout_s, 0.0) / self.clock.factor
        with self._cond:
            if not self._queue:
                self._cond.wait_for(lambda: bool(self._queue) or self._stop.is_set(), timeout=wall)
            if not self._queue:
                if self._error is not None:
                    raise CameraError(f"camera reader failed: {self._error}") from self._error
                return None
            frame = self._queue.popleft()
            self._stats["read"] += 1
            return frame

    @property
    def stats(self) -> dict:
        with self._cond:
            s = dict(self._stats)
            s["queue_depth"] = len(self._queue)
        s["drops"] = s["device_drops"] + s["queue_drops"] + s["reconnect_drops"]
        s["connected"] = self._stream is not None
        times = list(self._fps_times)
        s["fps"] = (len(times) - 1) * 1e9 / (times[-1] - times[0]) if len(times) > 2 and times[-1] > times[0] else 0.0
        s["clock"] = self._clock_model.as_dict()
        return s

    @property
    def latency_s(self) -> float:
        return self._latency_ns * 1e-9

    def set_latency(self, latency_s: float) -> None:
        """Readout start -> host arrival, minimum: a calibrated constant (calibration.json
        `latency`, or on the simulated rig measured against the fake's truth)."""
        if not 0 <= latency_s < 1.0:
            raise CameraError(f"camera latency must be in [0, 1) s, got {latency_s}")
        self._latency_ns = int(round(latency_s * 1e9))

    @property
    def queue_depth(self) -> int:
        return len(self._queue)

    def clock_model(self) -> CameraClockModel:
        return self._clock_model

    @property
    def extrinsics_depth_to_color_rotation(self) -> tuple[float, ...] | None:
        return None if self._info is None else self._info.extrinsics_rotation

    # ------------------------------------------------------------ connection
    def _connect(self) -> bool:
        if not force_rs_align():
            # numba's kernels loaded (or compiled) before the device is asked for: the first
            # frames must not wait for it, nor a fake D435 see an idle host meanwhile
            align_kernels_warm()
        dev = self._find(self._serial)
        if dev is None:
            return False
        serial = _serial_of(dev)
        if self._serial is not None and serial is not None and serial != self._serial:
            return False
        cfg = self.cfg
        depth_s = _sensor_for(dev, rs.stream.depth)
        color_s = _sensor_for(dev, rs.stream.color)
        dprof = _pick_profile(depth_s, rs.stream.depth, rs.format.z16, cfg.depth_width, cfg.depth_height, cfg.fps)
        cprof = _pick_profile(color_s, rs.stream.color, rs.format.rgb8, cfg.width, cfg.height, cfg.fps)
        if not _try_set(depth_s, rs.option.depth_units, cfg.depth_unit_m):
            log.info("depth unit is fixed on %s; using the device's", serial)
        for s in (depth_s, color_s):
            _try_set(s, rs.option.global_time_enabled, 1.0)
        _try_set(color_s, rs.option.auto_exposure_priority, 0.0)   # keep the colour fps constant
        ext = dprof.get_extrinsics_to(cprof)
        syncer = rs.syncer(16)          # room for a burst while the reader aligns
        depth_s.open(dprof)
        try:
            color_s.open(cprof)
        except BaseException:
            depth_s.close()
            raise
        try:
            depth_s.start(syncer)
            color_s.start(syncer)
        except BaseException:
            for s in (depth_s, color_s):
                _safe(s.stop)
                _safe(s.close)
            raise
        scale = float(depth_s.get_option(rs.option.depth_units)) if depth_s.supports(rs.option.depth_units) \
            else float(depth_s.as_depth_sensor().get_depth_scale())
        cintr, dintr = _intrinsics(cprof), _intrinsics(dprof)
        rot = tuple(float(r) for r in ext.rotation)
        trans = tuple(float(t) for t in ext.translation)
        stream = _Stream(dev, serial, depth_s, color_s, syncer, rs.align(rs.stream.color), cintr,
                         dintr, scale, rot, extrinsics_translation=trans)
        stream.aligner, how = choose_aligner(dintr, cintr, rot, trans, scale)
        self._stream = self._info = stream
        self._removed.clear()
        log.info("camera %s streaming colour %dx%d depth %dx%d at %d fps, depth unit %.6g m; depth aligned "
                 "to colour by %s", serial, cfg.width, cfg.height, cfg.depth_width, cfg.depth_height, cfg.fps,
                 scale, how)
        return True

    def _watch_removal(self) -> None:
        """Real devices: librealsense tells us about an unplug at once (the fake is not listed)."""
        if self._find is not _context_finder:
            return
        try:
            self._ctx = rs.context()

            def changed(info: Any) -> None:
                st = self._stream
                if st is not None and info.was_removed(st.dev):
                    self._removed.set()
            self._ctx.set_devices_changed_callback(changed)
        except RuntimeError as exc:
            log.debug("no device-change notifications: %s", exc)

    def _teardown(self) -> None:
        st, self._stream = self._stream, None
        if st is None:
            return
        for s in (st.color, st.depth):
            _safe(s.stop)
        for s in (st.color, st.depth):
            _safe(s.close)

    # ------------------------------------------------------------ reader thread
    def _run(self) -> None:
        last_ns = self.clock.now_ns()
        try:
            while not self._stop.is_set():
                st = self._stream
                if st is None:
                    try:
                        if self._connect():
                            self.stamped_frame = -1   # a replugged device counts from 0 again
                            self._stats["reconnects"] += 1
                            self._after_reconnect = True
                            last_ns = self.clock.now_ns()
                            continue
                    except (CameraError, RuntimeError) as exc:
                        log.debug("reconnect: %s", exc)
                    self.clock.sleep(0.1)
                    continue
                ok, fs = st.syncer.try_wait_for_frames(100)
                now = self.clock.now_ns()
                if not ok:
                    if self._removed.is_set() or now - last_ns > self.cfg.stall_timeout_s * 1e9:
                        self._stats["stalls"] += 1
                        log.warning("camera %s: no frames for %.2f s; reopening", st.serial, (now - last_ns) / 1e9)
                        self._teardown()
                    continue
                try:
                    self.stamped_frame = int(fs.get_frame_number())
                except RuntimeError:
                    self.stamped_frame = -1
                self.received += 1
                try:
                    if self._handle(st, fs, now):
                        last_ns = now
                finally:
                    self.handled += 1
        except BaseException as exc:
            self._error = exc
            log.exception("camera reader failed")
            with self._cond:
                self._cond.notify_all()

    def _handle(self, st: _Stream, fs: Any, arrival_ns: int) -> bool:
        fs = rs.composite_frame(fs)
        if fs.size() < 2:
            self._stats["unpaired"] += 1
            return False
        if st.aligner is not None and not st.aligned_once:
            d = fs.get_depth_frame()
            if d:
                st.aligned_once = True
                _aligner_for_units(st, float(d.get_units()))
        if st.aligner is None:
            aligned = st.align.process(fs)
            color = aligned.get_color_frame()
            depth = aligned.get_depth_frame()
        else:
            color = fs.get_color_frame()
            depth = fs.get_depth_frame()
        if not color or not depth:
            self._stats["unpaired"] += 1
            return False
        fn = int(color.get_frame_number())
        cam_mid, delay_ns, meta = frame_camera_time(color, self._ts_prev)
        # arrival minus the in-camera mid-exposure -> readout delay: what is left is transfer
        y = arrival_ns - delay_ns
        continuous = True
        if self._after_reconnect:
            # the same clock going on (a stall, a reopen), or a device that restarted (replug)?
            self._after_reconnect = False
            meta["reconnected"] = True
            m = self._clock_model
            continuous = (m.n > 0 and self._last_fn is not None and fn > self._last_fn
                          and self._last_cam_ns is not None and cam_mid > self._last_cam_ns
                          and abs(y - m.to_host(cam_mid)) < 500_000_000)
            if not continuous:
                m.reset()
                self._ts_prev = {}
                cam_mid, delay_ns, meta2 = frame_camera_time(color, self._ts_prev)
                meta.update(meta2)
                y = arrival_ns - delay_ns
        self._clock_model.add(cam_mid, y)
        host_mid = self._clock_model.to_host(cam_mid) - self._latency_ns
        dropped = 0
        if not continuous:
            meta["device_restarted"] = True
            if self._last_host_ns is not None:
                dropped = max(0, int(round((host_mid - self._last_host_ns) / self._period_ns)) - 1)
                self._stats["reconnect_drops"] += dropped
        elif self._last_fn is not None:
            if fn > self._last_fn + 1:
                dropped = fn - self._last_fn - 1
                self._stats["device_drops"] += dropped
            elif fn <= self._last_fn:
                log.warning("camera frame counter went back from %d to %d", self._last_fn, fn)
        self._last_cam_ns = cam_mid
        self._last_fn, self._last_host_ns = fn, host_mid
        meta["arrival_ns"] = int(arrival_ns)
        meta["sync_residual_ns"] = int(arrival_ns - delay_ns - self._clock_model.to_host(cam_mid))
        meta["depth_frame_number"] = int(depth.get_frame_number())
        frame = RGBDFrame(frame_number=fn, timestamp_ns=int(host_mid), camera_time_ns=int(cam_mid),
                          color=_pixels(color, np.uint8), depth=_aligned_depth(st, depth),
                          depth_scale=float(depth.get_units()), dropped_before=dropped, meta=meta)
        self._fps_times.append(int(host_mid))
        with self._cond:
            if len(self._queue) >= self.cfg.queue_size:
                old = self._queue.popleft()
                self._stats["queue_drops"] += 1
                carry = old.dropped_before + 1
                if self._queue:
                    self._queue[0].dropped_before += carry
                else:
                    frame.dropped_before += carry
            self._queue.append(frame)
            self._stats["frames"] += 1
            self._cond.notify()
        return True


def _aligned_depth(st: _Stream, depth: Any) -> np.ndarray:
    """The depth on the colour grid: rs.align's frame (zero-copy), or a new array made by
    DepthAligner from the raw depth frame (its kernel runs without the GIL; a new array per
    frame, as the daemon's queues hold frames)."""
    if st.aligner is None:
        return _pixels(depth, np.uint16)
    return st.aligner.align(np.asanyarray(depth.get_data()))


def _aligner_for_units(st: _Stream, units: float) -> None:
    """The stream's first frame: its depth unit may differ from what the sensor option said;
    rs.align (its x86 build) keeps that first unit for the rest of the stream, so the aligner
    takes it too (or gives way to rs.align if it cannot)."""
    al = st.aligner
    st.aligner = al.for_units(units)
    if st.aligner is al:
        return
    if st.aligner is None:
        log.warning("camera %s: depth unit %r: rs.align aligns depth from here", st.serial, units)
    else:
        log.info("camera %s: depth unit now %.6g m; aligner rebuilt", st.serial, units)


def _pixels(f: Any, dtype: Any) -> np.ndarray:
    """A frame's pixels without a copy: an array over librealsense's buffer that keeps the
    frame alive for as long as anyone holds it (get_data()'s buffer holds the frame).

    `keep()` takes the frame out of its pool's count of frames in flight (librealsense's way
    to hold frames for long: recording, queues), so frames held in the daemon's queues do
    not starve the device or the aligner of buffers; without it, a few dozen frames held
    make align fail. A frame of another pixel type than asked (none on a D435) is copied."""
    f.keep()
    a = np.asanyarray(f.get_data())
    return a if a.dtype == dtype else a.astype(dtype)


def frame_camera_time(f: Any, prev: dict) -> tuple[int, int, dict]:
    """(mid-exposure on the camera clock ns, mid-exposure -> readout ns, metadata) of a frame.

    `prev` carries the last unwrapped us counters between calls ({} to start)."""
    def md(key: Any) -> int | None:
        try:
            return int(f.get_frame_metadata(key)) if f.supports_frame_metadata(key) else None
        except RuntimeError:
            return None
    sensor_us, frame_us, exposure_us = md(META.sensor_timestamp), md(META.frame_timestamp), md(META.actual_exposure)
    domain = f.get_frame_timestamp_domain()
    meta: dict = {"timestamp_ms": float(f.get_timestamp()),
                  "timestamp_domain": getattr(domain, "name", str(domain)),
                  "exposure_us": exposure_us}
    if frame_us is not None:
        frame_us = unwrap(prev.get("frame"), frame_us)
        prev["frame"] = frame_us
        meta["frame_timestamp_us"] = frame_us
    if sensor_us is not None:
        sensor_us = unwrap(prev.get("sensor"), sensor_us)
        prev["sensor"] = sensor_us
        meta["sensor_timestamp_us"] = sensor_us
        delay = (frame_us - sensor_us) * 1000 if frame_us is not None else (exposure_us or 0) * 500
        meta["time_source"] = "sensor_timestamp"
        return sensor_us * 1000, int(delay), meta
    half = (exposure_us or 0) * 500
    if frame_us is not None:
        meta["time_source"] = "frame_timestamp"
        return frame_us * 1000 - half, half, meta
    meta["time_source"] = "frame.get_timestamp"
    return int(round(f.get_timestamp() * 1e6)) - half, half, meta


def _safe(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except RuntimeError as exc:
        log.debug("ignored on teardown: %s", exc)
