"""The reference firmware built for the PC and run as a process (firmware/host/sil.cpp).

`build()` compiles firmware/tdcr_controller/tdcr_controller.ino against the host shim and the
codec check firmware/host_test.cpp into build/firmware/ (git-ignored); `FirmwareSIL` starts the
firmware behind a pty path the host driver opens as /dev/ttyACM0 and works the hardware around
it (e-stop input, a jammed motor, a late main loop, unplug, reset) through the shim's control
channel on stdin/stdout.
"""

from __future__ import annotations

import os
import select
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from capture.motors.base import ClockModel
from tdcr.clock import HostClock

ROOT = Path(__file__).resolve().parents[2]
BUILD_DIR = ROOT / "build" / "firmware"
BUILD_SCRIPT = ROOT / "firmware" / "host" / "build.sh"
# where the tests start the firmware's clock: its 32-bit micros() wraps 2.5 s after boot, so a
# test running past that crosses the sketch's 64-bit clock extension
MICROS_START = 2**32 - 2_500_000


def compiler() -> str | None:
    """The C++ compiler the build uses ($CXX, else g++), None when there is none."""
    return shutil.which(os.environ.get("CXX", "g++"))


def build(out: Path = BUILD_DIR) -> Path:
    """Compile the firmware and the codec check into `out`; raises with the compiler's output."""
    res = subprocess.run(["sh", str(BUILD_SCRIPT), str(out)], capture_output=True, text=True, timeout=300)
    if res.returncode != 0:
        raise RuntimeError(f"{BUILD_SCRIPT} failed ({res.returncode}):\n{res.stdout}{res.stderr}")
    return out


class FirmwareSIL:
    """The firmware process; `.start()` returns the port path. The motor model runs at
    no_load_cps counts/s at full duty with a tau_s speed response (firmware/host/sil.cpp)."""

    def __init__(self, build_dir: Path, micros_start: int = 0, no_load_cps: float = 20000.0,
                 tau_s: float = 0.02) -> None:
        self.exe = Path(build_dir) / "tdcr_sil"
        self.micros_start = int(micros_start)
        self.args = ["--no-load-cps", str(no_load_cps), "--tau-s", str(tau_s)]
        self._dir = tempfile.mkdtemp(prefix="tdcr-sil-")
        self.port = os.path.join(self._dir, "ttyACM0")
        self._proc: subprocess.Popen | None = None
        self._buf = b""
        self._lock = threading.Lock()            # one command at a time on the channel
        self._boot: tuple[int, int] = (0, 0)     # (CLOCK_MONOTONIC ns, micros at that instant)

    # --- lifecycle -------------------------------------------------------------------------
    def start(self) -> str:
        self._proc = subprocess.Popen([str(self.exe), "--port", self.port,
                                       "--micros-start", str(self.micros_start), *self.args],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self._read_boot()
        return self.port

    def stop(self) -> None:
        if self._proc is not None:
            try:
                self._proc.stdin.write(b"quit\n")
                self._proc.stdin.flush()
                self._proc.wait(timeout=5.0)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()
            self._proc = None
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "FirmwareSIL":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- control channel -------------------------------------------------------------------
    def _line(self, timeout_s: float = 5.0) -> str:
        deadline = time.monotonic() + timeout_s
        fd = self._proc.stdout.fileno()
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise RuntimeError(f"firmware process: no answer within {timeout_s} s")
            chunk = os.read(fd, 4096)
            if not chunk:
                raise RuntimeError(f"firmware process ended (exit {self._proc.wait()})")
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode()

    def _read_boot(self) -> None:
        boot = self._line().split()
        port = self._line().split()
        assert boot[0] == "boot" and port == ["port", self.port], (boot, port)
        self._boot = (int(boot[1]), int(boot[2]))

    def command(self, line: str) -> list[str]:
        """Send one control command; the lines it answered, up to its "ok WORD"."""
        with self._lock:
            self._proc.stdin.write(line.encode() + b"\n")
            self._proc.stdin.flush()
            word, out = line.split()[0], []
            while True:
                got = self._line()
                if got.startswith("error"):
                    raise RuntimeError(got)
                if got == f"ok {word}":
                    if word == "reboot":
                        self._read_boot()
                    return out
                out.append(got)

    def press_estop(self) -> None:
        self.command("estop 1")

    def release_estop(self) -> None:
        self.command("estop 0")

    def jam(self, motor: int, on: bool = True) -> None:
        self.command(f"jam {motor} {int(on)}")

    def stall_loop(self, seconds: float) -> None:
        """The main loop stops for `seconds` (returns when it runs again); the interrupt goes on."""
        self.command(f"stall {seconds}")

    def unplug(self) -> None:
        self.command("unplug")

    def replug(self) -> None:
        self.command("replug")

    def reboot(self) -> None:
        self.command("reboot")

    def positions_counts(self) -> np.ndarray:
        """The motor model's shaft positions in encoder counts (the truth, not a report)."""
        (line,) = self.command("pos")
        return np.array([float(v) for v in line.split()[1:]])

    def true_clock_model(self) -> ClockModel:
        """host_ns = a * mcu_ns + b of the firmware's clock on a HostClock: micros() is
        CLOCK_MONOTONIC since boot plus micros_start, HostClock is CLOCK_MONOTONIC plus its anchor."""
        clock = HostClock()
        offset = clock.now_ns() - time.monotonic_ns()     # HostClock runs on CLOCK_MONOTONIC
        mono0, us0 = self._boot
        b = mono0 + offset - us0 * 1000.0
        return ClockModel(a=1.0, b=b, residual_ns=0.0, n_samples=0)
