"""The `tdcr` console command.

Each subcommand lives in its own module with a `main(argv) -> int` that owns its argparse parser,
so `tdcr X --help` only imports what X needs (torch is not loaded to record a session).
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import sys

# name -> (module with main(argv), one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("sim.cli", "simulated rig: preview frames, solve shapes"),
    "capture": ("capture.cli", "record motion cycles on the rig (or the simulated rig) to MCAP"),
    "recover": ("capture.recover", "rewrite a truncated recording into a valid one beside it"),
    "rig": ("capture.rig_check", "rig bring-up: `tdcr rig check` says whether the rig is ready"),
    "calibrate": ("calibration.cli", "intrinsics, extrinsics, depth, encoders, clock, marker colours"),
    "label": ("labeling.cli", "label the five markers in 3D; writes a .labels.mcap sidecar"),
    "view": ("viewer.cli", "inspect sessions in the Rerun viewer"),
    "export": ("training.export", "turn labelled sessions into ST-Net datasets"),
    "train": ("training.train", "train ST-Net, its ablations and baselines"),
    "evaluate": ("training.evaluate", "evaluate trained models; Table I and II reports"),
    "estimate": ("tdcr_cli.estimate", "estimate the shape live at camera rate"),
    "demo": ("tdcr_cli.demo", "run the main job end to end on the simulated rig"),
    "bench": ("benchmarks.cli", "print benchmark figures as JSON"),
}


def _available(module_name: str) -> bool:
    try:
        return importlib.util.find_spec(module_name) is not None
    except ModuleNotFoundError:
        return False


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: tdcr [-v] <command> [args]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" + ("" if _available(mod) else "  (not implemented yet)")
              for name, (mod, help_) in COMMANDS.items()]
    lines += ["", "Run `tdcr <command> --help` for the options of one command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    level = logging.INFO
    while argv and argv[0] in ("-v", "--verbose", "-q", "--quiet"):
        level = logging.DEBUG if argv.pop(0) in ("-v", "--verbose") else logging.WARNING
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"tdcr: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name = COMMANDS[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            print(f"tdcr {name}: not available in this build ({module_name} is missing)", file=sys.stderr)
            return 2
        raise
    try:
        return int(module.main(rest) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
