"""`tdcr estimate`: shape estimates from a trained run folder, offline or live on the rig.

Exit status: 0 done, 1 could not estimate (the message says why), 2 bad arguments, 130 Ctrl-C
during an offline run (no sidecar left behind).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from .errors import EstimateError

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="tdcr estimate", description="Estimate the robot's shape with a trained model: offline for "
        "recorded sessions (--recording) or live on the rig (--rig), to <session>.estimate.mcap and Rerun.",
        epilog="examples:\n  tdcr estimate --recording recordings/S.mcap --model runs/stnet-cpu\n"
               "  tdcr estimate --rig fake --model runs/stnet-cpu --program programs/cycles.yaml --record",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--recording", nargs="+", metavar="X.mcap", help="recorded session(s): offline mode")
    src.add_argument("--rig", help="'fake' (the simulated rig) or a rig.yaml: live mode")
    ap.add_argument("--model", required=True, help="run folder written by `tdcr train` (runs/NAME)")
    ap.add_argument("--device", default="cpu", help="torch device for the model (default: cpu)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads for the model (default 1: a batch of one frame gains nothing from "
                         "more, and on a busy machine they wait for each other)")
    ap.add_argument("--allow-calibration-mismatch", action="store_true",
                    help="estimate with a model trained on another calibration or rig (the crop is recomputed "
                         "from this session's camera)")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    off = ap.add_argument_group("offline (--recording)")
    off.add_argument("--out", default=None, help="sidecar path (one recording only; default: beside it); "
                                                 "live: folder of the recording (default recordings)")
    off.add_argument("--overwrite", action="store_true", help="replace an existing estimate sidecar")
    off.add_argument("--no-progress", action="store_true", help="no progress bar")
    live = ap.add_argument_group("live (--rig)")
    live.add_argument("--program", default="programs/cycles.yaml", help="motion program (YAML)")
    live.add_argument("--load", default="free", help="load condition: free, fe1, fe2, fe3")
    live.add_argument("--duration", type=float, default=None,
                      help="seconds (default: the program's duration + 0.5 s)")
    live.add_argument("--record", action="store_true",
                      help="keep the session as a normal recording plus its estimate sidecar")
    live.add_argument("--session-name", default=None, help="recording name without .mcap")
    live.add_argument("--fps", type=int, default=30, choices=(6, 15, 30, 60))
    live.add_argument("--fast", action="store_true", help="simulated rig only: faster than real time")
    live.add_argument("--seed", type=int, default=0, help="simulated rig: noise seed")
    live.add_argument("--render-in-process", action="store_true",
                      help="simulated rig: render the camera in this process (default: a child process, so "
                           "the renderer does not compete with the model for this process's time)")
    live.add_argument("--calibration", default=None,
                      help="calibration.json (default: the rig's; for --rig fake the simulator's truth); "
                           "it must be the one the model's dataset was recorded with")
    live.add_argument("--viewer", choices=("spawn", "web", "none"), default="spawn",
                      help="live Rerun view: spawn the viewer, serve the web viewer, or none")
    live.add_argument("--save-rrd", default=None, metavar="OUT.rrd", help="write the live view to an .rrd file")
    live.add_argument("--no-status", action="store_true", help="no live status line")
    return ap


def main(argv: list[str] | None = None, open_rig=None) -> int:
    """`open_rig`: how live mode opens the rig (training.estimate.live.OpenRig); the `tdcr` command
    passes the capture daemon's (tdcr_cli.estimate), training does not import capture."""
    args = build_parser().parse_args(argv)
    if args.rig and open_rig is None:
        print("tdcr estimate: live mode (--rig) opens the rig through the capture layer; run it as "
              "`tdcr estimate` (tdcr_cli.estimate)", file=sys.stderr)
        return 2
    if args.threads < 1:
        print("tdcr estimate: --threads must be >= 1", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print("tdcr estimate: --duration must be > 0", file=sys.stderr)
        return 2
    if args.recording and args.out and len(args.recording) > 1:
        print("tdcr estimate: --out names one sidecar; give one --recording", file=sys.stderr)
        return 2
    try:
        from .model import load_model, set_threads
        set_threads(args.threads)
        model = load_model(args.model, args.device)
        if args.recording:
            from .offline import estimate_recording
            summaries = []
            for rec in args.recording:
                s = estimate_recording(rec, model, args.out, allow_mismatch=args.allow_calibration_mismatch,
                                       overwrite=args.overwrite, progress=not args.no_progress)
                summaries.append(s)
                if not args.json:
                    print(s["sidecar"])
                print(f"{rec}: {s['estimates']} estimates of {s['frames']} frames "
                      f"({s['frames_without_history']} without a full history), {s['frames_per_s']:.1f} frames/s",
                      file=sys.stderr)
            if args.json:
                print(json.dumps(summaries if len(summaries) > 1 else summaries[0], indent=2))
            return 0
        from .live import LiveConfig, run_live
        cfg = LiveConfig(rig=args.rig, program=args.program, load=args.load, duration_s=args.duration,
                         record=args.record, out_dir=args.out or "recordings", session_name=args.session_name,
                         fps=args.fps, fast=args.fast, seed=args.seed, calibration=args.calibration,
                         render_process=not args.render_in_process,
                         allow_mismatch=args.allow_calibration_mismatch, viewer=args.viewer,
                         save_rrd=args.save_rrd, status=not args.no_status)
        s = run_live(cfg, model, open_rig)
        if args.json:
            print(json.dumps(s, indent=2))
        elif s.get("sidecar"):
            print(s["recording"])
            print(s["sidecar"])
        print(f"live: {s['estimates']} estimates ({s['estimate_hz']:.1f} Hz), {s['skipped_frames']} skipped, "
              f"{s['history_restarts']} history restarts, latency p95 {s['latency_p95_ms'] or 0:.0f} ms; "
              f"stop: {s['stop_reason']}", file=sys.stderr)
        return 0
    except (EstimateError, ValueError, RuntimeError, OSError) as exc:
        print(f"tdcr estimate: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("tdcr estimate: interrupted", file=sys.stderr)
        return 130
