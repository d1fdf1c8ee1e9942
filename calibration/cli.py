"""`tdcr calibrate ...`: compute calibration sections and keep them in one calibration file.

Every step reads the calibration file named by --cal (creating it with --rig-id if missing),
replaces its own section, and writes the file back atomically, so a rig's calibration is built
up step by step (intrinsics first: the other steps need them) and re-checked any day.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from tdcr.calibration_file import (
    Calibration, CalibrationError, load_calibration, new_calibration, save_calibration,
)

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------- helpers

def _board_args(p: argparse.ArgumentParser, kind: str = "charuco") -> None:
    g = p.add_argument_group("board")
    g.add_argument("--board", choices=("chessboard", "charuco"), default=kind,
                   help=f"target kind (default {kind})")
    g.add_argument("--cols", type=int, default=None,
                   help="chessboard: inner corners across (default 9); charuco: squares across (default 7)")
    g.add_argument("--rows", type=int, default=None,
                   help="chessboard: inner corners down (default 6); charuco: squares down (default 5)")
    g.add_argument("--square", type=float, default=None, help="square size, m (default 0.025 / 0.03)")
    g.add_argument("--marker", type=float, default=0.022, help="ChArUco marker size, m (default 0.022)")
    g.add_argument("--dict", default="5X5_100", help="ChArUco ArUco dictionary (default 5X5_100)")


def _board(a: argparse.Namespace):
    from calibration.boards import BoardSpec

    chess = a.board == "chessboard"
    return BoardSpec(kind=a.board, cols=a.cols or (9 if chess else 7), rows=a.rows or (6 if chess else 5),
                     square_m=a.square or (0.025 if chess else 0.03), marker_m=a.marker,
                     dictionary=a.dict)


def _cal_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cal", required=True, type=Path,
                   help="calibration file to update (created when missing)")
    p.add_argument("--rig-id", default=None, help="rig id for a new calibration file")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _open_cal(a: argparse.Namespace) -> Calibration:
    if a.cal.exists():
        cal = load_calibration(a.cal)
        if a.rig_id and a.rig_id != cal.rig_id:
            raise CalibrationError(f"{a.cal}: belongs to rig {cal.rig_id!r}, not {a.rig_id!r}")
        return cal
    if not a.rig_id:
        raise CalibrationError(f"{a.cal}: does not exist; pass --rig-id to start a new calibration")
    return new_calibration(a.rig_id)


def _store(a: argparse.Namespace, cal: Calibration, figures: dict, **sections) -> int:
    from tdcr.clock import HostClock

    errors = {**cal.errors, **figures}
    out = replace(cal, errors=errors, created_ns=HostClock().now_ns(), **sections)
    save_calibration(out, a.cal)
    for name, sec in sections.items():
        log.info("%s: %s", name, sec)
    print(json.dumps({"calibration": str(a.cal), "id": out.id, **{k: figures[k] for k in figures}},
                     indent=2, default=float))
    return 0


def _read_pairs(folder: Path) -> list[tuple[str, np.ndarray, np.ndarray | None]]:
    """Colour images with optional aligned depth beside them: NAME.png + NAME.depth.png (16-bit)."""
    import cv2

    from calibration.intrinsics import IMAGE_SUFFIXES

    if not folder.is_dir():
        raise CalibrationError(f"{folder}: not a folder")
    out = []
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in IMAGE_SUFFIXES or p.stem.endswith(".depth"):
            continue
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise CalibrationError(f"{p}: cannot read image")
        dpath = p.with_name(p.stem + ".depth.png")
        depth = None
        if dpath.exists():
            depth = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
            if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
                raise CalibrationError(f"{dpath}: depth must be a single-channel 16-bit PNG")
        out.append((p.name, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth))
    if not out:
        raise CalibrationError(f"{folder}: no images")
    return out


def _source_args(p: argparse.ArgumentParser, what: str, frames: int) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--images", type=Path, help=f"folder of {what}")
    g.add_argument("--camera", choices=("realsense",), help="live frames from the camera instead")
    p.add_argument("--serial", default=None, help="camera serial (default: the only one connected)")
    p.add_argument("--frames", type=int, default=frames, help=f"live frames to use (default {frames})")


def _frames(a: argparse.Namespace, spec=None, static: bool = True):
    """(name, RGB image, depth or None, depth unit or None) from the folder or the live camera."""
    if a.images is not None:
        return [(n, img, d, None) for n, img, d in _read_pairs(a.images)]
    from calibration.live import collect_frames, open_camera

    cam = open_camera(a.camera, a.serial)
    cam.open()
    try:
        got = collect_frames(cam, a.frames, spec, static=static, progress=not a.no_progress)
        unit = float(cam.depth_scale())
    finally:
        cam.close()
    return [(f"frame{f.frame_number}", f.color, f.depth, unit) for f, _ in got]


def _matrix_file(path: Path, what: str) -> np.ndarray:
    try:
        doc = json.loads(path.read_text())
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read {what}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{path}: not valid JSON at byte offset {exc.pos}") from None
    m = np.asarray(doc.get(what) if isinstance(doc, dict) else doc, dtype=float)
    if m.shape != (4, 4):
        raise CalibrationError(f"{path}: {what} must be a 4x4 matrix (metres), got shape {m.shape}")
    return m


def _csv(path: Path, columns: list[str]) -> np.ndarray:
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read: {exc.strerror}") from None
    if not rows:
        raise CalibrationError(f"{path}: no rows")
    missing = [c for c in columns if c not in rows[0]]
    if missing:
        raise CalibrationError(f"{path}: missing column(s) {missing} (have {list(rows[0])})")
    out = np.empty((len(rows), len(columns)))
    for i, r in enumerate(rows):
        for j, c in enumerate(columns):
            try:
                out[i, j] = float(r[c])
            except (TypeError, ValueError):
                raise CalibrationError(f"{path}: line {i + 2}, column {c!r}: not a number: {r[c]!r}") from None
    return out


# ------------------------------------------------------------------------------------- steps

def cmd_intrinsics(a: argparse.Namespace) -> int:
    from calibration.intrinsics import IntrinsicsConfig, intrinsics_from_folder

    from calibration.intrinsics import calibrate_views, detect_views, factory_intrinsics

    cal = _open_cal(a)
    if a.factory:
        if a.camera is None:
            raise CalibrationError("--factory reads the device: give --camera")
        from calibration.live import open_camera

        cam = open_camera(a.camera, a.serial)
        cam.open()
        try:
            intr = factory_intrinsics(cam)
        finally:
            cam.close()
        return _store(a, cal, {"intrinsics_source": "factory"}, intrinsics=intr)
    cfg = IntrinsicsConfig(max_rms_px=a.max_rms, min_views=a.min_views, fix_k3=a.fix_k3)
    spec = _board(a)
    if a.images is not None:
        intr = intrinsics_from_folder(a.images, spec, cfg, progress=not a.no_progress)
    else:
        frames = _frames(a, spec, static=False)
        views, size, _ = detect_views(((n, img) for n, img, _, _ in frames), spec, False)
        intr = calibrate_views(views, size, spec.kind, cfg)
    figs = {"reproj_rms_px": intr.rms_px, "intrinsics_views": intr.n_views,
            "intrinsics_rejected_views": list(intr.rejected_views)}
    return _store(a, cal, figs, intrinsics=intr)


def cmd_extrinsics(a: argparse.Namespace) -> int:
    from calibration.extrinsics import ExtrinsicsConfig, extrinsics_from_board

    cal = _open_cal(a)
    intr = cal.require("intrinsics")
    spec = _board(a)
    det = spec.detector()
    dets = [d for d in (det.detect(img) for _, img, _, _ in _frames(a, spec)) if d is not None]
    if not dets:
        raise CalibrationError(f"{a.images or a.camera}: the board was not found in any image")
    ext = extrinsics_from_board(dets, intr, _matrix_file(a.board_pose, "base_T_board"),
                                ExtrinsicsConfig(max_rms_px=a.max_rms))
    return _store(a, cal, {"extrinsic_residual_px": ext.residual_px,
                           "board_ambiguity_ratio": ext.ambiguity_ratio}, extrinsics=ext)


def cmd_extrinsics_markers(a: argparse.Namespace) -> int:
    from calibration.extrinsics import extrinsics_from_markers

    cal = _open_cal(a)
    pts = _csv(a.points, ["cam_x", "cam_y", "cam_z", "base_x", "base_y", "base_z"])
    ext = extrinsics_from_markers(pts[:, :3], pts[:, 3:], a.max_residual)
    return _store(a, cal, {"extrinsic_residual_m": ext.residual_m, "extrinsic_points": len(pts)},
                  extrinsics=ext)


def cmd_depth(a: argparse.Namespace) -> int:
    from calibration.depth import calibrate_depth
    from calibration.extrinsics import board_pose

    cal = _open_cal(a)
    intr = cal.require("intrinsics")
    spec = _board(a)
    det = spec.detector()
    views = []
    unit = a.depth_unit
    for name, img, depth, dev_unit in _frames(a, spec):
        unit = dev_unit or unit
        if depth is None:
            continue
        d = det.detect(img)
        if d is None:
            log.info("%s: board not found", name)
            continue
        views.append((depth, board_pose(d, intr).camera_T_board, d.image_points))
    if not views:
        raise CalibrationError(f"{a.images or a.camera}: no colour image with depth (NAME.depth.png) "
                               "shows the board")
    dcal, figs = calibrate_depth(views, unit, spec, intr)
    return _store(a, cal, figs, depth=dcal)


def cmd_encoders(a: argparse.Namespace) -> int:
    from calibration.encoders import fit_encoders, from_mechanism

    cal = _open_cal(a)
    if a.mechanism:
        cpt, gear, radius = a.mechanism
        sign = tuple(int(s) for s in a.sign.split(","))
        enc = from_mechanism(cpt, gear, radius, sign)
        return _store(a, cal, {}, encoders=enc)
    if not a.samples:
        raise CalibrationError("encoders: give --samples CSV or --mechanism CPT GEAR RADIUS")
    data = _csv(a.samples, [f"counts{i}" for i in range(1, 5)] + [f"q{i}" for i in range(1, 5)])
    straight = _csv(a.straight, [f"counts{i}" for i in range(1, 5)]) if a.straight else None
    enc, figs = fit_encoders(data[:, :4], data[:, 4:], straight)
    return _store(a, cal, figs, encoders=enc)


def cmd_clock(a: argparse.Namespace) -> int:
    from calibration.clock import fit_clock

    cal = _open_cal(a)
    rows = _csv(a.exchanges, ["host_send_ns", "host_recv_ns", "mcu_time_us"]).astype(np.int64)
    clk, figs = fit_clock([tuple(r) for r in rows])
    return _store(a, cal, figs, clock=clk)


def cmd_markers(a: argparse.Namespace) -> int:
    from calibration.markers import fit_marker_colours

    cal = _open_cal(a)
    intr, ext = cal.require("intrinsics"), cal.require("extrinsics")
    try:
        robot = json.loads(a.robot.read_text())
        marker_s, radius = robot["marker_s"], float(robot["marker_radius"])
    except OSError as exc:
        raise CalibrationError(f"{a.robot}: cannot read: {exc.strerror}") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise CalibrationError(f"{a.robot}: robot description needs 'marker_s' and 'marker_radius' ({exc})") from None
    frames = [img for _, img, _, _ in _frames(a)]
    mk = fit_marker_colours(frames, intr, ext.camera_T_base(), marker_s, radius)
    return _store(a, cal, {f"marker_{k}": v for k, v in mk.separation.items()}, markers=mk)


def cmd_sim(a: argparse.Namespace) -> int:
    from calibration.sim import SimCalibrationConfig, calibrate_simulated_rig, calibration_errors

    world_cfg = simulated_world_config(a.seed, a.perturb)
    cfg = SimCalibrationConfig(seed=a.seed, rig_id=a.rig_id or "sim", progress=not a.no_progress,
                               through_driver=not a.direct)
    cal = calibrate_simulated_rig(world_cfg, a.out, cfg)
    errs = calibration_errors(cal, world_cfg)
    print(json.dumps({"calibration": str(a.out), "id": cal.id, "vs_truth": errs}, indent=2))
    return 0


def simulated_world_config(seed: int = 0, perturb: bool = False) -> Any:
    """The simulated rig's world config, its camera perturbed around the nominal (by seed), so
    the calibration has something to find."""
    from sim.camera import SimCamera
    from sim.world import WorldConfig

    cam = SimCamera()
    if perturb:
        cam = cam.perturbed(np.random.default_rng([seed, 5]))
    return WorldConfig(camera=cam, seed=seed)


def cmd_check(a: argparse.Namespace) -> int:
    """Today's frames of the mounted board against the stored calibration; writes nothing."""
    from calibration.depth import calibrate_depth
    from calibration.extrinsics import ExtrinsicsConfig, board_pose, extrinsics_from_board, pose_difference

    cal = load_calibration(a.cal)
    intr, ext = cal.require("intrinsics"), cal.require("extrinsics")
    spec = _board(a)
    det = spec.detector()
    frames = _frames(a, spec)
    found = [(d, depth, unit) for d, (_, img, depth, unit) in
             ((det.detect(f[1]), f) for f in frames) if d is not None]
    if not found:
        raise CalibrationError(f"{a.images or a.camera}: the board was not found in any image")
    dets = [d for d, _, _ in found]
    now = extrinsics_from_board(dets, intr, _matrix_file(a.board_pose, "base_T_board"), ExtrinsicsConfig())
    dt, dr = pose_difference(now.matrix(), ext.matrix())
    report = {"calibration": str(a.cal), "id": cal.id, "extrinsic_shift_mm": dt * 1e3,
              "extrinsic_rotation_deg": dr, "board_reproj_rms_px": now.residual_px}
    ok = dt * 1e3 <= a.max_mm and dr <= a.max_deg and now.residual_px <= a.max_rms
    with_depth = [(depth, board_pose(d, intr).camera_T_board, d.image_points, unit)
                  for d, depth, unit in found if depth is not None]
    if with_depth and cal.depth is not None:
        unit = with_depth[0][3] or a.depth_unit
        dcal, _ = calibrate_depth([v[:3] for v in with_depth], unit, spec, intr)
        report["depth_bias_change_mm"] = (dcal.depth_bias_m - cal.depth.depth_bias_m) * 1e3
        ok &= abs(report["depth_bias_change_mm"]) <= a.max_bias_mm
    report["ok"] = bool(ok)
    print(json.dumps(report, indent=2))
    if not ok:
        print(f"tdcr calibrate check: {a.cal} no longer fits this rig (limits {a.max_mm} mm, "
              f"{a.max_deg} deg, {a.max_bias_mm} mm depth); recalibrate", file=sys.stderr)
    return 0 if ok else 1


def cmd_show(a: argparse.Namespace) -> int:
    cal = load_calibration(a.file)
    sys.stdout.write(cal.to_json().decode())
    return 0


# ------------------------------------------------------------------------------------- main

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tdcr calibrate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="step", required=True, metavar="STEP")

    p = sub.add_parser("intrinsics", help="colour intrinsics from board images, or the device's own")
    _source_args(p, "board images", 20)
    p.add_argument("--factory", action="store_true", help="with --camera: store the device's factory intrinsics")
    _board_args(p, "chessboard")
    p.add_argument("--max-rms", type=float, default=1.0, help="refuse above this RMS error, px")
    p.add_argument("--min-views", type=int, default=6)
    p.add_argument("--fix-k3", action="store_true", help="do not fit k3 (narrow lenses, few views)")
    _cal_args(p)
    p.set_defaults(func=cmd_intrinsics)

    p = sub.add_parser("extrinsics", help="base_T_camera from a board at a known pose on the base")
    _source_args(p, "frames of the mounted board", 5)
    p.add_argument("--board-pose", required=True, type=Path,
                   help="JSON file with base_T_board (4x4, m): the fixture's pose on the base")
    _board_args(p)
    p.add_argument("--max-rms", type=float, default=1.0)
    _cal_args(p)
    p.set_defaults(func=cmd_extrinsics)

    p = sub.add_parser("extrinsics-markers",
                       help="base_T_camera from markers at known positions (rigid fit, Kabsch)")
    p.add_argument("--points", required=True, type=Path,
                   help="CSV: cam_x, cam_y, cam_z (seen by the camera), base_x, base_y, base_z (known), m; "
                        "not all on one line (the straight robot alone leaves its roll open)")
    p.add_argument("--max-residual", type=float, default=0.003, help="refuse above this RMS, m")
    _cal_args(p)
    p.set_defaults(func=cmd_extrinsics_markers)

    p = sub.add_parser("depth", help="depth bias (and scale) against the board plane")
    _source_args(p, "NAME.png colour + NAME.depth.png aligned 16-bit depth", 5)
    p.add_argument("--depth-unit", type=float, default=1e-4,
                   help="metres per depth unit of a folder's depth PNGs (default 1e-4; live: the device's)")
    _board_args(p)
    _cal_args(p)
    p.set_defaults(func=cmd_depth)

    p = sub.add_parser("encoders", help="encoder zero, sign and counts per metre")
    p.add_argument("--samples", type=Path, help="CSV: counts1..counts4, q1..q4 (measured, m)")
    p.add_argument("--straight", type=Path, help="CSV: counts1..counts4 read with the robot straight")
    p.add_argument("--mechanism", type=float, nargs=3, metavar=("COUNTS_PER_TURN", "GEAR", "SPOOL_RADIUS_M"))
    p.add_argument("--sign", default="1,1,1,1", help="with --mechanism: sign per tendon")
    _cal_args(p)
    p.set_defaults(func=cmd_encoders)

    p = sub.add_parser("clock", help="MCU-to-host clock model from a ping/pong log")
    p.add_argument("--exchanges", required=True, type=Path,
                   help="CSV: host_send_ns, host_recv_ns, mcu_time_us")
    _cal_args(p)
    p.set_defaults(func=cmd_clock)

    p = sub.add_parser("markers", help="marker colour model from frames of the straight robot")
    _source_args(p, "frames of the straight robot", 3)
    p.add_argument("--robot", required=True, type=Path, help="robot description JSON (marker_s, marker_radius)")
    _cal_args(p)
    p.set_defaults(func=cmd_markers)

    p = sub.add_parser("sim", help="calibrate the simulated rig end to end (against its hidden truth)")
    p.add_argument("--out", required=True, type=Path, help="calibration file to write")
    p.add_argument("--seed", type=int, default=0, help="world seed (as `tdcr capture --seed`)")
    p.add_argument("--perturb", action="store_true",
                   help="perturb the simulated camera (intrinsics, pose, depth bias) by the seed; "
                        "off by default so the result matches the world `tdcr capture` records")
    p.add_argument("--direct", action="store_true",
                   help="render the views directly (default: through the fake D435 and the RealSense driver)")
    p.add_argument("--rig-id", default="sim")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("check", help="the day's check: mounted-board frames against the stored "
                                     "calibration (exit 1 when it no longer fits); writes nothing")
    _source_args(p, "frames of the mounted board (depth PNGs optional)", 5)
    p.add_argument("--board-pose", required=True, type=Path, help="JSON file with base_T_board (4x4, m)")
    _board_args(p)
    p.add_argument("--cal", required=True, type=Path, help="calibration file to check")
    p.add_argument("--max-mm", type=float, default=1.0, help="camera shift limit, mm (default 1)")
    p.add_argument("--max-deg", type=float, default=0.2, help="camera rotation limit, deg (default 0.2)")
    p.add_argument("--max-rms", type=float, default=1.0, help="board reprojection limit, px (default 1)")
    p.add_argument("--max-bias-mm", type=float, default=0.5, help="depth bias change limit, mm (default 0.5)")
    p.add_argument("--depth-unit", type=float, default=1e-4,
                   help="metres per unit of a folder's depth PNGs (default 1e-4)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("show", help="validate and print a calibration file")
    p.add_argument("file", type=Path)
    p.set_defaults(func=cmd_show)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CalibrationError as exc:
        print(f"tdcr calibrate {args.step}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
