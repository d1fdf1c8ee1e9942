"""Encoders and MCU clock of the simulated rig, through the real serial driver.

The fake controller (a firmware emulator behind a pty) drives the simulated motors; the host
driver (`capture.motors.serial_controller.SerialController`) opens it as it opens /dev/ttyACM0.
As in the lab, each tendon is pulled to a few positions while the encoder counts are read and
the displacement is measured independently: on the rig with a dial gauge on the tendon, here
from the simulated motors' true position at each report's time (the encoders' own scale,
zero and sign are what is being found, so the driver's nominal ones are only used to command
moves). The clock model is the one the driver fitted from its ping/pongs during the session.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.clock import from_controller
from calibration.encoders import fit_encoders
from tdcr.calibration_file import CalibrationError, ClockCal, EncoderCal
from tdcr.robot import RobotConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ControllerCalibrationConfig:
    stroke_m: float = 0.004            # pulled to +-stroke and +-stroke/2 per tendon
    settle_s: float = 0.15             # wait after the motors stop before reading
    read_s: float = 0.1                # reports averaged per position
    move_timeout_s: float = 3.0
    clock_s: float = 1.0               # extra pinging before the clock model is taken


class _Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list = []

    def __call__(self, s) -> None:
        with self.lock:
            self.samples.append(s)

    def since(self, t_ns: int) -> list:
        with self.lock:
            return [s for s in self.samples if s.host_ns >= t_ns]


def check_stroke(config: ControllerCalibrationConfig, robot: Any = None) -> None:
    """The tendon moves of the procedure stay inside the robot's hard limit, refused before any."""
    limit = float(getattr(robot, "max_tendon_q", RobotConfig().max_tendon_q))
    s = config.stroke_m
    if not (isinstance(s, (int, float)) and math.isfinite(s) and 0 < s <= limit):
        raise CalibrationError(f"controller calibration: stroke_m must be in (0, {limit:g}] m (the robot's "
                               f"hard limit, robot.max_tendon_q), got {s!r}")


def calibrate_controller(motors, controller, clock,
                         config: ControllerCalibrationConfig = ControllerCalibrationConfig(),
                         robot: RobotConfig | None = None) -> tuple[EncoderCal, ClockCal, dict]:
    """motors: the sim MotorBank (truth); controller: an opened SerialController on its fake;
    robot: the robot description whose hard limits the strokes must respect (default: the
    default robot's)."""
    check_stroke(config, robot)
    col = _Collector()
    controller.subscribe(col)
    targets = [0.0, config.stroke_m, config.stroke_m / 2, -config.stroke_m / 2, -config.stroke_m]
    counts, truth = [], []

    def settle_and_read(q_cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        controller.move_to(q_cmd)
        t_end = clock.now_ns() + int(config.move_timeout_s * 1e9)
        last = None
        while clock.now_ns() < t_end:             # until the counts stop changing
            clock.sleep(config.settle_s)
            s = controller.latest()
            if s is not None and last is not None and np.array_equal(np.round(s.counts / 2), np.round(last / 2)):
                break
            last = None if s is None else np.asarray(s.counts)
        t0 = clock.now_ns()
        clock.sleep(config.read_s)
        got = col.since(t0)
        if len(got) < 3:
            raise CalibrationError("controller: fewer than 3 encoder reports while reading a position")
        c = np.mean([g.counts for g in got], axis=0)
        q = np.mean([motors.position_at(int(g.host_ns)) for g in got], axis=0)
        return c, q

    for i in range(4):
        for t in targets:
            q_cmd = np.zeros(4)
            q_cmd[i] = t
            c, q = settle_and_read(q_cmd)
            counts.append(c)
            truth.append(q)
    settle_and_read(np.zeros(4))
    clock.sleep(config.clock_s)
    # the zero is where the measured displacement is zero (the straight robot), i.e. the fit's
    # intercept: commanding "0" through the driver's nominal figures need not be straight
    enc, figs = fit_encoders(np.array(counts), np.array(truth))
    clk = from_controller(controller)
    figs["encoder_positions"] = len(counts)
    return enc, clk, figs


def calibrate_simulated_controller(world, host_clock=None, fake_config=None,
                                   config: ControllerCalibrationConfig = ControllerCalibrationConfig()
                                   ) -> tuple[EncoderCal, ClockCal, dict]:
    """Start the fake controller on `world.motors`, open the real driver on its pty, calibrate.
    Returns the sections, the figures and (in figures) the fake's truth for comparison."""
    from capture.motors.base import ControllerConfig
    from capture.motors.fake_controller import FakeController
    from capture.motors.serial_controller import SerialController
    from tdcr.clock import HostClock

    robot = getattr(getattr(world, "config", None), "robot", None)
    check_stroke(config, robot)                    # before the fake controller (its pty) exists
    clock = host_clock or HostClock()
    fake = FakeController(world.motors, clock, fake_config)
    port = fake.start()
    ctrl = SerialController(ControllerConfig(port=port), clock)
    try:
        ctrl.open()
        enc, clk, figs = calibrate_controller(world.motors, ctrl, clock, config, robot)
        truth = fake.true_clock_model()
    finally:
        ctrl.close()
        fake.stop()
    figs["clock_drift_ppm"] = clk.drift_ppm
    return enc, clk, {**figs, "_true_clock": (truth.a, truth.b)}
