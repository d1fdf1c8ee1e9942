"""The simulated rig: the one place that wires the simulated world to the fake devices.

One SimWorld (sim.world), the fake D435 streaming its renders through the real RealSense driver
and the fake controller driving its motor bank behind a pty, read by the real serial driver, all
on one clock. The devices see the world only through their interfaces (capture.cameras.base.Scene,
capture.motors.base.MotorPlant); what only the simulated rig has travels in `Rig.sim`.
"""

from __future__ import annotations

import json
import logging
from dataclasses import fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from capture.cameras.base import RGBDFrame
from capture.cameras.fake_d435 import FakeD435
from capture.cameras.realsense import RealSenseCamera
from capture.motors.base import ControllerConfig
from capture.motors.fake_controller import FakeController, FakeControllerConfig
from capture.motors.serial_controller import SerialController
from capture.pacing import PacedClock
from capture.rig import Rig, SimHooks, apply_calibration, set_load, tendon_radius
from tdcr import messages as M
from tdcr.calibration_file import (
    Calibration, DepthCal, ExtrinsicsCal, IntrinsicsCal, load_calibration,
)
from tdcr.clock import Clock, HostClock
from tdcr.robot import RobotConfig

log = logging.getLogger(__name__)

SIM_TRUTH = "simulator truth"


def make_fake_rig(cfg: Any, clock: Clock | None = None, world: Any = None) -> Rig:
    """The simulated rig: one SimWorld, the fake D435 and the fake controller on one clock.

    `world`: a Scene with `motors` (a MotorPlant) on `clock` (default: a sim.world.SimWorld for
    cfg.load)."""
    paced = clock is None and cfg.fast
    if clock is None:
        clock = PacedClock(cfg.fast_factor if cfg.fast_factor > 0 else 1.0) if cfg.fast else HostClock()
    # a paced clock stands still while the world is built and its kernels compile (a cold numba
    # cache takes ~20 s: at 8x that would be minutes of simulated time before the first frame)
    building = clock.hold_at(clock.now_ns()) if paced else None
    try:
        made = world is None
        if made:
            from sim.world import SimWorld, WorldConfig
            from tdcr.loads import as_load
            world = SimWorld(_world_config(WorldConfig, as_load(cfg.load), cfg), clock)
        if made:
            world.snapshot(np.zeros(4))     # compile (or load) the render kernels before any frame
        # the embedded truth calibration's marker colours, rendered while the clock still stands
        markers = None if cfg.calibration else _marker_colours(world)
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
    try:
        return _wire(cfg, clock, world, robot, cam_cfg, markers, fake_cam, fake_ctrl)
    except BaseException:
        # nothing opened yet: the fake controller's pty folder and the camera's thread go
        fake_ctrl.stop()
        fake_cam.stop()
        if made and hasattr(world, "close"):
            world.close()              # a world of our own (a render process)
        raise


def _wire(cfg: Any, clock: Clock, world: Any, robot: dict, cam_cfg: Any, markers: Any,
          fake_cam: FakeD435, fake_ctrl: FakeController) -> Rig:
    """The devices' drivers over the fakes, the rig around them, its calibration."""
    ctrl_cfg = ControllerConfig(port=fake_ctrl.port)
    # the RealSense driver over the fake's software device: the real camera's code path
    camera = RealSenseCamera(cam_cfg, clock, device=fake_cam)
    # a held clock (fast mode) waits until the driver has taken the frames delivered so far
    fake_cam.downstream_ready = lambda: (fake_cam.stats["sent"] - camera.handled <= 1
                                         and camera.queue_depth <= 4)
    fake_cam.host_taken = lambda: camera.stamped_frame
    rig = Rig(rig_id="sim", kind="fake", clock=clock, camera=camera,
              controller=SerialController(ctrl_cfg, clock), robot=robot,
              tendon_radius_m=tendon_radius(robot, "simulated robot"))
    set_load(rig, cfg.load)
    rig.on_open.append(lambda: fake_ctrl.start())
    rig.on_close.append(fake_ctrl.stop)
    rig.on_close.append(fake_cam.stop)    # its producer thread feeds librealsense: stop it before exit
    if hasattr(world, "close"):
        rig.on_close.append(world.close)  # the render process
    rig.sim = SimHooks(truth=lambda frame: truth_message(fake_cam, frame, cfg.load),
                       settle=lambda done: settle_fake_camera(rig, fake_cam, done),
                       world=world, camera=fake_cam, controller=fake_ctrl)
    if cfg.calibration:
        apply_calibration(rig, load_calibration(Path(cfg.calibration)), cfg.calibration)
    else:
        cal = _sim_calibration(world, fake_cam, markers)
        if cal is not None:
            apply_calibration(rig, cal, SIM_TRUTH)
        else:
            rig.calibration_source = SIM_TRUTH
            rig.calibration_id = "sim-truth"
    return rig


# --fast without a factor: a fixed one, since the paced clock waits for a late render anyway
# (a factor timed from a few renders was noisy and no faster)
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
        robot = RobotConfig()
    return robot.to_dict() if hasattr(robot, "to_dict") else dict(robot)


def _sim_calibration(world: Any, fake_cam: FakeD435, markers: Any = None) -> Calibration | None:
    """A Calibration holding the simulated camera's true figures, every section marked
    `sim_truth` (a measured one comes from `tdcr calibrate` on the simulated rig, --calibration)."""
    camera = getattr(world, "camera", None)
    if camera is None or not hasattr(camera, "truth"):
        return None
    truth = camera.truth(getattr(world, "world_T_base", None))
    intr = fake_cam.intrinsics
    return Calibration(
        rig_id="sim", created_ns=0,
        intrinsics=IntrinsicsCal.from_intrinsics(intr, source="sim_truth"),
        depth=DepthCal(depth_scale_m=float(truth["depth_scale_m"]),
                       depth_bias_m=float(truth.get("depth_bias_m", 0.0)), method="sim_truth"),
        extrinsics=ExtrinsicsCal.from_matrix(np.asarray(truth["base_T_camera"], float), method="sim_truth"),
        markers=markers,
        notes={"source": SIM_TRUTH, "by": "capture.sim_rig (no --calibration given)",
               "markers": "fitted on the renderer's marker pixels"})


def _marker_colours(world: Any) -> Any:
    """The simulator's marker colour model (sim.marker_colours), for a SimWorld; None for a stand-in."""
    config = getattr(world, "config", None)
    if not hasattr(config, "scene") or not hasattr(config, "robot"):
        return None
    from sim.marker_colours import marker_colour_model
    return marker_colour_model(config)


def truth_message(fake_cam: FakeD435, frame: RGBDFrame, load: str) -> Any:
    """tdcr.SimTruth of one frame, from the fake camera's per-frame truth."""
    truth = fake_cam.truth(frame.frame_number)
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


def settle_fake_camera(rig: Rig, fake_cam: FakeD435, done: Callable[[], bool]) -> dict:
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
