"""Both controllers behind a pty: the Python emulator and the reference firmware run on the PC.

Tests that talk to the controller only through the port take `make_controller` and run against
each (`controller_kind` is "emulator" or "firmware"); a `Controller` gives them the hardware
around it (truth positions, e-stop input, a fault, unplug, reset) in one vocabulary.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest

from fixtures import firmware_sil
from capture.motors.base import ClockModel, ControllerConfig
from capture.motors.fake_controller import FakeController, FakeControllerConfig
from capture.motors.serial_controller import SerialController
from sim.motors import MotorBank, MotorConfig
from tdcr.clock import HostClock

CPM = 200_000.0          # counts per metre of both (the driver's default)
MICROS_START = firmware_sil.MICROS_START


@pytest.fixture(scope="session")
def firmware_build():
    """build/firmware/ with the firmware and the codec check, compiled once per session."""
    if firmware_sil.compiler() is None:
        pytest.skip("no C++ compiler (g++ or $CXX): the firmware is not built, its tests are skipped")
    return firmware_sil.build()


@dataclass
class Controller:
    """One controller behind a pty and the hardware a test touches around it."""

    kind: str
    port: str
    positions_m: Callable[[], np.ndarray]     # the motors' true positions (not a report)
    pos_tol_m: float                           # how close a settled motor holds its target
    watchdog_s: float
    press_estop: Callable[[], None]
    release_estop: Callable[[], None]
    true_clock_model: Callable[[], ClockModel]
    unplug: Callable[[float], None]            # away for that many seconds (returns at once)
    reboot: Callable[[], None]
    fake: FakeController | None = None
    sil: firmware_sil.FirmwareSIL | None = None

    def inject_fault(self, motor: int, drv: SerialController) -> str:
        """Make motor `motor` fault; returns the EVENT code it reports. The emulator latches an
        overcurrent; on the firmware the motor's shaft jams while it is told to move, and the
        sketch's following-error check trips."""
        if self.fake is not None:
            self.fake.inject_fault(motor, "OVERCURRENT", 2500)
            return "OVERCURRENT"
        self.sil.jam(motor, True)
        q = np.array(drv.latest().q)
        q[motor] += 0.005
        drv.move_to(q)
        return "FOLLOWING_ERROR"

    def end_fault(self, motor: int) -> None:
        if self.sil is not None:
            self.sil.jam(motor, False)


def _emulator(clock, fake_cfg) -> tuple[Controller, Callable[[], None]]:
    bank = MotorBank(MotorConfig(), clock)
    fake = FakeController(bank, clock, fake_cfg or FakeControllerConfig())
    port = fake.start()
    ctl = Controller("emulator", port, lambda: bank.position_at(clock.now_ns()), 1e-9,
                     fake.cfg.watchdog_s, fake.press_estop, lambda: None, fake.true_clock_model,
                     fake.unplug, fake.reboot, fake=fake)
    return ctl, fake.stop


def _firmware(build_dir) -> tuple[Controller, Callable[[], None]]:
    sil = firmware_sil.FirmwareSIL(build_dir, micros_start=MICROS_START)
    port = sil.start()

    def unplug(duration_s: float) -> None:
        sil.unplug()
        threading.Timer(duration_s, sil.replug).start()

    ctl = Controller("firmware", port, lambda: sil.positions_counts() / CPM, 3.0 / CPM, 1.0,
                     sil.press_estop, sil.release_estop, sil.true_clock_model, unplug, sil.reboot,
                     sil=sil)
    return ctl, sil.stop


@pytest.fixture(params=["emulator", "firmware"])
def controller_kind(request):
    if request.param == "firmware":
        request.getfixturevalue("firmware_build")
    return request.param


@pytest.fixture
def make_controller(controller_kind, request):
    """make(fake_cfg=None, open=True, **ControllerConfig fields) -> (clock, Controller, driver).
    fake_cfg configures the emulator only; the firmware has its compiled-in settings."""
    opened = []

    def make(fake_cfg: FakeControllerConfig | None = None, open: bool = True, **ctl):
        clock = HostClock()
        if controller_kind == "emulator":
            c, stop = _emulator(clock, fake_cfg)
        else:
            c, stop = _firmware(request.getfixturevalue("firmware_build"))
        drv = SerialController(ControllerConfig(port=c.port, **ctl), clock)
        opened.append((drv, stop))
        if open:
            drv.open()
        return clock, c, drv

    yield make
    for drv, stop in opened:
        drv.close()
        stop()
