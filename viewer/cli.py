"""`tdcr view`: open sessions in the Rerun viewer, or save/serve/screenshot them."""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import rerun as rr

from tdcr.recording import RecordingError
from viewer.blueprint import default_blueprint
from viewer.convert import log_session

log = logging.getLogger("tdcr.view")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tdcr view",
        description="Inspect rig sessions in the Rerun viewer: colour with 2D labels, depth, the robot in 3D "
        "(labels, and on the simulated rig the true backbone), tendon curves, tendon sync quality, camera clock residual, events. "
        "The labels sidecar (<session>.labels.mcap) and the estimates (<session>.estimate.mcap, "
        "tdcr estimate) are picked up automatically.",
    )
    p.add_argument("sessions", nargs="+", type=Path, help="raw session .mcap files")
    p.add_argument("--labels", type=Path, help="labels sidecar (only with one session; default: beside it)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--save", type=Path, metavar="OUT.rrd", help="write an .rrd file instead of opening the viewer")
    out.add_argument("--web", action="store_true", help="serve the web viewer on localhost and print its address")
    out.add_argument("--screenshot", type=Path, metavar="SHOT.png",
                     help="render the default view to a PNG (needs xvfb-run; uses software rendering)")
    p.add_argument("--start", type=float, default=0.0, metavar="S",
                   help="show from S seconds after the first frame (default 0)")
    p.add_argument("--end", type=float, default=None, metavar="S", help="show up to S seconds after the first frame")
    p.add_argument("--window-size", default="1400x900", help="screenshot size (default %(default)s)")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer port (default %(default)s)")
    p.add_argument("--grpc-port", type=int, default=9876, help="gRPC port the web viewer reads from (default %(default)s)")
    return p


def save_rrd(sessions: list[Path], out: Path, labels: Path | None = None, start_s: float = 0.0,
             end_s: float | None = None) -> list:
    """Write the sessions to `out` atomically; returns per-session ViewStats."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    rec = rr.RecordingStream("tdcr", make_default=True, make_thread_default=True)
    rec.save(str(tmp), default_blueprint=default_blueprint(_prefixes(sessions)))
    try:
        stats = _log_all(sessions, labels, start_s, end_s)
    finally:
        rec.flush()
        rec.disconnect()
    os.replace(tmp, out)
    return stats


def _prefixes(sessions: list[Path]) -> list[str]:
    return [""] if len(sessions) == 1 else [f"{s.name.removesuffix('.mcap')}/" for s in sessions]


def _log_all(sessions: list[Path], labels: Path | None, start_s: float = 0.0, end_s: float | None = None) -> list:
    stats = []
    for session, prefix in zip(sessions, _prefixes(sessions)):
        st = log_session(session, labels=labels, prefix=prefix, start_s=start_s, end_s=end_s)
        for note in st.notices:
            log.warning("%s", note)
        log.info("%s: %d frames, %d labelled, %d tendon samples, %d events",
                 session.name, st.frames, st.labelled_frames, st.tendon_samples, st.events)
        stats.append(st)
    return stats


def screenshot(rrd: Path, png: Path, window_size: str) -> None:
    xvfb = shutil.which("xvfb-run")
    if xvfb is None:
        raise RuntimeError("--screenshot needs xvfb-run (Debian: apt-get install xvfb mesa-vulkan-drivers)")
    rerun_bin = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    png.parent.mkdir(parents=True, exist_ok=True)
    cmd = [xvfb, "-a", "-s", "-screen 0 1920x1200x24", rerun_bin, str(rrd), "--screenshot-to", str(png),
           "--window-size", window_size]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if res.returncode != 0 or not png.exists():
        raise RuntimeError(f"rerun screenshot failed (exit {res.returncode}): {res.stderr[-2000:]}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.labels and len(args.sessions) != 1:
        print("tdcr view: --labels needs exactly one session", file=sys.stderr)
        return 2
    for s in args.sessions:
        if not s.exists():
            print(f"tdcr view: {s}: no such file", file=sys.stderr)
            return 2
    try:
        if args.save:
            save_rrd(args.sessions, args.save, args.labels, args.start, args.end)
            print(args.save)
            return 0
        if args.screenshot:
            with tempfile.TemporaryDirectory() as tmp:
                rrd = Path(tmp) / "view.rrd"
                save_rrd(args.sessions, rrd, args.labels, args.start, args.end)
                screenshot(rrd, args.screenshot, args.window_size)
            print(args.screenshot)
            return 0
        rec = rr.RecordingStream("tdcr", make_default=True, make_thread_default=True)
        blueprint = default_blueprint(_prefixes(args.sessions))
        if args.web:
            uri = rec.serve_grpc(grpc_port=args.grpc_port, default_blueprint=blueprint)
            rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=uri)
            print(f"web viewer: http://localhost:{args.web_port}/?url={uri}")
        else:
            rec.spawn(default_blueprint=blueprint)
        _log_all(args.sessions, args.labels, args.start, args.end)
        rec.flush()
        if args.web:
            print("serving; Ctrl-C to stop")
            try:
                while True:
                    import time

                    time.sleep(1)
            except KeyboardInterrupt:
                pass
        return 0
    except (RecordingError, RuntimeError) as exc:
        print(f"tdcr view: {exc}", file=sys.stderr)
        return 1
