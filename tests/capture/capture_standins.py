"""Small stand-ins for the camera and the controller, so the daemon's tests do not depend on the
simulated world: the truth is an analytic motion q(t), known at every instant."""

from __future__ import annotations

import math
import threading
from typing import Callable

import numpy as np

from capture.cameras.base import RGBDFrame
from capture.motors.base import ClockModel, EncoderSample
from capture.rig import Rig, SimHooks
from tdcr import messages as M
from tdcr.camera import Intrinsics
from tdcr.clock import Clock

CPM = 200_000.0


def q_true(t_ns: int, t0_ns: int) -> np.ndarray:
    """Tendon motion: 4 mm sinusoids at 0.7 Hz, antagonistic pairs."""
    s = (t_ns - t0_ns) * 1e-9
    a = 0.004 * math.sin(2 * math.pi * 0.7 * s)
    b = 0.003 * math.cos(2 * math.pi * 0.45 * s)
    return np.array([a, b, -a, -b])


class StubController:
    """Encoder reports on a 2 ms host-time grid, delivered in bursts by its own thread."""

    def __init__(self, clock: Clock, t0_ns: int, period_ns: int = 2_000_000, drift_ppm: float = 40.0,
                 offset_us: int = 1_234_567) -> None:
        self.clock, self.t0, self.period = clock, t0_ns, period_ns
        self.a = 1.0 / (1.0 + drift_ppm * 1e-6)          # host = a * mcu*1000 + b
        self.mcu0 = offset_us
        self.b = t0_ns - self.a * offset_us * 1000.0
        self._cbs: list[Callable[[EncoderSample], None]] = []
        self._run = False
        self._seq = 0
        self.pause_windows: list[tuple[int, int]] = []  # host-time windows without reports
        self.commands: list[np.ndarray] = []
        self.stats = {"reports": 0, "crc_errors": 0}
        self._latest: EncoderSample | None = None

    def open(self) -> None:
        self._run = True
        self._k = max(0, (self.clock.now_ns() - self.t0) // self.period)
        self._th = threading.Thread(target=self._loop, name="stub-controller", daemon=True)
        self._th.start()

    def close(self) -> None:
        self._run = False

    def _loop(self) -> None:
        while self._run:
            now = self.clock.now_ns()
            while self.t0 + self._k * self.period <= now - 300_000:   # 0.3 ms link latency
                t = self.t0 + self._k * self.period
                self._k += 1
                if any(a <= t < b for a, b in self.pause_windows):
                    continue
                mcu = int(round(((t - self.b) / self.a) / 1000.0))
                counts = np.round(q_true(t, self.t0) * CPM).astype(np.int64)
                s = EncoderSample(seq=self._seq, mcu_time_us=mcu, host_ns=self.clock_model().to_host_ns(mcu),
                                  arrival_ns=now, counts=counts, q=counts / CPM)
                self._seq += 1
                self.stats["reports"] += 1
                self._latest = s
                for cb in self._cbs:
                    cb(s)
            self.clock.sleep(0.001)

    def move_to(self, q, max_speed=None) -> int:
        self.commands.append(np.asarray(q, float))
        return len(self.commands)

    def stop(self) -> None:
        pass

    def estop(self) -> None:
        pass

    def subscribe(self, cb) -> None:
        self._cbs.append(cb)

    def clock_model(self) -> ClockModel:
        return ClockModel(a=self.a, b=self.b, residual_ns=1000.0, n_samples=20)

    def latest(self):
        return self._latest


class StubCamera:
    """Frames at `fps` on the clock; mid-exposure times on the host clock; small images."""

    def __init__(self, clock: Clock, t0_ns: int, fps: int = 30, size: tuple[int, int] = (64, 48),
                 latency_s: float = 0.02) -> None:
        self.clock, self.t0, self.fps, self.size, self.latency = clock, t0_ns, fps, size, latency_s
        self.period = int(1e9 / fps)
        self.unplug_windows: list[tuple[int, int]] = []
        self.drop_frames: set[int] = set()          # frame numbers lost (reported on the next one)
        self._n = 0
        self._pending_drop = 0
        self.stats = {"frames": 0}

    def open(self) -> None:
        self._n = max(0, (self.clock.now_ns() - self.t0) // self.period + 1)

    def close(self) -> None:
        pass

    def intrinsics(self) -> Intrinsics:
        w, h = self.size
        return Intrinsics(w, h, 60.0, 60.0, w / 2, h / 2)

    def depth_scale(self) -> float:
        return 1e-4

    def read(self, timeout_s: float = 1.0) -> RGBDFrame | None:
        deadline = self.clock.now_ns() + int(timeout_s * 1e9)
        while True:
            t = self.t0 + self._n * self.period
            due = t + int(self.latency * 1e9)
            if due > deadline:
                self.clock.sleep_until_ns(deadline)
                return None
            self.clock.sleep_until_ns(due)
            n = self._n
            self._n += 1
            if any(a <= t < b for a, b in self.unplug_windows):
                continue                                  # unplugged: nothing, not even a count
            if n in self.drop_frames:
                self._pending_drop += 1
                continue
            w, h = self.size
            color = np.full((h, w, 3), (n * 7) % 255, np.uint8)
            depth = np.full((h, w), 4000 + n % 100, np.uint16)
            dropped, self._pending_drop = self._pending_drop, 0
            self.stats["frames"] += 1
            return RGBDFrame(frame_number=n, timestamp_ns=t, camera_time_ns=t - 5_000_000 + n * 3,
                             color=color, depth=depth, depth_scale=1e-4, dropped_before=dropped)


def stub_rig(clock: Clock) -> Rig:
    t0 = clock.now_ns()
    cam = StubCamera(clock, t0)
    ctrl = StubController(clock, t0)
    rig = Rig(rig_id="stub", kind="fake", clock=clock, camera=cam, controller=ctrl,
              robot={"tendon_offset": 0.006, "length": 0.1}, tendon_radius_m=0.006,
              load_name="free", calibration_source="simulator truth", calibration_id="stub",
              base_T_camera=np.array([[1, 0, 0, 0.01], [0, 0, 1, 0.3], [0, -1, 0, 0.05], [0, 0, 0, 1.0]]))

    def truth(frame: RGBDFrame):
        return M.SimTruth(timestamp=frame.timestamp_ns, frame_number=frame.frame_number,
                          q_motor=list(q_true(frame.timestamp_ns, t0)), load="free")

    rig.sim = SimHooks(truth=truth)
    rig.t0 = t0  # type: ignore[attr-defined]
    return rig


class MotorWorld:
    """The smallest world the real fakes accept: a real MotorBank, the sim camera, and cheap
    images (a fixed frame with a moving bar) whose truth is the bank's motor state."""

    def __init__(self, clock: Clock) -> None:
        from sim.camera import SimCamera
        from sim.motors import MotorBank
        from tdcr.robot import RobotConfig

        self.clock = clock
        self.motors = MotorBank(clock=clock)
        self.camera = SimCamera()
        self.robot = RobotConfig()
        w, h = self.camera.width, self.camera.height
        rng = np.random.default_rng(0)
        self._color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8) // 4 + 60
        yy, xx = np.mgrid[0:h, 0:w]
        self._depth = (4000 + 5 * xx + 3 * yy).astype(np.uint16)
        self.observed = 0

    def observe(self, t_ns: int):
        q = self.motors.position_at(t_ns)
        color = self._color.copy()
        x = int(320 + 20000 * q[0]) % color.shape[1]
        color[:, max(0, x - 3):x + 3] = 255
        self.observed += 1
        return color, self._depth, {"q_motor": q.copy(), "load": "free"}
