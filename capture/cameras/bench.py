"""Camera figures measured through the real driver against the fake D435.

`camera_figures()` is what `tdcr bench devices` reports for the camera: delivered frame rate,
drops, and how well the mid-exposure host times match the fake's truth. By default the fake
shows a cheap synthetic pattern (world="pattern") so that the driver and the device path, not
the renderer, are measured; any other `capture.cameras.base.Scene` can be passed instead (`tdcr
bench devices --camera-world sim` passes the SimWorld). `python -m capture.cameras.bench --json`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
import types
from typing import Any

import numpy as np

from capture.cameras.base import CameraConfig, Scene
from capture.cameras.fake_d435 import FakeD435, FakeD435Config
from capture.cameras.realsense import RealSenseCamera
from tdcr.camera import Intrinsics
from tdcr.clock import HostClock, ScaledClock

log = logging.getLogger(__name__)


class PatternWorld:
    """A world that renders a moving gradient: costs almost nothing, so the driver is measured."""

    def __init__(self, width: int = 640, height: int = 480) -> None:
        intr = Intrinsics(width, height, 612.0, 611.0, width / 2 - 6, height / 2 - 2)
        self.camera = types.SimpleNamespace(intrinsics=lambda: intr, depth_unit_m=1e-4)
        yy, xx = np.mgrid[0:height, 0:width]
        self._depth = (3500 + xx + yy).astype(np.uint16)
        self._color = np.zeros((height, width, 3), np.uint8)
        self._color[..., 2] = (xx % 256).astype(np.uint8)

    def observe(self, t_ns: int) -> Any:
        color = self._color.copy()
        color[..., 0] = (t_ns // 1_000_000) % 256
        return types.SimpleNamespace(color=color, depth=self._depth, truth={"t_ns": int(t_ns)})


def _make_world(world: "str | Scene") -> tuple[Any, str]:
    if isinstance(world, str):
        if world != "pattern":
            raise ValueError(f"camera_figures: world must be 'pattern' or a Scene, got {world!r}")
        return PatternWorld(), "pattern"
    return world, type(world).__name__


def camera_figures(duration_s: float = 5.0, fps: int = 30, world: "str | Scene" = "pattern", factor: float = 1.0,
                   drift_ppm: float = 40.0, drops: int = 0, warmup_s: float = 1.0,
                   clock: Any = None) -> dict:
    """Stream for `duration_s` of host time; figures as a flat dict (SI units, ms where named).
    `clock`: the clock a given Scene runs on (default: host time, scaled by `factor`)."""
    clock = clock or (HostClock() if factor == 1.0 else ScaledClock(factor))
    w, world_kind = _make_world(world)
    w.observe(clock.now_ns())          # compile/warm the renderer before anything is timed
    fake_cfg = FakeD435Config(drift_ppm=drift_ppm)
    cfg = CameraConfig(fps=fps, latency_s=fake_cfg.readout_latency_s)
    fake = FakeD435(w, clock, cfg, fake_cfg)
    cam = RealSenseCamera(cfg, clock, device=fake)
    wall0 = time.perf_counter()
    cam.open()
    errs: list[int] = []
    n = 0
    first = last = None
    dropped = 0
    try:
        t_warm = clock.now_ns() + int(warmup_s * 1e9)
        while clock.now_ns() < t_warm:
            cam.read(0.5)
        start_stats = cam.stats
        t_end = clock.now_ns() + int(duration_s * 1e9)
        injected_at = clock.now_ns() + int(duration_s * 0.5e9)
        while clock.now_ns() < t_end:
            if drops and clock.now_ns() >= injected_at:
                fake.drop_frames(drops)
                drops, injected_at = 0, t_end
            f = cam.read(0.5)
            if f is None:
                continue
            n += 1
            first = first or f
            last = f
            if n > 1:
                dropped += f.dropped_before
            ft = fake.frame_truth(f.frame_number)
            if ft is not None:
                errs.append(f.timestamp_ns - ft.host_mid_ns)
        st = cam.stats
    finally:
        cam.close()
        fake.stop()
    span_s = (last.timestamp_ns - first.timestamp_ns) / 1e9 if first is not None and last is not first else 0.0
    e = np.abs(np.array(errs, dtype=float)) / 1e6 if errs else np.array([np.nan])
    true_drift = (1.0 / (1.0 + drift_ppm * 1e-6) - 1.0) * 1e6
    return {
        "camera_fps": (n - 1) / span_s if span_s > 0 else 0.0,
        "camera_fps_config": fps,
        "camera_frames": n,
        "camera_drops": int(dropped),
        "camera_drops_driver": int(st["drops"] - start_stats["drops"]),
        "camera_unpaired": int(st["unpaired"]),
        "camera_reconnects": int(st["reconnects"]),
        "camera_time_error_ms_mean": float(np.mean(e)),
        "camera_time_error_ms_p95": float(np.percentile(e, 95)),
        "camera_time_error_ms_max": float(np.max(e)),
        "camera_drift_error_ppm": float(st["clock"]["drift_ppm"] - true_drift),
        "camera_world": world_kind,
        "camera_clock_factor": factor,
        "camera_duration_s": duration_s,
        "camera_wall_s": time.perf_counter() - wall0,
        "camera_fake_skipped_late": int(fake.stats["skipped_late"]),
        "camera_fake_error": None if fake.error is None else repr(fake.error),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m capture.cameras.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=5.0, help="host seconds to stream (default 5)")
    ap.add_argument("--fps", type=int, default=30, choices=(6, 15, 30, 60))
    ap.add_argument("--factor", type=float, default=1.0, help="ScaledClock factor (fast mode)")
    ap.add_argument("--drift-ppm", type=float, default=40.0)
    ap.add_argument("--drops", type=int, default=0, help="frames to drop half-way (checks counting)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (the default output anyway)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    figs = camera_figures(args.duration, args.fps, "pattern", args.factor, args.drift_ppm, args.drops)
    print(json.dumps(figs, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
