"""`tdcr rig check`: is the rig ready for a session? A table of checks, the fix for each failure.

Opens the rig as `tdcr capture` does (capture.rig.make_rig), streams for a few seconds and judges
what the devices and files say. Exit status: 0 every check passed, 1 some check failed (or the
rig could not be opened: that is the first failed check), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

log = logging.getLogger(__name__)

PROTOCOL_MAJOR = 1
ESTOP, FAULT, WATCHDOG = 1 << 0, 1 << 1, 1 << 7


@dataclass(frozen=True)
class CheckConfig:
    rig: str = "fake"
    calibration: str | None = None        # calibration.json to check (default: the rig's)
    stream_s: float = 3.0                 # how long the devices stream (the clock fit's drift
                                          # needs 2 s of streaming exchanges)
    max_stream_s: float = 6.0             # ... and on, up to this long, while the clock fit has fewer
                                          # than min_clock_exchanges (a loaded host keeps fewer)
    fps: int = 30
    report_hz: float = 500.0
    rate_tolerance: float = 0.05          # camera fps within 5 %, encoder rate within 1 %
    max_clock_residual_s: float = 0.5e-3
    min_clock_exchanges: int = 6          # fewer: the fit is offset-only (capture/motors/clock_sync.py)
    max_calibration_age_days: float = 30.0
    out_dir: str = "recordings"
    program_s: float = 60.0               # the session to come: disk space for this long
    bytes_per_s: float = 4e6              # a recording's rate (640x480 jpeg + zstd depth at 30 fps)
    min_free_mb: float = 1024.0           # what `tdcr capture` keeps free


@dataclass
class Check:
    name: str
    ok: bool
    detail: str
    fix: str = ""


def _camera_info(camera: Any) -> dict[str, str]:
    """Name, serial, firmware and USB link of the open camera (librealsense's camera_info of the
    device the RealSenseCamera streams from; empty strings where it has none)."""
    import pyrealsense2 as rs

    stream = getattr(camera, "_info", None)        # RealSenseCamera's open stream (.dev: rs.device)
    dev = getattr(stream, "dev", None)
    out = {}
    for key, info in (("name", rs.camera_info.name), ("serial", rs.camera_info.serial_number),
                      ("firmware", rs.camera_info.firmware_version),
                      ("usb", rs.camera_info.usb_type_descriptor)):
        try:
            out[key] = dev.get_info(info) if dev is not None and dev.supports(info) else ""
        except RuntimeError:
            out[key] = ""
    return out


def camera_checks(rig: Any, cfg: CheckConfig, frames: list, drops: int) -> list[Check]:
    info = _camera_info(rig.camera)
    checks = [Check("camera found", bool(info.get("serial")),
                    f"{info.get('name') or '?'} serial {info.get('serial') or '?'} firmware {info.get('firmware') or '?'}",
                    "plug the D435 in; `rs-enumerate-devices` must list it (udev rules: docs/rig-setup.md)")]
    usb = info.get("usb", "")
    checks.append(Check("camera USB 3 link", usb == "" or usb.startswith("3"),
                        f"USB {usb or 'type not reported'}",
                        "use a USB 3 port and cable (blue port, short cable): on USB 2 the D435 cannot "
                        "stream 640x480 depth and colour at 30 fps"))
    n = len(frames)
    span_s = (frames[-1].timestamp_ns - frames[0].timestamp_ns) * 1e-9 if n > 1 else 0.0
    fps = (n - 1 + drops) / span_s if span_s > 0 else 0.0          # frames exposed per second
    ok = n > 1 and abs(fps - cfg.fps) <= cfg.rate_tolerance * cfg.fps and drops == 0
    checks.append(Check("camera streams at rate", ok, f"{n} frames over {span_s:.1f} s at {fps:.1f} fps "
                        f"(want {cfg.fps}), {drops} dropped",
                        "close other programs using the camera, check the USB link and the host's load "
                        "(`tdcr capture` records what streams here)"))
    aligned = bool(frames) and all(f.depth.shape[:2] == f.color.shape[:2] for f in frames[-5:])
    checks.append(Check("depth aligned to colour", aligned,
                        "depth and colour images share the colour camera's grid" if aligned else
                        "depth and colour images differ in size",
                        "the driver aligns depth to colour (capture/cameras/align.py): check the camera config"))
    return checks


def controller_checks(rig: Any, cfg: CheckConfig, samples: list, lost: int, crc: int) -> list[Check]:
    drv = rig.controller
    info = drv.info
    checks = []
    if info is None:
        checks.append(Check("controller handshake", False, "no INFO from the controller",
                            "flash firmware/tdcr_controller (firmware/README.md) and check the port"))
        return checks
    dev = bytes(info.device_id).rstrip(b"\0").decode(errors="replace")
    fw = f"{info.firmware >> 16}.{(info.firmware >> 8) & 0xFF}.{info.firmware & 0xFF}"
    checks.append(Check("controller handshake", info.major == PROTOCOL_MAJOR,
                        f"protocol {info.major}.{info.minor}, firmware {fw}, device {dev!r}",
                        f"flash a firmware speaking protocol {PROTOCOL_MAJOR}.x (firmware/tdcr_controller)"))
    mcu = [s.mcu_time_us for s in samples]
    span = (mcu[-1] - mcu[0]) * 1e-6 if len(mcu) > 1 else 0.0
    rate = (len(mcu) - 1 + lost) / span if span > 0 else 0.0         # reports sampled per second
    ok = abs(rate - cfg.report_hz) <= 0.01 * cfg.report_hz and lost == 0 and crc == 0
    checks.append(Check("encoder reports", ok, f"{len(samples)} reports at {rate:.1f} Hz (want "
                        f"{cfg.report_hz:g}), {lost} lost, {crc} CRC errors",
                        "a direct USB port (no hub), a short cable; on a UART: 1 Mbaud "
                        "(docs/serial-protocol.md)"))
    model = drv.clock_model()
    res = float(model.residual_ns) * 1e-9
    checks.append(Check("controller clock fit", model.n_samples >= cfg.min_clock_exchanges
                        and res <= cfg.max_clock_residual_s,
                        f"residual {res * 1e3:.3f} ms over {model.n_samples} exchanges, drift "
                        f"{model.drift_ppm:.1f} ppm",
                        "stream longer (--seconds); the firmware must stamp PING on reception and "
                        "answer at once; a loaded host or a USB hub adds delay"))
    status = samples[-1].status if samples else 0
    latched = [n for bit, n in ((ESTOP, "ESTOP"), (FAULT, "FAULT"), (WATCHDOG, "WATCHDOG")) if status & bit]
    checks.append(Check("e-stop and faults clear", not latched,
                        "none latched" if not latched else "latched: " + ", ".join(latched),
                        "release the e-stop button, find the cause (jammed pulley, loose tendon), then "
                        "clear it: the driver's clear() (SerialController.clear) or a power cycle"))
    return checks


def calibration_checks(rig: Any, cfg: CheckConfig) -> list[Check]:
    from tdcr.calibration_file import CalibrationError, load_calibration

    src = rig.calibration_source
    if rig.kind == "fake" and src == "simulator truth":
        return [Check("calibration", True, "simulator truth (the simulated rig)")]
    if src in ("none", "", None):
        return [Check("calibration", False, "the rig has no calibration file",
                      "calibrate (docs/calibration.md) and name the file in rig.yaml `calibration:`")]
    try:
        cal = load_calibration(src)
    except (CalibrationError, OSError, ValueError) as exc:
        return [Check("calibration", False, str(exc), "recalibrate: docs/calibration.md")]
    checks = [Check("calibration matches the rig", cal.rig_id == rig.rig_id,
                    f"{src}: rig {cal.rig_id!r}, this rig {rig.rig_id!r}",
                    "use this rig's calibration (rig.yaml `calibration:`), or recalibrate")]
    age_d = (time.time_ns() - cal.created_ns) / 86400e9
    checks.append(Check("calibration age", age_d <= cfg.max_calibration_age_days,
                        f"{age_d:.1f} days old (limit {cfg.max_calibration_age_days:g})",
                        "run `tdcr calibrate check` with the board mounted; recalibrate what it flags"))
    return checks


def marker_check(rig: Any, frames: list, samples: list) -> Check:
    """The five markers seen with the calibration's colour model: blobs of the mask in the last
    frames, on the robot as it stands (straight: tendons at zero)."""
    import cv2
    import numpy as np

    from tdcr.calibration_file import Calibration, CalibrationError

    want = len(rig.robot.get("marker_s") or ())
    fix = ("straighten the robot (tendons at zero), light it evenly, keep marker colours out of the "
           "background, then `tdcr calibrate markers` (docs/rig-setup.md)")
    try:
        cal = Calibration.from_json(rig.calibration_json, rig.calibration_source) if rig.calibration_json else None
    except CalibrationError as exc:
        return Check("markers visible", False, str(exc), fix)
    if cal is None or cal.markers is None:
        return Check("markers visible", False, "the calibration has no marker colour model",
                     "run `tdcr calibrate markers` on the straight robot (docs/calibration.md)")
    kernel = np.ones((3, 3), np.uint8)
    seen = []
    for f in frames[-5:]:
        mask = cv2.morphologyEx(cal.markers.mask(f.color).astype(np.uint8), cv2.MORPH_CLOSE, kernel)
        n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        seen.append(int(np.sum(stats[1:, cv2.CC_STAT_AREA] >= 8)))
    blobs = int(np.median(seen)) if seen else 0
    bend = max((float(np.abs(s.q).max()) for s in samples[-1:]), default=float("nan"))
    return Check("markers visible", blobs == want,
                 f"{blobs} marker-coloured blobs of {want} markers (tendons within {bend * 1e3:.1f} mm of zero)",
                 fix)


def disk_check(cfg: CheckConfig) -> Check:
    out = Path(cfg.out_dir)
    probe = out if out.exists() else out.parent if out.parent.exists() else Path(".")
    free = shutil.disk_usage(probe).free
    need = cfg.program_s * cfg.bytes_per_s + cfg.min_free_mb * 1e6
    return Check("disk space", free >= need, f"{free / 1e9:.1f} GB free in {probe}, need {need / 1e9:.2f} GB "
                 f"({cfg.program_s:g} s of recording + {cfg.min_free_mb:g} MB kept free)",
                 "free space or record elsewhere (--out)")


def run_checks(cfg: CheckConfig, before_open: Callable[[Any], None] | None = None,
               after_open: Callable[[Any], None] | None = None) -> list[Check]:
    """Open the rig, stream cfg.stream_s seconds (on, up to cfg.max_stream_s, while the clock fit
    lacks exchanges), judge. `before_open(rig)` / `after_open(rig)` run around opening the
    devices (tests put faults into the simulated rig there)."""
    from capture.daemon import SessionConfig
    from capture.rig import make_rig

    try:
        rig = make_rig(SessionConfig(rig=cfg.rig, fps=cfg.fps, calibration=cfg.calibration))
    except (ValueError, OSError) as exc:
        return [Check("rig file", False, str(exc), "fix the file or field named (docs/rig-setup.md)")]
    checks: list[Check] = []
    try:
        if before_open is not None:
            before_open(rig)
        try:
            rig.open()
        except Exception as exc:     # a device that cannot be opened: say which and stop here
            return [Check("devices open", False, str(exc),
                          "check the cables, the port in rig.yaml and the permissions (docs/rig-setup.md)"),
                    disk_check(cfg)]
        if after_open is not None:
            after_open(rig)
        drv = rig.controller
        drv.drain()
        s0 = drv.stats
        frames = []
        t0 = time.monotonic()
        def streaming() -> bool:
            el = time.monotonic() - t0
            return el < cfg.stream_s or (el < max(cfg.stream_s, cfg.max_stream_s)
                                         and drv.clock_model().n_samples < cfg.min_clock_exchanges)
        while streaming():
            f = rig.camera.read(timeout_s=1.0)
            if f is not None:
                frames.append(f)
        samples = drv.drain()
        s1 = drv.stats
        drops = sum(f.dropped_before for f in frames[1:])
        checks += camera_checks(rig, cfg, frames, drops)
        checks += controller_checks(rig, cfg, samples, s1["lost_reports"] - s0["lost_reports"],
                                    s1["crc_errors"] - s0["crc_errors"])
        checks += calibration_checks(rig, cfg)
        checks.append(marker_check(rig, frames, samples))
    finally:
        rig.close()
    checks.append(disk_check(cfg))
    return checks


def format_table(checks: list[Check]) -> str:
    width = max(len(c.name) for c in checks)
    lines = []
    for c in checks:
        lines.append(f"{'ok  ' if c.ok else 'FAIL'}  {c.name:<{width}}  {c.detail}")
        if not c.ok and c.fix:
            lines.append(f"      {'':<{width}}  fix: {c.fix}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tdcr rig", description="rig bring-up tools")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check", help=__doc__.split("\n\n")[0],
                       description=__doc__.split("\n\n")[0],
                       epilog="example: tdcr rig check --rig rig.yaml",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    c.add_argument("--rig", default="fake", help="'fake' (the simulated rig) or a rig.yaml")
    c.add_argument("--calibration", default=None, help="calibration.json to check (default: the rig's)")
    c.add_argument("--seconds", type=float, default=3.0, help="how long the devices stream for the rate checks")
    c.add_argument("--fps", type=int, default=30, choices=(6, 15, 30, 60))
    c.add_argument("--out", default="recordings", help="where the session will record (disk space)")
    c.add_argument("--program-seconds", type=float, default=60.0, help="length of the session to come")
    c.add_argument("--max-calibration-age-days", type=float, default=30.0)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.seconds > 0:
        print("tdcr rig check: --seconds must be > 0", file=sys.stderr)
        return 2
    cfg = CheckConfig(rig=args.rig, calibration=args.calibration, stream_s=args.seconds, fps=args.fps, out_dir=args.out,
                      program_s=args.program_seconds, max_calibration_age_days=args.max_calibration_age_days)
    checks = run_checks(cfg)
    print(format_table(checks))
    failed = [c for c in checks if not c.ok]
    print(f"{len(checks) - len(failed)} of {len(checks)} checks passed" + (": the rig is ready" if not failed else ""),
          file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
