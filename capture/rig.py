"""Opening a rig: the real one from rig.yaml, or the simulated one (`fake`).

A Rig bundles what the daemon needs: the clock, a camera and a motor controller (not yet opened),
the robot description, the calibration to embed, and for the simulated rig the per-frame ground
truth. Building a Rig touches no device, so the motion program is validated against the robot
before anything moves; `open()` starts the devices.

rig.yaml (paths relative to the file):

    rig_id: lab-rig-1
    camera: {serial: "123456789012", fps: 30, width: 640, height: 480, depth_unit_m: 0.0001}
    controller: {port: /dev/ttyACM0, baudrate: 1000000}
    calibration: calib/lab-rig-1.json
    robot: robot.json            # or an inline mapping of tdcr.robot.RobotConfig fields
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

from capture.cameras.base import CameraConfig, RGBDFrame
from tdcr.camera import Intrinsics
from capture.motors.base import ControllerConfig
from tdcr import messages as M
from capture.pacing import PacedClock
from tdcr.clock import Clock, HostClock

log = logging.getLogger(__name__)

SIM_TRUTH = "simulator truth"


class RigError(ValueError):
    """A rig description that cannot be used; names the file and the field."""


@dataclass
class Rig:
    rig_id: str
    kind: str                                  # "real" | "fake"
    clock: Clock
    camera: Any                                # capture.cameras.base.Camera
    controller: Any                            # capture.motors.base.MotorController
    robot: dict                                # robot description (RobotConfig.to_dict())
    tendon_radius_m: float
    load_name: str = "none"
    load_detail: str = "{}"                    # JSON: mass, direction, ...
    calibration_json: bytes | None = None
    calibration_id: str = "none"
    calibration_source: str = "none"           # file path | "simulator truth" | "none"
    base_T_camera: np.ndarray | None = None
    calibrated_intrinsics: Intrinsics | None = None
    depth_scale_m: float = float("nan")       # metres per depth unit, read from the camera on open
    calibrated_depth_scale_m: float | None = None
    truth: Callable[[RGBDFrame], Any] | None = None   # frame -> tdcr.SimTruth (fake rig only)
    on_open: list[Callable[[], None]] = field(default_factory=list)
    on_close: list[Callable[[], None]] = field(default_factory=list)
    drain_events: Callable[[], list[tuple[str, str, str]]] | None = None
    # settle(done): run until done() while the devices' clock fits settle before the session
    # (default: wait); the simulated rig measures the camera's latency against the fake's truth
    settle: Callable[[Callable[[], bool]], dict] | None = None
    camera_latency_s: float | None = None      # from calibration.json `latency` (None: none)

    @property
    def robot_json(self) -> bytes:
        return (json.dumps(self.robot, indent=1, sort_keys=True) + "\n").encode()

    def open(self) -> None:
        for fn in self.on_open:
            fn()
        self.camera.open()
        if self.camera_latency_s is not None and hasattr(self.camera, "set_latency"):
            self.camera.set_latency(self.camera_latency_s)        # calibration.json `latency`
        try:
            self.controller.open()
        except BaseException:
            self.camera.close()
            raise
        self.depth_scale_m = float(self.camera.depth_scale())    # what the depth images are in
        cal = self.calibrated_depth_scale_m
        if cal is not None and abs(cal - self.depth_scale_m) > 1e-9:
            log.warning("camera depth unit %g m differs from the calibration's %g m; the recording "
                        "says %g (depth images are in the camera's unit)", self.depth_scale_m, cal,
                        self.depth_scale_m)

    def intrinsics(self) -> Intrinsics:
        """Calibrated intrinsics when there are some, else the camera's factory ones."""
        return self.calibrated_intrinsics or self.camera.intrinsics()

    def close(self) -> None:
        errors = []
        for fn in (self.controller.close, self.camera.close, *reversed(self.on_close)):
            try:
                fn()
            except Exception as exc:  # close everything even if one fails
                errors.append(exc)
                log.warning("closing rig: %s", exc)


def apply_calibration(rig: Rig, cal: Any, source: str) -> None:
    """Embed a calibration.model.Calibration: attachment bytes, id, extrinsics, intrinsics."""
    rig.calibration_json = cal.to_json()
    rig.calibration_id = cal.id
    rig.calibration_source = source
    if cal.extrinsics is not None:
        rig.base_T_camera = cal.extrinsics.matrix()
    if cal.intrinsics is not None:
        rig.calibrated_intrinsics = cal.intrinsics.to_intrinsics()
    rig.calibrated_depth_scale_m = float(cal.depth.depth_scale_m) if cal.depth is not None else None
    lat = getattr(cal, "latency", None)
    if lat is not None:
        rig.camera_latency_s = float(lat.camera_latency_s)
        q = getattr(getattr(rig.camera, "cfg", None), "clock_offset_quantile", None)
        if q is not None and abs(q - lat.offset_quantile) > 1e-9:
            log.warning("calibration latency was measured with the clock line at quantile %g, the camera "
                        "uses %g: frame times are biased by the difference", lat.offset_quantile, q)


def _load_calibration(path: Path) -> Any:
    from calibration.model import load_calibration
    return load_calibration(path)


def _tendon_radius(robot: dict, where: str) -> float:
    r = robot.get("tendon_offset")
    if not isinstance(r, (int, float)) or not r > 0:
        raise RigError(f"{where}: robot description needs a positive 'tendon_offset' (m), got {r!r}")
    return float(r)


# ---------------------------------------------------------------- the real rig

def load_rig_yaml(path: str | Path, cfg: Any, clock: Clock | None = None) -> Rig:
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise RigError(f"{p}: cannot read rig file: {exc}") from exc
    except yaml.YAMLError as exc:
        raise RigError(f"{p}: not valid YAML: {exc}") from exc
    if not isinstance(doc, dict):
        raise RigError(f"{p}: a rig file is a mapping (rig_id, camera, controller, calibration, robot)")
    known = {"rig_id", "camera", "controller", "calibration", "robot"}
    if set(doc) - known:
        raise RigError(f"{p}: unknown field(s) {sorted(set(doc) - known)}; known: {sorted(known)}")
    rig_id = doc.get("rig_id")
    if not isinstance(rig_id, str) or not rig_id:
        raise RigError(f"{p}: 'rig_id' must be a non-empty string")
    cam_doc = doc.get("camera") or {}
    ctrl_doc = doc.get("controller") or {}
    cam_cfg = _dataclass_from(CameraConfig, cam_doc, f"{p}: camera",
                              base=cfg.camera_config())
    ctrl_cfg = _dataclass_from(ControllerConfig, ctrl_doc, f"{p}: controller")
    robot = _robot_from(doc.get("robot"), p)
    clock = clock or HostClock()
    from capture.cameras.realsense import RealSenseCamera
    from capture.motors.serial_controller import SerialController
    cal_path = cfg.calibration or doc.get("calibration")
    cal = None
    if cal_path:
        cal_file = Path(cal_path) if cfg.calibration else (p.parent / cal_path)
        cal = _load_calibration(cal_file)
        if cal.encoders is not None:
            ctrl_cfg = cal.encoders.controller_config(ctrl_cfg)
    rig = Rig(rig_id=rig_id, kind="real", clock=clock, camera=RealSenseCamera(cam_cfg, clock),
              controller=SerialController(ctrl_cfg, clock), robot=robot,
              tendon_radius_m=_tendon_radius(robot, f"{p}: robot"))
    _set_load(rig, cfg.load)
    if cal is not None:
        apply_calibration(rig, cal, str(cal_file))
    else:
        log.warning("%s: no calibration; the recording carries none (calibrate, then label)", p)
    return rig


def _dataclass_from(cls: type, doc: Any, where: str, base: Any = None) -> Any:
    if not isinstance(doc, dict):
        raise RigError(f"{where}: must be a mapping")
    names = {f.name for f in fields(cls)}
    bad = set(doc) - names
    if bad:
        raise RigError(f"{where}: unknown field(s) {sorted(bad)}; known: {sorted(names)}")
    conv = {k: (tuple(v) if isinstance(v, list) else v) for k, v in doc.items()}
    try:
        return replace(base, **conv) if base is not None else cls(**conv)
    except (TypeError, ValueError) as exc:
        raise RigError(f"{where}: {exc}") from exc


def _robot_from(value: Any, rig_path: Path) -> dict:
    from tdcr.robot import RobotConfig
    where = f"{rig_path}: robot"
    if value is None:
        return RobotConfig().to_dict()
    if isinstance(value, str):
        rp = rig_path.parent / value
        try:
            value = yaml.safe_load(rp.read_text())      # JSON is YAML
        except (OSError, yaml.YAMLError) as exc:
            raise RigError(f"{rp}: cannot read robot description: {exc}") from exc
        where = str(rp)
    if not isinstance(value, dict):
        raise RigError(f"{where}: robot description must be a mapping of RobotConfig fields")
    try:
        return RobotConfig.from_dict(value).to_dict()
    except Exception as exc:
        raise RigError(f"{where}: {exc}") from exc


def _set_load(rig: Rig, load: str) -> None:
    rig.load_name = load
    try:
        from sim.loads import as_load
        rig.load_detail = json.dumps(as_load(load).to_dict(), sort_keys=True)
    except Exception:            # a real rig may name a load the simulator has no preset for
        rig.load_detail = json.dumps({"name": load})


# ---------------------------------------------------------------- the simulated rig

def make_fake_rig(cfg: Any, clock: Clock | None = None, world: Any = None) -> Rig:
    """The simulated rig: one SimWorld, the fake D435 and the fake controller on one clock.

    `world`: anything with `motors` (sim.motors.MotorBank), `camera` and `observe(t_ns)` on
    `clock` (default: a sim.world.SimWorld for cfg.load)."""
    from capture.cameras.fake_d435 import FakeD435
    from capture.motors.fake_controller import FakeController, FakeControllerConfig
    from capture.motors.serial_controller import SerialController

    paced = clock is None and cfg.fast
    if clock is None:
        clock = PacedClock(cfg.fast_factor if cfg.fast_factor > 0 else 1.0) if cfg.fast else HostClock()
    # a paced clock stands still while the world is built and its kernels compile (a cold numba
    # cache takes ~20 s: at 8x that would be minutes of simulated time before the first frame)
    building = clock.hold_at(clock.now_ns()) if paced else None
    try:
        made = world is None
        if made:
            from sim.loads import as_load
            from sim.world import SimWorld, WorldConfig
            world = SimWorld(_world_config(WorldConfig, as_load(cfg.load), cfg), clock)
        if made:
            world.snapshot(np.zeros(4))     # compile (or load) the render kernels before any frame
        if paced and not cfg.fast_factor > 0:
            # the clock waits for a late render (and for the daemon), so nothing is gained by
            # running slower than this when rendering is slow: the session just takes longer
            clock.set_factor(DEFAULT_FAST_FACTOR if made else 4.0)
            log.info("simulated rig: --fast runs at up to %gx real time", clock.factor)
        if made and cfg.render_process:
            from sim.render_worker import ProcessWorld
            world = ProcessWorld(world)
    finally:
        if building is not None:
            clock.release(building)
    robot = _robot_of(world)
    cam_cfg = cfg.camera_config()
    fake_cam = FakeD435(world, clock, cam_cfg)
    # fast mode: the emulated firmware packs 16 reports a transfer (32 ms at 500 Hz; each still
    # sampled and stamped at its own time), which wakes the emulator and the driver's reader a
    # sixteenth as often: ~1 CPU-s and ~8 % off a 30 s fast session here against 4 a transfer
    # (5-9 % for 4 against 1). Real time: one report a transfer.
    fake_ctrl = FakeController(world.motors, clock,
                               FakeControllerConfig(report_batch=FAST_REPORT_BATCH) if cfg.fast else None)
    ctrl_cfg = ControllerConfig(port=fake_ctrl.port)
    camera = _camera_of(fake_cam, cam_cfg, clock)
    if hasattr(camera, "handled"):
        # a held clock (fast mode) waits until the driver has taken the frames delivered so far
        fake_cam.downstream_ready = lambda: (fake_cam.stats["sent"] - camera.handled <= 1
                                             and camera.queue_depth <= 4)
        fake_cam.host_taken = lambda: camera.stamped_frame
    rig = Rig(rig_id="sim", kind="fake", clock=clock, camera=camera,
              controller=SerialController(ctrl_cfg, clock), robot=robot,
              tendon_radius_m=_tendon_radius(robot, "simulated robot"))
    _set_load(rig, cfg.load)
    rig.on_open.append(lambda: fake_ctrl.start())
    rig.on_close.append(fake_ctrl.stop)
    rig.on_close.append(fake_cam.stop)    # its producer thread feeds librealsense: stop it before exit
    if hasattr(world, "close"):
        rig.on_close.append(world.close)  # the render process
    rig.truth = lambda frame: truth_message(fake_cam, frame, cfg.load)
    rig.settle = lambda done: settle_fake_camera(rig, fake_cam, done)
    if cfg.calibration:
        apply_calibration(rig, _load_calibration(Path(cfg.calibration)), cfg.calibration)
    else:
        cal = _sim_calibration(world, fake_cam)
        if cal is not None:
            apply_calibration(rig, cal, SIM_TRUTH)
        else:
            rig.calibration_source = SIM_TRUTH
            rig.calibration_id = "sim-truth"
    rig.fake_world = world            # type: ignore[attr-defined]  (tests, benchmarks)
    rig.fake_camera = fake_cam        # type: ignore[attr-defined]
    rig.fake_controller = fake_ctrl   # type: ignore[attr-defined]
    return rig


# --fast without a factor. It used to be chosen from a few timed renders (a core for the
# simulated camera, at most 8x), but the paced clock waits for a late render anyway, and the
# timing was noisy (4.6-8x for the four loads of one demo run): a load that measured 4.64x took
# 11.0-13.2 s where 8x took 10.5-11.7 s (two pairs of fe1 sessions).
DEFAULT_FAST_FACTOR = 8.0
FAST_REPORT_BATCH = 16


def _world_config(WorldConfig: type, load: Any, cfg: Any) -> Any:
    names = {f.name for f in fields(WorldConfig)}
    kw: dict[str, Any] = {}
    if "load" in names:
        kw["load"] = load
    if "seed" in names:
        kw["seed"] = cfg.seed
    return WorldConfig(**kw)


def _robot_of(world: Any) -> dict:
    robot = getattr(getattr(world, "config", None), "robot", None) or getattr(world, "robot", None)
    if robot is None:
        from tdcr.robot import RobotConfig
        robot = RobotConfig()
    return robot.to_dict() if hasattr(robot, "to_dict") else dict(robot)


def _camera_of(fake_cam: Any, cam_cfg: CameraConfig, clock: Clock) -> Any:
    """The Camera the daemon reads: the fake itself if it implements the interface, else the
    RealSense driver over its software device (the same code path as the real camera)."""
    if all(hasattr(fake_cam, m) for m in ("open", "read", "intrinsics", "depth_scale", "close")):
        return fake_cam
    from capture.cameras.realsense import RealSenseCamera
    return RealSenseCamera(cam_cfg, clock, device=fake_cam)


def _sim_calibration(world: Any, fake_cam: Any) -> Any:
    """A Calibration holding the simulated camera's true figures, every section marked
    `sim_truth` (a measured one comes from `tdcr calibrate` on the simulated rig, --calibration)."""
    camera = getattr(world, "camera", None)
    if camera is None or not hasattr(camera, "truth"):
        return None
    from calibration.model import Calibration, DepthCal, ExtrinsicsCal, IntrinsicsCal

    truth = camera.truth(getattr(world, "world_T_base", None))
    intr = fake_cam.intrinsics if hasattr(fake_cam, "intrinsics") else camera.intrinsics()
    return Calibration(
        rig_id="sim", created_ns=0,
        intrinsics=IntrinsicsCal.from_intrinsics(intr, source="sim_truth"),
        depth=DepthCal(depth_scale_m=float(truth["depth_scale_m"]),
                       depth_bias_m=float(truth.get("depth_bias_m", 0.0)), method="sim_truth"),
        extrinsics=ExtrinsicsCal.from_matrix(np.asarray(truth["base_T_camera"], float), method="sim_truth"),
        notes={"source": SIM_TRUTH, "by": "capture.rig (no --calibration given)"})


def truth_message(fake_cam: Any, frame: RGBDFrame, load: str) -> Any:
    """tdcr.SimTruth of one frame, from the fake camera's per-frame truth."""
    truth = fake_cam.truth(frame.frame_number) if hasattr(fake_cam, "truth") else frame.meta.get("truth")
    if truth is None:
        return None
    if hasattr(truth, "to_message"):
        truth = truth.to_message()
    if isinstance(truth, M.SimTruth):
        truth.timestamp = int(frame.timestamp_ns)      # the frame's time on the recording's timeline
        truth.frame_number = int(frame.frame_number)
        return truth
    get = truth.get if isinstance(truth, dict) else (lambda k, d=None: getattr(truth, k, d))
    msg = M.SimTruth(timestamp=int(frame.timestamp_ns), frame_number=int(frame.frame_number),
                     load=str(get("load", load) or load))
    for name, kind, repeated in M.SCHEMAS["SimTruth"]:
        if not repeated:
            continue
        v = get(name)
        if v is None:
            continue
        arr = np.asarray(v).ravel()       # one list: protobuf converts it in C
        getattr(msg, name).extend(arr.astype(bool if kind == "bool" else float).tolist())
    return msg


LATENCY_PROBE_MIN_FRAMES = 8


def settle_fake_camera(rig: Rig, fake_cam: Any, done: Callable[[], bool]) -> dict:
    """Before the session: read the simulated camera until `done()` and, unless the
    calibration carries a camera latency, measure it against the fake's truth.

    The driver maps mid-exposure to the host clock up to one constant, the minimum latency from
    readout to host arrival; on the rig that is a calibration item (`latency` in
    calibration.json). On the simulated rig part of it is the fake's modelled latency and part
    the Python/librealsense delivery path of this host, which only a measurement gives: the
    median of (driver's mid-exposure - true mid-exposure) over the second half of the frames
    seen here, once the driver's clock fit has a few frames. Per-frame times still come from the
    driver's own clock fit; only this constant is taken from the truth."""
    cam, clock = rig.camera, rig.clock
    info: dict = {"camera_latency_source": "nominal"}
    if rig.camera_latency_s is not None and hasattr(cam, "set_latency"):
        cam.set_latency(rig.camera_latency_s)
        info = {"camera_latency_source": "calibration"}
    probe = rig.camera_latency_s is None and hasattr(cam, "set_latency") and hasattr(cam, "clock_model")
    seen: list[tuple[int, int]] = []         # (camera mid-exposure, true host mid-exposure)
    while not done():
        frame = cam.read(timeout_s=0.1)
        if frame is None or not probe:
            continue
        ft = fake_cam.frame_truth(frame.frame_number)
        if ft is not None:
            seen.append((int(frame.camera_time_ns), int(ft.host_mid_ns)))
    if probe and len(seen) >= LATENCY_PROBE_MIN_FRAMES:
        # every frame seen, mapped by the driver's clock line as it stands now (the line the
        # session's first frames get), against its true mid-exposure
        model = cam.clock_model()
        late = seen[len(seen) // 2:]
        bias_ns = float(np.median([model.to_host(c) - cam.latency_s * 1e9 - t for c, t in late]))
        cam.set_latency(cam.latency_s + bias_ns * 1e-9)
        info = {"camera_latency_source": "measured against the simulator's truth",
                "camera_latency_probe_frames": len(late), "camera_latency_bias_s": bias_ns * 1e-9}
        log.info("simulated camera: latency %.3f ms (driver path %+.0f us, %d frames)",
                 cam.latency_s * 1e3, bias_ns / 1e3, len(late))
    if hasattr(cam, "latency_s"):
        info["camera_latency_s"] = float(cam.latency_s)
    return info


def make_rig(cfg: Any, clock: Clock | None = None) -> Rig:
    if cfg.rig == "fake":
        return make_fake_rig(cfg, clock)
    if cfg.fast:
        raise RigError("--fast runs the simulated rig faster than real time; a real rig cannot (use --rig fake)")
    return load_rig_yaml(cfg.rig, cfg, clock)
