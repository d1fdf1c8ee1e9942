"""Motor-controller interface: what the capture daemon needs from the four tendon motors.

Implementation: `serial_controller.SerialController` (pyserial; opens /dev/ttyACM0, a pty or any
pyserial URL). The fake controller is a firmware emulator behind a pty, so tests run this same
driver. Protocol: docs/serial-protocol.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from tdcr.clock import ClockModel


@dataclass(frozen=True)
class EncoderSample:
    seq: int                # report sequence number (wraps per protocol; unwrapped here)
    mcu_time_us: int        # controller clock
    host_ns: int            # mapped onto the host clock by the fitted clock model
    arrival_ns: int         # host time the frame was parsed
    counts: np.ndarray      # int [4]
    q: np.ndarray           # float [4], tendon displacement in metres (zeroed, signed)
    current: np.ndarray | None = None
    status: int = 0


@dataclass(frozen=True)
class ControllerConfig:
    port: str = "/dev/ttyACM0"          # device path, pty path or pyserial URL
    baudrate: int = 1_000_000
    counts_per_m: tuple[float, ...] = (200_000.0,) * 4
    zero_counts: tuple[int, ...] = (0, 0, 0, 0)
    sign: tuple[int, ...] = (1, 1, 1, 1)
    report_hz: float = 500.0
    reconnect_timeout_s: float = 10.0
    # added with the serial driver (docs/serial-protocol.md)
    ping_hz: float = 10.0               # clock-sync pings while streaming (also the keep-alive)
    initial_pings: int = 24             # burst at connect, before streaming starts
    handshake_timeout_s: float = 1.0    # host-clock seconds per handshake step
    ring_size: int = 8192               # recent EncoderSamples kept (and drain queue bound)
    read_timeout_s: float = 0.02        # real seconds the reader blocks per read
    silence_timeout_s: float = 1.0      # no encoder report this long while streaming: reconnect (0 = off)


class MotorController(Protocol):
    def open(self) -> None: ...
    def close(self) -> None: ...
    def move_to(self, q: np.ndarray, max_speed: float | None = None) -> int:
        """Send a position target [4] in metres; returns the command seq (acked asynchronously)."""
    def stop(self) -> int | None: ...     # the command seq where the controller acknowledges
    def estop(self) -> int | None: ...
    def subscribe(self, callback: Callable[[EncoderSample], None]) -> None:
        """Called from the reader thread for every encoder report; must not block."""
    def clock_model(self) -> ClockModel: ...
    def latest(self) -> EncoderSample | None: ...
    @property
    def stats(self) -> dict: ...      # reports, crc_errors, gaps, reconnects, ...


class MotorPlant(Protocol):
    """The motors a fake controller drives: the simulated world's motor bank (sim.motors.MotorBank)
    seen from the devices layer, which never imports the simulator. `sample_at(ts_ns) -> (q [N, 4],
    moving [N])` is optional: a plant with it is sampled in one call per report burst."""

    def command(self, target: np.ndarray, max_speed: float | None = None, at_ns: int | None = None) -> None: ...
    def stop(self) -> None: ...         # decelerate to rest
    def halt(self) -> None: ...         # hold where the motors are now (estop, watchdog)
    def moving(self) -> bool: ...
    def position_at(self, t_ns: int) -> np.ndarray: ...   # tendon displacement [4], metres
