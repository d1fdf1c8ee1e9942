"""Opening a rig: the real one from rig.yaml, or the simulated one (`fake`, capture.sim_rig).

A Rig bundles what the daemon needs: the clock, a camera and a motor controller (not yet opened),
the robot description, the calibration to embed, and for the simulated rig its extras (`Rig.sim`:
the per-frame ground truth, the settle step, the fakes). Building a Rig touches no device, so
the motion program is validated against the robot before anything moves; `open()` starts the
devices. This module never imports the simulator; capture.sim_rig is the one place that wires
the simulated world to the fake devices.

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

from capture.cameras.base import Camera, CameraConfig, RGBDFrame
from capture.motors.base import ControllerConfig, MotorController
from tdcr.calibration_file import Calibration, load_calibration
from tdcr.camera import Intrinsics
from tdcr.clock import Clock, HostClock
from tdcr.loads import as_load
from tdcr.robot import RobotConfig

log = logging.getLogger(__name__)


class RigError(ValueError):
    """A rig description that cannot be used; names the file and the field."""


@dataclass
class SimHooks:
    """What only the simulated rig has; a real rig has none (`Rig.sim is None`)."""

    truth: Callable[[RGBDFrame], Any]          # frame -> tdcr.SimTruth for /sim/truth (or None)
    # settle(done): run until done() while the devices' clock fits settle before the session;
    # the simulated rig measures the camera's latency against the fake's truth meanwhile
    settle: Callable[[Callable[[], bool]], dict] | None = None
    world: Any = None                          # the simulated world (tests, benchmarks)
    camera: Any = None                         # the fake camera device (fault injection)
    controller: Any = None                     # the fake controller (fault injection)


@dataclass
class Rig:
    rig_id: str
    kind: str                                  # "real" | "fake"
    clock: Clock
    camera: Camera
    controller: MotorController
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
    on_open: list[Callable[[], None]] = field(default_factory=list)
    on_close: list[Callable[[], None]] = field(default_factory=list)
    camera_latency_s: float | None = None      # from calibration.json `latency` (None: none)
    sim: SimHooks | None = None                # the simulated rig's extras

    @property
    def truth(self) -> Callable[[RGBDFrame], Any] | None:
        """frame -> tdcr.SimTruth on the simulated rig; None on a real one."""
        return self.sim.truth if self.sim is not None else None

    @property
    def settle(self) -> Callable[[Callable[[], bool]], dict] | None:
        """The simulated rig's settle step; None: the daemon just waits."""
        return self.sim.settle if self.sim is not None else None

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


def apply_calibration(rig: Rig, cal: Calibration, source: str) -> None:
    """Embed a calibration: attachment bytes, id, extrinsics, intrinsics, depth unit, latency."""
    rig.calibration_json = cal.to_json()
    rig.calibration_id = cal.id
    rig.calibration_source = source
    if cal.extrinsics is not None:
        rig.base_T_camera = cal.extrinsics.matrix()
    if cal.intrinsics is not None:
        rig.calibrated_intrinsics = cal.intrinsics.to_intrinsics()
    rig.calibrated_depth_scale_m = float(cal.depth.depth_scale_m) if cal.depth is not None else None
    lat = cal.latency
    if lat is not None:
        rig.camera_latency_s = float(lat.camera_latency_s)
        q = getattr(getattr(rig.camera, "cfg", None), "clock_offset_quantile", None)
        if q is not None and abs(q - lat.offset_quantile) > 1e-9:
            log.warning("calibration latency was measured with the clock line at quantile %g, the camera "
                        "uses %g: frame times are biased by the difference", lat.offset_quantile, q)


def tendon_radius(robot: dict, where: str) -> float:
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
        cal = load_calibration(cal_file)
        if cal.encoders is not None:
            ctrl_cfg = cal.encoders.controller_config(ctrl_cfg)
    rig = Rig(rig_id=rig_id, kind="real", clock=clock, camera=RealSenseCamera(cam_cfg, clock),
              controller=SerialController(ctrl_cfg, clock), robot=robot,
              tendon_radius_m=tendon_radius(robot, f"{p}: robot"))
    set_load(rig, cfg.load)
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
    numeric = {f.name for f in fields(cls) if isinstance(f.default, (int, float)) and not isinstance(f.default, bool)}
    for k, v in conv.items():
        if k in numeric and isinstance(v, str):
            try:
                x = float(v)
            except ValueError:
                raise RigError(f"{where}: {k} must be a number, got {v!r}") from None
            raise RigError(f"{where}: {k} must be a number, got the text {v!r} (YAML reads {v} as text: "
                           f"write it with a '.' and a signed exponent, e.g. {x:.1e})")
    try:
        return replace(base, **conv) if base is not None else cls(**conv)
    except (TypeError, ValueError) as exc:
        raise RigError(f"{where}: {exc}") from exc


def _robot_from(value: Any, rig_path: Path) -> dict:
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


def set_load(rig: Rig, load: str) -> None:
    """The load's name and its description (the preset's figures when it names one)."""
    rig.load_name = load
    try:
        rig.load_detail = json.dumps(as_load(load).to_dict(), sort_keys=True)
    except Exception:            # a real rig may name a load the simulator has no preset for
        rig.load_detail = json.dumps({"name": load})


def make_rig(cfg: Any, clock: Clock | None = None) -> Rig:
    if cfg.rig == "fake":
        from capture.sim_rig import make_fake_rig      # the simulator is loaded for the fake rig only
        return make_fake_rig(cfg, clock)
    if cfg.fast:
        raise RigError("--fast runs the simulated rig faster than real time; a real rig cannot (use --rig fake)")
    return load_rig_yaml(cfg.rig, cfg, clock)
