"""`tdcr bench capture --json`: a real-time fake-rig session through the whole capture pipeline.

The simulated rig (SimWorld, FakeD435 under RealSenseCamera, FakeController under SerialController)
records `programs/cycles.yaml` for --duration seconds per run (--runs WORLD:FPS). Per run:

  fps, frames, dropped_frames, frame_gaps   what reached the file, what was lost (and reported)
  encoder_rate_hz                           encoder reports per recorded second
  sync_error_rms_us                         time error of /rig/frame_sync q against the truth: the
                                            instant its q effectively belongs to minus the true
                                            mid-exposure (camera time error - encoder time error)
  camera_time_error_rms_us                  driver's mid-exposure time vs the true one
  encoder_sync_error_rms_us                 host-time error of the bracketing encoder reports
                                            (controller clock fit), interpolated at the frame
  sync_q_error_rms_us                       |dq| / |dq/dt| against the true motor state at true
                                            mid-exposure (quantisation and encoder noise included)
  daemon_cpu_percent                        CPU of the daemon's threads (pipeline, camera and serial
                                            drivers) per wall second, % of one core; the simulated
                                            world's rendering/physics threads are not counted
  process_cpu_percent                       everything in the process, sim included
  mb_per_s                                  file bytes per recorded second
  wall_s, total_wall_s                      the session's wall time; with building the rig and
                                            closing the file (what `tdcr capture --fast` takes)

A 'fast' run (the --fast paced clock) records --fast-duration seconds (default 30: the whole
cycles program) and is reported at the top level as fast_session_wall_s / fast_speed_x_real_time.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from capture.daemon import SessionConfig, record
from capture.sim_rig import make_fake_rig
from tdcr import messages as M
from tdcr.clock import HostClock
from tdcr.recording import scan


def _rms(x: list[float]) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if x else None


def sync_errors(path: str, rig) -> dict:
    """Time errors of a recording's frame sync against the fake rig's truth.

    sync_error_rms_us: per unflagged frame, the time at which its q was effectively taken minus
    the true mid-exposure: (driver's frame time - true mid-exposure) - (host-time error of the
    bracketing encoder reports, interpolated), both against the fakes' truth logs. It is the
    0.5 ms-of-motion quantity, free of encoder quantisation. sync_q_error_rms_us: |q - true q| /
    |dq/dt| on the fastest tendon (moving frames), quantisation and encoder noise included."""
    world, fake_cam = rig.sim.world, rig.sim.camera
    true_t = {mcu: t for (_, mcu, _, t) in rig.sim.controller.sent_reports()}
    _, msgs = scan(path, topics=[M.TOPIC_FRAME_SYNC, M.TOPIC_TENDON_STATE])
    stamp_err = {}                                      # recorded host time -> its error
    for m in msgs:
        if m.topic == M.TOPIC_TENDON_STATE and m.proto.mcu_time_us in true_t:
            stamp_err[m.proto.timestamp] = m.proto.timestamp - true_t[m.proto.mcu_time_us]
    full, enc, cam, qerr, flagged = [], [], [], [], 0
    for m in msgs:
        if m.topic != M.TOPIC_FRAME_SYNC:
            continue
        fs = m.proto
        ft = fake_cam.frame_truth(fs.frame_number)
        if ft is None:
            continue
        c = fs.timestamp - ft.host_mid_ns
        cam.append(c / 1e3)
        if fs.flags & ~M.SYNC_FLAGS["FRAME_DROP_BEFORE"]:
            flagged += 1
            continue
        e0, e1 = stamp_err.get(fs.before_ns), stamp_err.get(fs.after_ns)
        if e0 is not None and e1 is not None:
            w = (fs.timestamp - fs.before_ns) / (fs.after_ns - fs.before_ns) if fs.after_ns > fs.before_ns else 0.0
            s_err = (1 - w) * e0 + w * e1
            enc.append(-s_err / 1e3)
            full.append((c - s_err) / 1e3)
        q = np.asarray(fs.q)
        t = ft.host_mid_ns
        v = (world.motors.position_at(t + 250_000) - world.motors.position_at(t - 250_000)) / 0.5e-3
        i = int(np.argmax(np.abs(v)))
        if abs(v[i]) >= 2e-3:                            # not moving: no time-equivalent
            qerr.append((q[i] - world.motors.position_at(t)[i]) / v[i] * 1e6)
    return {"sync_error_rms_us": _rms(full), "sync_error_max_us": _absmax(full),
            "encoder_sync_error_rms_us": _rms(enc), "camera_time_error_rms_us": _rms(cam),
            "camera_time_error_mean_us": float(np.mean(cam)) if cam else None,
            "sync_q_error_rms_us": _rms(qerr), "sync_frames": len(full),
            "sync_frames_moving": len(qerr), "sync_frames_flagged": flagged}


def _absmax(x: list[float]) -> float | None:
    return float(np.max(np.abs(x))) if x else None


class PrerenderedWorld:
    """A SimWorld whose images are rendered before the session and replayed, so the benchmark
    measures the capture pipeline, not the renderer: motors, truth q_motor and camera are live
    (the fake controller drives the real MotorBank); the colour/depth cycle through 12 bends."""

    def __init__(self, world, n: int = 12) -> None:
        self.world, self.motors, self.camera, self.config = world, world.motors, world.camera, world.config
        self.robot, self.world_T_base = world.robot, world.world_T_base
        r = float(world.robot.tendon_offset)
        self.frames = []
        for k in range(n):
            q = r * np.radians(50) * np.sin(k / n * 2 * np.pi) * np.cos(np.radians([0, 90, 180, 270]) - k)
            obs = world.snapshot(q)
            self.frames.append((obs.color, obs.depth))

    def observe(self, t_ns: int):
        color, depth = self.frames[(t_ns // 33_333_333) % len(self.frames)]
        q = self.motors.position_at(t_ns)
        return color, depth, {"q_motor": q, "load": "free", "timestamp": t_ns}


def run_one(fps: int, duration: float, out: Path, color_format: str, world_kind: str,
            render_process: bool = SessionConfig.render_process) -> dict:
    fast = world_kind == "fast"
    cfg = SessionConfig(rig="fake", program="programs/cycles.yaml", out_dir=str(out), fps=fps,
                        duration_s=duration, status=False, min_free_mb=100.0, color_format=color_format,
                        session_name=f"bench_{world_kind}_{fps}fps{'_proc' if render_process else ''}",
                        fast=fast, render_process=render_process)
    clock = None if fast else HostClock()          # fast: the rig picks a PacedClock factor
    wall0 = time.monotonic()
    world = None
    if world_kind == "replay":
        from tdcr.loads import as_load
        from sim.world import SimWorld, WorldConfig
        world = PrerenderedWorld(SimWorld(WorldConfig(load=as_load("free")), clock))
    rig = make_fake_rig(cfg, clock, world=world)
    s = record(cfg, rig)
    total_wall = time.monotonic() - wall0
    res = {"world": world_kind, "render_process": bool(render_process and world is None),
           "fps_target": fps, "fps": round(s.fps, 2), "frames": s.frames, "dropped_frames": s.dropped_frames,
           "frame_gaps": s.frame_gaps, "encoder_rate_hz": round(s.encoder_rate_hz, 1),
           "daemon_cpu_percent": round(100 * s.daemon_cpu_s / s.wall_s, 1),
           "process_cpu_percent": round(100 * s.process_cpu_s / s.wall_s, 1),
           "mb_per_s": round(s.mb_per_s, 2), "duration_s": round(s.duration_s, 2),
           "frame_queue_max": s.frame_q_max, "write_queue_max": s.write_q_max,
           "sync_flags": s.sync_flags, "clock_factor": round(s.clock_factor, 2),
           "wall_s": round(s.wall_s, 2), "total_wall_s": round(total_wall, 2),
           "bytes": s.bytes, "speed_x_real_time": round(s.duration_s / max(s.wall_s, 1e-9), 2),
           "clock_held_wall_s": round(s.clock_held_wall_s, 2),
           "thread_cpu_s": {k: round(v, 3) for k, v in s.thread_cpu_s.items()},
           "sim_thread_cpu_s": {k: round(v, 3) for k, v in s.sim_thread_cpu_s.items()}}
    res.update({k: (round(v, 1) if isinstance(v, float) else v) for k, v in sync_errors(s.path, rig).items()})
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr bench capture", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (the default output)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per session")
    ap.add_argument("--fast-duration", type=float, default=30.0, help="seconds of a 'fast' session")
    ap.add_argument("--runs", nargs="+", default=["replay:30", "replay:60", "sim:30", "fast:30"],
                    help="WORLD:FPS per session; WORLD 'replay' (pre-rendered images: the pipeline "
                         "alone), 'sim' (rendering live, as `tdcr capture --rig fake`) or 'fast' "
                         "(rendering live on the paced fast-mode clock, as `--fast`)")
    ap.add_argument("--color-format", choices=("jpeg", "raw"), default="jpeg")
    ap.add_argument("--render-process", choices=("on", "off"), default=None,
                    help="the simulated camera renders in a child process (default: SessionConfig's)")
    ap.add_argument("--keep", default=None, help="keep the recordings in this folder")
    args = ap.parse_args(argv)
    logging.getLogger().setLevel(logging.WARNING)
    runs = []
    with tempfile.TemporaryDirectory(prefix="tdcr-bench-capture-") as tmp:
        out = Path(args.keep) if args.keep else Path(tmp)
        for spec in args.runs:
            kind, _, fps = spec.partition(":")
            if kind not in ("replay", "sim", "fast") or not fps.isdigit():
                ap.error(f"--runs: expected WORLD:FPS with WORLD replay, sim or fast, got {spec!r}")
            duration = args.fast_duration if kind == "fast" else args.duration
            rp = SessionConfig.render_process if args.render_process is None else args.render_process == "on"
            runs.append(run_one(int(fps), duration, out, args.color_format, kind, rp))
    head = {k: v for k, v in runs[0].items() if k not in ("thread_cpu_s", "sim_thread_cpu_s", "sync_flags")}
    head["runs"] = runs
    fast = [r for r in runs if r["world"] == "fast"]
    if fast:
        head["fast_session_s"] = fast[0]["duration_s"]
        head["fast_session_wall_s"] = fast[0]["total_wall_s"]
        head["fast_speed_x_real_time"] = round(fast[0]["duration_s"] / max(fast[0]["total_wall_s"], 1e-9), 2)
        head["fast_dropped_frames"] = fast[0]["dropped_frames"]
    head["note"] = ("real-time simulated rig on this machine; the first run's figures at the top "
                    "level; daemon_cpu_percent excludes the simulated world's threads; 'replay' "
                    "isolates the pipeline from the renderer's cost")
    print(json.dumps(head, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
