"""`tdcr capture`: record one session (motion program + RGB-D + tendons) to MCAP.

Prints the recording's path on stdout (a one-line summary on stderr). Ctrl-C or SIGTERM ends the
session cleanly. Exit status: 0 recorded to the end (or stopped by a signal), 3 ended early but
cleanly (device lost, controller in e-stop, disk nearly full: the file is valid), 1 could not
record (the message says why), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading

from capture.daemon import CaptureError, SessionConfig, record
from capture.session.config import MAX_FAST_FACTOR, MIN_FAST_FACTOR

log = logging.getLogger(__name__)

EARLY = ("camera lost", "controller lost", "controller in e-stop", "disk nearly full", "error")


def _fast_factor(text: str) -> float:
    """--fast FACTOR: an explicit factor is checked here (no factor is the default, 0.0)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and MIN_FAST_FACTOR <= v <= MAX_FAST_FACTOR):
        raise argparse.ArgumentTypeError(f"FACTOR must be between {MIN_FAST_FACTOR:g} and "
                                         f"{MAX_FAST_FACTOR:g} (x real time), got {text}")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tdcr capture", description=__doc__.split("\n\n")[0],
                                 epilog="example: tdcr capture --rig fake --program programs/cycles.yaml "
                                        "--load fe1 --out recordings/ --fast",
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--rig", default="fake", help="'fake' (the simulated rig) or a rig.yaml")
    ap.add_argument("--program", default="programs/cycles.yaml", help="motion program (YAML)")
    ap.add_argument("--load", default="free", help="load condition: free, fe1, fe2, fe3")
    ap.add_argument("--out", default="recordings", help="folder for the recording")
    ap.add_argument("--duration", type=float, default=None,
                    help="seconds to record (default: the program's duration + 0.5 s)")
    ap.add_argument("--operator", default="", help="who ran the session (metadata)")
    ap.add_argument("--note", default="", help="free text for the metadata")
    ap.add_argument("--fast", nargs="?", type=_fast_factor, const=0.0, default=None, metavar="FACTOR",
                    help="simulated rig only: run the world and every clock up to FACTOR x faster "
                         "than real time; the clock waits for the renderer and the encoder, so no "
                         "frame is lost (no FACTOR: 8)")
    ap.add_argument("--calibration", default=None,
                    help="calibration.json to embed (default: the rig's; for --rig fake the "
                         "simulator's truth, marked as such)")
    ap.add_argument("--color-format", choices=("jpeg", "raw"), default="jpeg")
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                    help="MCAP chunk compression")
    ap.add_argument("--zstd-level", type=int, default=1,
                    help="1: half the CPU of 3 for ~12%% bigger files; 19: smallest, slow")
    ap.add_argument("--fps", type=int, default=30, choices=(6, 15, 30, 60))
    ap.add_argument("--session-name", default=None, help="file name without .mcap "
                                                         "(default: <UTC time>_<load>_<program>)")
    ap.add_argument("--min-free-mb", type=float, default=1024.0,
                    help="stop cleanly when the disk has less than this free")
    ap.add_argument("--device-timeout", type=float, default=10.0,
                    help="seconds a camera or controller may be gone before the session ends")
    ap.add_argument("--no-status", action="store_true", help="no live status line")
    ap.add_argument("--seed", type=int, default=0, help="simulated rig: noise seed")
    return ap


def config_from_args(args: argparse.Namespace) -> SessionConfig:
    return SessionConfig(rig=args.rig, program=args.program, load=args.load, out_dir=args.out,
                         duration_s=args.duration, operator=args.operator, note=args.note,
                         fast=args.fast is not None, fast_factor=args.fast or 0.0,
                         calibration=args.calibration, color_format=args.color_format,
                         jpeg_quality=args.jpeg_quality, compression=args.compression,
                         zstd_level=args.zstd_level, fps=args.fps, session_name=args.session_name,
                         min_free_mb=args.min_free_mb, device_timeout_s=args.device_timeout,
                         status=not args.no_status, seed=args.seed)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args).check()
    except CaptureError as exc:
        print(f"tdcr capture: {exc}", file=sys.stderr)
        return 2
    # record() handles SIGINT/SIGTERM while it runs and restores the handlers it found: these,
    # so a signal just after the session has finished (file complete) does not kill the process
    # with 143 before it has said so; the session's own exit status stands
    late: list[str] = []
    main_thread = threading.current_thread() is threading.main_thread()
    old = {sig: signal.signal(sig, lambda signum, _f: late.append(signal.Signals(signum).name))
           for sig in (signal.SIGINT, signal.SIGTERM)} if main_thread else {}
    try:
        try:
            summary = record(cfg, handle_signals=True)
        except (CaptureError, ValueError, RuntimeError, OSError, ImportError) as exc:
            # ProgramError, RigError, CalibrationError, ConfigError are ValueErrors; device errors
            # RuntimeErrors: all carry a message naming the file/field/device
            print(f"tdcr capture: {exc}", file=sys.stderr)
            return 1
        print(summary.path)
        print(summary.line(), file=sys.stderr)
        if late:
            log.info("%s after the session had ended: exiting as it ended", late[0])
        return 3 if summary.stop_reason.startswith(EARLY) else 0
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
