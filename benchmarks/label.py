"""`tdcr bench label --json`: the labeller's accuracy against the simulated rig's truth, and speed.

Source of frames, best first (`--source auto`):
  rig       fake-rig sessions recorded through the capture daemon (capture.daemon.record_fake) with
            the paper's protocol (programs/cycles.yaml: +-60 deg in five bending planes, ~880
            frames), one per load condition, reused from --dir when already there (a recording made
            with another program is re-recorded), then labelled end to end
            (MCAP read, JPEG decode, labelling, sidecar write) by labeling.pipeline.label_session;
  world     frames straight from sim.world.SimWorld.snapshot (JPEG round trip included), labelled
            in this process;
  synthetic labeling.synthetic's ray-cast scene, when the simulator is not importable.
The JSON says which one ran ("source"). Calibration: the simulated camera's true intrinsics,
extrinsics and depth scale/bias, plus an HSV-box marker colour model fitted to the pixels the
renderer labels as marker pixels (so the labeller's own error is measured, not calibration's).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from labeling.simcal import sim_calibration
from tdcr.recording.codecs import encode_jpeg
from tdcr.recording.writer import WriterConfig

JPEG_QUALITY = WriterConfig().jpeg_quality      # the colour frames as a recording holds them

log = logging.getLogger(__name__)

LOADS = ("free", "fe1", "fe2", "fe3")


def _q_path(world, n: int) -> list[np.ndarray]:
    r = float(world.config.robot.tendon_offset)
    out = []
    for i in range(n):
        bend = np.radians(50) * np.sin(2 * np.pi * i / max(n, 1))
        direction = 2 * np.pi * i / max(n, 1) * 0.75
        out.append(r * bend * np.cos(direction - np.radians([0.0, 90.0, 180.0, 270.0])))
    return out


def run_world(loads, frames: int) -> dict:
    from labeling.calib import RobotGeometry, label_calibration
    from tdcr.transforms import transform
    from labeling.frame import FrameLabeller
    from labeling.pipeline import Accuracy
    from sim.world import SimWorld, WorldConfig

    total = Accuracy()
    per_load, label_s, n = {}, 0.0, 0
    for load in loads:
        world = SimWorld(WorldConfig(load=load))
        cal = sim_calibration(world)
        lc = label_calibration(cal, "bench")
        geo = RobotGeometry.from_dict(world.config.robot.to_dict(), "robot")
        lab = FrameLabeller(lc, geo)
        acc = Accuracy()
        for i, q in enumerate(_q_path(world, frames)):
            t = (i + 1) * 33_333_333
            ob = world.snapshot(q, t_ns=t)
            buf = encode_jpeg(ob.color, JPEG_QUALITY)
            t0 = time.perf_counter()
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            fl = lab.label(t, img, "bgr", ob.depth, i)
            label_s += time.perf_counter() - t0
            n += 1
            acc.add(fl, ob.truth.backbone_at_markers_base, transform(lc.base_T_camera, fl.naive_camera))
        per_load[load] = acc.summary()
        total.merge(acc)
    return {"accuracy": total.summary(), "per_load": per_load,
            "frames_per_s": n / label_s if label_s else None, "frames": n,
            "timing": "JPEG decode + labelling, one process"}


def _recorded_program(path: Path) -> str | None:
    """The motion program's file name a recording says it was made with (None: unreadable)."""
    try:
        from tdcr.recording import open_recording
        return open_recording(path).metadata.get("session", {}).get("program_file")
    except Exception:
        return None


def record_sessions(loads, out_dir: Path, program: str, reuse: bool) -> dict[str, Path]:
    from tdcr.calibration_file import save_calibration
    from capture.daemon import record_fake
    from sim.world import SimWorld, WorldConfig

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    cal = None                      # one rig calibration for all load conditions, as in a lab
    for load in loads:
        name = f"bench-label-{load}"
        path = out_dir / f"{name}.mcap"
        if not (reuse and path.exists() and _recorded_program(path) == Path(program).name):
            for stale in (path, path.with_name(path.name + ".part")):
                stale.unlink(missing_ok=True)   # our own earlier (or interrupted) bench session
            cal_path = out_dir / f"{name}.calibration.json"
            cal = cal or sim_calibration(SimWorld(WorldConfig()))
            save_calibration(cal, cal_path)
            log.info("bench label: recording %s with %s", name, program)
            summ = record_fake(load, str(out_dir), program, fast=True, calibration=str(cal_path),
                               session_name=name, status=False)
            path = Path(summ.path)
        paths[load] = path
    return paths


def measured_accuracy(paths: dict, out_dir: Path) -> dict:
    """The same sessions labelled with a calibration measured on the simulated rig
    (calibration.sim.calibrate_simulated_rig: boards, depth, marker colours): labeller and
    calibration errors together."""
    from calibration.sim import calibrate_simulated_rig
    from labeling.pipeline import Accuracy, label_session
    from sim.world import WorldConfig

    cal_path = out_dir / "bench-label-measured.calibration.json"
    if not cal_path.exists():        # measured once, like a lab's calibration of the day
        calibrate_simulated_rig(WorldConfig(), out_path=cal_path)
    total = Accuracy()
    for p in paths.values():
        res = label_session(p, out=out_dir / (p.stem + ".measured.labels.mcap"), calibration=cal_path)
        if res.accuracy is not None:
            total.merge(res.accuracy)
    return total.summary()


def run_rig(loads, out_dir: Path, program: str, reuse: bool, measured: bool = False) -> dict:
    from labeling.pipeline import Accuracy, label_session

    paths = record_sessions(loads, out_dir, program, reuse)
    total, per_load = Accuracy(), {}
    frames, wall, label_s, cpu, setup = 0, 0.0, 0.0, 0.0, 0.0
    for load, p in paths.items():
        res = label_session(p)
        frames += res.frames
        wall += res.seconds
        cpu += res.cpu_seconds
        label_s += res.label_seconds
        setup += res.setup_seconds
        if res.accuracy is not None:
            per_load[load] = res.accuracy.summary()
            total.merge(res.accuracy)
    return {"accuracy": total.summary(), "per_load": per_load,
            "frames_per_s": frames / wall if wall else None,
            "label_only_frames_per_s": frames / label_s if label_s else None,
            "frames_per_cpu_s": frames / cpu if cpu else None,
            "cpu_ms_per_frame": 1e3 * cpu / frames if frames else None,
            "setup_s": setup, "frames": frames,
            "timing": "frames_per_s: whole label_session calls (set-up, MCAP read, JPEG decode, "
                      "labelling, sidecar write), one process, one thread; frames_per_cpu_s: the "
                      "same over the process's CPU time, what the wall figure reaches on a quiet "
                      "machine; label_only_frames_per_s: JPEG decode and labelling",
            "sessions": {k: str(v) for k, v in paths.items()}, "program": program,
            **({"with_measured_calibration": measured_accuracy(paths, out_dir)} if measured else {})}


def run_synthetic(frames: int) -> dict:
    from labeling.calib import LabelCalibration, RobotGeometry, _Swapped
    from labeling.colour import build_lut
    from labeling.frame import FrameLabeller
    from tdcr.transforms import transform
    from labeling.pipeline import Accuracy
    from labeling.synthetic import HsvBox, Scene

    sc, box = Scene(), HsvBox()
    cal = LabelCalibration(sc.camera, sc.depth_unit_m, 0.0, sc.base_T_camera, box, build_lut(box),
                           build_lut(_Swapped(box)))
    lab = FrameLabeller(cal, RobotGeometry(sc.robot.marker_s, sc.robot.marker_radius, sc.robot.length))
    rng = np.random.default_rng(0)
    acc, label_s = Accuracy(), 0.0
    for i in range(frames):
        f = sc.render(0.9 * np.sin(0.2 * i), 0.5 + 0.05 * i, rng)
        buf = encode_jpeg(f.color, JPEG_QUALITY)
        t0 = time.perf_counter()
        fl = lab.label(i * 33_333_333, cv2.imdecode(buf, cv2.IMREAD_COLOR), "bgr", f.depth, i)
        label_s += time.perf_counter() - t0
        acc.add(fl, f.markers_base, transform(sc.base_T_camera, fl.naive_camera))
    return {"accuracy": acc.summary(), "frames_per_s": frames / label_s, "frames": frames,
            "timing": "JPEG decode + labelling, one process"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr bench label", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (the default output)")
    ap.add_argument("--source", choices=("auto", "rig", "world", "synthetic"), default="auto")
    ap.add_argument("--loads", default=",".join(LOADS), help="load conditions (comma separated)")
    ap.add_argument("--frames", type=int, default=60, help="frames per load (world/synthetic)")
    ap.add_argument("--program", default="programs/cycles.yaml",
                    help="motion program (rig); default: the paper's protocol")
    ap.add_argument("--dir", default="recordings/bench-label", help="where rig sessions are kept")
    ap.add_argument("--fresh", action="store_true", help="re-record rig sessions")
    ap.add_argument("--measured-calibration", action="store_true",
                    help="rig: also label with a calibration measured on the simulated rig")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    if args.fresh:
        (Path(args.dir) / "bench-label-measured.calibration.json").unlink(missing_ok=True)
    from labeling._fit import warm_up
    warm_up()
    loads = [s for s in args.loads.split(",") if s]
    order = [args.source] if args.source != "auto" else ["rig", "world", "synthetic"]
    notes, out = [], None
    for src in order:
        try:
            if src == "rig":
                out = run_rig(loads, Path(args.dir), args.program, not args.fresh,
                              args.measured_calibration)
            elif src == "world":
                out = run_world(loads, args.frames)
            else:
                out = run_synthetic(args.frames)
            out["source"] = src
            break
        except Exception as exc:  # report and fall back to the next source
            if args.source != "auto":
                raise
            log.warning("bench label: source %s failed: %s", src, exc)
            notes.append(f"{src} failed: {type(exc).__name__}: {exc}")
    if out is None:
        print(json.dumps({"error": "; ".join(notes)}))
        return 1
    acc = out.pop("accuracy")
    import os
    result = {"name": "label", "load_average_1min": os.getloadavg()[0], "cpus": os.cpu_count(), "source": out.pop("source"), **acc,
              "frames_per_s": out.pop("frames_per_s"), **out,
              "goals": {"marker_error_rms_mm": 0.3, "identity_swaps": 0, "frames_per_s": 200},
              "calibration": "sim truth intrinsics/extrinsics/depth; marker colours fitted on "
                             "truth-labelled pixels", "notes": notes}
    print(json.dumps(result, indent=None if args.json else 2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
