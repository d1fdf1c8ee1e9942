"""`tdcr label`: label recordings; writes `<session>.labels.mcap` beside each."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from labeling.frame import LabelParams

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="tdcr label",
        description="Label the robot's markers in 3D (robot_base) with quality flags. Writes "
                    "<session>.labels.mcap beside each recording; the recording is never modified.")
    ap.add_argument("recordings", nargs="+", help="raw session .mcap files")
    ap.add_argument("-j", "--jobs", type=int, default=None,
                    help="parallel processes (default: one per CPU, at most one per session)")
    ap.add_argument("--calibration", default=None,
                    help="calibration JSON to use instead of the one attached to the recording")
    ap.add_argument("--robot", default=None,
                    help="robot description JSON to use instead of the attached robot.json")
    ap.add_argument("--smooth", type=int, default=0, metavar="N",
                    help="smooth unflagged points over +-N frames (never across a flagged frame; "
                         "default 0 = off)")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.jobs is not None and args.jobs < 1:
        print("tdcr label: --jobs must be >= 1", file=sys.stderr)
        return 2
    if args.smooth < 0:
        print("tdcr label: --smooth must be >= 0", file=sys.stderr)
        return 2
    from labeling.pipeline import format_summary, label_sessions
    from tdcr.recording import is_sidecar

    # a glob of recordings/*.mcap matches the sidecars beside them too: they are not sessions
    recordings = [r for r in args.recordings if not is_sidecar(r)]
    if not recordings:
        print("tdcr label: only sidecars given (.labels.mcap / .estimate.mcap); name the recordings",
              file=sys.stderr)
        return 2
    params = LabelParams(smooth_half_window=args.smooth)
    summary = label_sessions(recordings, jobs=args.jobs, params=params,
                             calibration=args.calibration, robot=args.robot,
                             progress=not args.no_progress and sys.stderr.isatty())
    if args.json:
        print(json.dumps(summary.to_dict(), indent=2))
    else:
        print(format_summary(summary))
    for s in summary.sessions:
        for line in s.damaged:
            print(f"tdcr label: {s.path}: {line}; labelled the rest", file=sys.stderr)
        if s.error:
            print(f"tdcr label: {s.error}", file=sys.stderr)
        elif s.truncated:
            print(f"tdcr label: {s.path}: recording is truncated; labelled {s.frames} frames, "
                  f"stopped at byte offset {s.stopped_at} ({s.stop_reason})", file=sys.stderr)
    return 0 if summary.ok else 1


if __name__ == "__main__":
    sys.exit(main())
