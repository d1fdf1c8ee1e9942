"""`tdcr bench sim --json`: speed and accuracy of the simulated rig, as one JSON object.

  solve_hz              warm-started statics solves per second, one thread (sim.checks.solve_hz)
  render_ms             mean wall time per 640x480 RGB-D frame: scene build + ray casting +
                        colour noise + D435 depth model (render_raster_ms + render_sensor_ms)
  render_cpu_ms         the same in process CPU time (less sensitive to a shared machine);
                        render_raster_cpu_ms / render_sensor_cpu_ms split it
  realtime_factor       simulated seconds per wall second of a 30 fps world on one thread:
                        motors + hysteresis along the 1 kHz motor history + solve + render
  world_frame_ms        wall time of one such world frame (SimWorld.observe + motor commands)
  world_frame_cpu_ms    its CPU time
  realtime_factor_cpu   the same per process CPU second (what one free core would give)
  first_frame_s         wall time of a fresh world's first observe (numba cache load, static
                        layer, first solve) in this process
  OpenCV runs on one thread here (--cv-threads), so CPU time is one core's time.
  arc_error_rel         tip vs the constant-curvature arc / length (sim.checks)
  cantilever_error_rel  small tip force vs F L^3 / (3 E I) (sim.checks)
  hysteresis_tip_mm     largest tip gap between up and down sweeps (sim.checks)
  marker_visible_fraction_mean
                        mean unoccluded fraction of each marker's image on the default rig
  marker_centroid_error_px_max / _rms
                        rendered centroid of each unoccluded marker vs the projection of its
                        true centre, over the benchmark trajectory (all loads, markers clear of
                        disks and tendons)
  depth_rms_ratio       measured depth noise RMS on a flat board at 0.35 m / the model's
  load_avg_1min, cpus   how busy the machine was (timings are wall clock)
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

import cv2
import numpy as np

from sim import checks
from sim.checks import trajectory
from sim.depth_noise import decode, depth_rms
from sim.render import Board
from sim.scene import SceneStyle
from sim.world import SimWorld, WorldConfig
from tdcr.clock import ManualClock
from tdcr.robot import RobotConfig
from tdcr.transforms import look_at

log = logging.getLogger(__name__)


def render_figures(n_frames: int) -> dict:
    world = SimWorld(WorldConfig(load="fe1", seed=1))
    qs = trajectory(world.robot, n_frames + 1)
    shapes = [world.solve(q) for q in qs]
    world.renderer.sensor(world.renderer.render(world.scene_prims(shapes[0])[0]), np.random.default_rng(0))
    raster, sensor, cpu_r, cpu_s = [], [], [], []
    rng = np.random.default_rng(1)
    for sh in shapes[1:]:
        c0, t0 = time.process_time(), time.perf_counter()
        prims, _ = world.scene_prims(sh)
        frame = world.renderer.render(prims)
        c1, t1 = time.process_time(), time.perf_counter()
        world.renderer.sensor(frame, rng)
        c2, t2 = time.process_time(), time.perf_counter()
        cpu_r.append(c1 - c0)
        cpu_s.append(c2 - c1)
        raster.append(t1 - t0)
        sensor.append(t2 - t1)
    r, s = np.mean(raster) * 1e3, np.mean(sensor) * 1e3
    cr, cs = np.mean(cpu_r) * 1e3, np.mean(cpu_s) * 1e3
    return {"render_ms": round(r + s, 2), "render_raster_ms": round(r, 2), "render_sensor_ms": round(s, 2),
            "render_cpu_ms": round(float(cr + cs), 2), "render_raster_cpu_ms": round(float(cr), 2),
            "render_sensor_cpu_ms": round(float(cs), 2)}


def world_figures(n_frames: int, fps: float = 30.0) -> dict:
    """A 30 fps world: the motors follow the trajectory, every frame is observed at its instant."""
    wall = cpu = 0.0
    frames = 0
    vis = []
    first = []
    for load in ("free", "fe1", "fe2", "fe3"):
        clock = ManualClock(t0=10**18)
        t0 = time.perf_counter()
        world = SimWorld(WorldConfig(load=load, seed=2), clock)
        qs = trajectory(world.robot, n_frames, fps)
        world.observe(clock.now_ns())          # JIT and first solve out of the timing
        first.append(time.perf_counter() - t0)
        t0, c0 = time.perf_counter(), time.process_time()
        for q in qs:
            world.motors.command(q)
            clock.sleep(1.0 / fps)
            vis.append(world.observe(clock.now_ns()).truth.marker_visible_fraction)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        frames += len(qs)
    v = np.array(vis)
    return {"realtime_factor": round((frames / fps) / wall, 3), "world_frame_ms": round(wall / frames * 1e3, 2),
            "realtime_factor_cpu": round((frames / fps) / cpu, 3), "world_frame_cpu_ms": round(cpu / frames * 1e3, 2),
            "first_frame_s": round(first[0], 2),
            "marker_visible_fraction_mean": [round(float(x), 3) for x in v.mean(axis=0)]}


def centroid_figures(n_frames: int) -> dict:
    """Rendered centroid vs projected true centre of unoccluded markers (>= 99 % of the image
    area seen), on a rig whose markers stand clear of disks and tendons, every load."""
    rb = RobotConfig(n_disks=1, marker_s=(0.02, 0.04, 0.06, 0.08, 0.095), marker_radius=0.0025)
    errs = []
    for load in ("free", "fe1", "fe2", "fe3"):
        world = SimWorld(WorldConfig(robot=rb, load=load, scene=SceneStyle(tendons=False), seed=5))
        for q in trajectory(rb, n_frames):
            tr = world.snapshot(q).truth
            ok = tr.marker_visible_fraction >= 0.99
            errs.extend(np.linalg.norm(tr.marker_centroids[ok] - tr.marker_pixels[ok], axis=1))
    e = np.asarray(errs)
    return {"marker_centroid_error_px_max": round(float(e.max()), 3) if e.size else None,
            "marker_centroid_error_px_rms": round(float(np.sqrt(np.mean(e ** 2))), 3) if e.size else None,
            "markers_checked": int(e.size)}


def depth_figures(n: int = 20, z0: float = 0.35) -> dict:
    """Flat textured board filling the middle of the view at z0: temporal RMS vs the model."""
    world = SimWorld(WorldConfig(seed=3))
    cam = world.camera
    cTb = look_at([0, 0, 0], [0, 0, 1], up=(0, -1, 0))
    cTb[:3, 3] = [-0.1, -0.08, z0]
    cTb[:3, :3] = np.eye(3)
    tex = (np.random.default_rng(0).integers(60, 200, (64, 64, 3))).astype(np.uint8)
    world.set_boards([Board(tex, (0.2, 0.16), cam.world_T_camera @ cTb)])
    prims = np.zeros((0, 24))
    frame = world.renderer.render(prims, world.boards)
    rng = np.random.default_rng(4)
    h, w = cam.height, cam.width
    sl = (slice(h // 2 - 40, h // 2 + 40), slice(w // 2 - 60, w // 2 + 60))
    d = np.stack([decode(world.renderer.sensor(frame, rng)[1], cam.depth_unit_m)[sl] for _ in range(n)])
    measured = float(np.sqrt(np.nanmean(np.nanvar(d, axis=0, ddof=1))))
    model = float(depth_rms(z0, cam.fx, cam.depth_noise))
    return {"depth_rms_ratio": round(measured / model, 3), "depth_rms_model_mm": round(model * 1e3, 4)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr bench sim", description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60, help="frames per timing loop (default 60)")
    ap.add_argument("--solves", type=int, default=300, help="solves for solve_hz (default 300)")
    ap.add_argument("--quick", action="store_true", help="fewer frames and solves (a smoke run)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (the output anyway)")
    ap.add_argument("--cv-threads", type=int, default=1,
                    help="OpenCV worker threads while timing (default 1: CPU time = one core's)")
    ap.add_argument("--only", choices=("all", "render"), default="all",
                    help="'render': only the render and world timings (a quick look)")
    args = ap.parse_args(argv)
    if args.frames < 2 or args.solves < 2:
        ap.error("--frames and --solves must be >= 2")
    logging.basicConfig(level=logging.WARNING)
    if args.cv_threads < 0:
        ap.error("--cv-threads must be >= 0")
    frames, solves = (10, 50) if args.quick else (args.frames, args.solves)
    cv_before = cv2.getNumThreads()
    cv2.setNumThreads(args.cv_threads)
    try:
        out: dict = {}
        if args.only == "all":
            # every physics figure, incl. the fast solver's error against a fine reference solve
            out = {k: (float(f"{v:.4g}") if isinstance(v, float) else v)
                   for k, v in checks.physics_figures(quick=args.quick).items()}
            out["solve_hz"] = round(checks.solve_hz(n=solves), 1)
        out.update(world_figures(max(frames // 2, 2)))
        out.update(render_figures(frames))
        if args.only == "all":
            out.update(centroid_figures(max(frames // 4, 2)))
            out.update(depth_figures())
    finally:
        cv2.setNumThreads(cv_before)
    out["cv_threads"] = args.cv_threads
    out.update(load_avg_1min=round(os.getloadavg()[0], 2), cpus=os.cpu_count())
    print(json.dumps(out, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
