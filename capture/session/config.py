"""A session's settings and its summary."""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field
from pathlib import Path

from capture import writer as W
from capture.cameras.base import CameraConfig


MIN_FAST_FACTOR, MAX_FAST_FACTOR = 1.0, 1000.0   # --fast: x real time


class CaptureError(RuntimeError):
    """A session could not start or had to stop on an error; the message says why."""


@dataclass
class SessionConfig:
    rig: str = "fake"                       # "fake" or a rig.yaml path
    program: str = "programs/cycles.yaml"
    load: str = "free"                      # free | fe1 | fe2 | fe3 (tdcr.loads presets)
    out_dir: str = "recordings"
    duration_s: float | None = None         # None: the program's duration + tail_s
    tail_s: float = 0.5                     # recorded after the program ends (robot at rest)
    operator: str = ""
    note: str = ""
    fast: bool = False                      # simulated rig only: run on a capture.pacing.PacedClock
    fast_factor: float = 0.0                # x real time; 0: capture.sim_rig.DEFAULT_FAST_FACTOR (8)
    render_process: bool = False            # simulated rig: its camera renders in a child process
    calibration: str | None = None          # calibration.json (else the rig's / sim truth)
    color_format: str = "jpeg"
    compression: str = "zstd"               # MCAP chunks: zstd (smaller) | lz4 (less CPU) | none
    zstd_level: int = 1                     # 1: half the CPU of 3 for ~12 % bigger files
    jpeg_quality: int = 90
    fps: int = 30
    width: int = 640
    height: int = 480
    session_name: str | None = None         # default: <UTC time>_<load>_<program>
    min_free_mb: float = 1024.0             # stop (cleanly) below this much free disk
    device_timeout_s: float = 10.0          # a device gone this long ends the session
    gap_after_s: float = 0.5                # no data this long counts as a device gap
    sync_wait_s: float = 0.1                # how long a frame waits for an encoder sample after it
    settle_s: float = 1.0                   # devices stream at least this long before the session
    camera_offset_quantile: float = 0.03    # camera clock line: this quantile above the envelope
    settle_max_s: float = 5.0               # ... and until both clock fits have their drift, or this
    frame_queue: int = 32
    write_queue: int = 32
    flush_interval_s: float = 0.5
    status: bool = True
    status_interval_s: float = 1.0
    seed: int = 0

    def check(self) -> "SessionConfig":
        """Refuse a bad value before anything opens, naming its option (`tdcr capture`'s flag)."""
        def bad(option: str, field_: str, msg: str, value: object) -> CaptureError:
            return CaptureError(f"{option} ({field_}): {msg}, got {value!r}")

        def number(v: object) -> bool:
            return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)

        if not number(self.device_timeout_s) or not self.device_timeout_s > 0:
            raise bad("--device-timeout", "device_timeout_s", "must be a finite number of seconds > 0",
                      self.device_timeout_s)
        if self.duration_s is not None and (not number(self.duration_s) or not self.duration_s > 0):
            raise bad("--duration", "duration_s", "must be a finite number of seconds > 0", self.duration_s)
        if not number(self.fast_factor) or not (self.fast_factor == 0 or
                                                MIN_FAST_FACTOR <= self.fast_factor <= MAX_FAST_FACTOR):
            raise bad("--fast", "fast_factor", f"must be between {MIN_FAST_FACTOR:g} and {MAX_FAST_FACTOR:g} "
                      f"(x real time; none: the default)", self.fast_factor)
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral) or self.seed < 0:
            raise bad("--seed", "seed", "must be an integer >= 0", self.seed)
        if not number(self.min_free_mb) or self.min_free_mb < 0:
            raise bad("--min-free-mb", "min_free_mb", "must be a finite number >= 0", self.min_free_mb)
        if self.session_name:
            check_session_name(self.session_name)
        check_out_dir(self.out_dir)
        return self

    def writer_config(self) -> W.WriterConfig:
        return W.WriterConfig(color_format=self.color_format, jpeg_quality=self.jpeg_quality,
                              flush_interval_s=self.flush_interval_s, compression=self.compression,
                              zstd_level=self.zstd_level)

    def camera_config(self, serial: str | None = None) -> CameraConfig:
        return CameraConfig(serial=serial, width=self.width, height=self.height, fps=self.fps,
                            reconnect_timeout_s=self.device_timeout_s,
                            clock_offset_quantile=self.camera_offset_quantile)


def check_session_name(name: str) -> str:
    """A session name is one file name inside --out: no separator, no '..', nothing hidden."""
    if (not name or "/" in name or "\\" in name or "\0" in name or name in (".", "..")
            or name.startswith(".")):
        raise CaptureError(f"--session-name {name!r}: must be one file name (no '/', not starting "
                           f"with '.'), it names the file inside --out")
    return name


def check_out_dir(out_dir: str) -> Path:
    """--out is a folder or can become one (it is made only when the session opens)."""
    out = Path(out_dir)
    existing = next(p for p in (out, *out.absolute().parents) if p.exists())
    if not existing.is_dir():
        what = "" if existing == out or existing == out.absolute() else f" ({existing})"
        raise CaptureError(f"--out {out}{what}: is a file, not a folder")
    return existing


@dataclass
class SessionSummary:
    path: str
    session: str
    stop_reason: str
    frames: int
    dropped_frames: int
    dropped_camera: int
    dropped_queue: int
    frame_gaps: int                     # frame-number jumps not reported by anyone (expect 0)
    first_frame: int
    last_frame: int
    encoder_samples: int
    encoder_rate_hz: float
    commands: int
    events: int
    duration_s: float                   # host-clock seconds recorded
    wall_s: float
    fps: float
    bytes: int
    mb_per_s: float                     # per recorded second
    frame_q_max: int
    write_q_max: int
    sync_flags: dict = field(default_factory=dict)
    thread_cpu_s: dict = field(default_factory=dict)   # daemon thread name -> CPU seconds
    sim_thread_cpu_s: dict = field(default_factory=dict)  # simulated devices' threads (fake rig)
    daemon_cpu_s: float = 0.0
    process_cpu_s: float = 0.0
    clock_factor: float = 1.0
    clock_held_wall_s: float = 0.0      # fast mode: wall time the simulated clock stood still
    camera_latency_s: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        return (f"{self.path}: {self.frames} frames in {self.duration_s:.1f} s ({self.fps:.1f} fps), "
                f"{self.dropped_frames} dropped, encoders {self.encoder_rate_hz:.0f} Hz, "
                f"{self.bytes / 1e6:.1f} MB, stop: {self.stop_reason}")
