"""`tdcr demo`: the main job end to end on the simulated rig.

Steps, each through the same code a lab runs on its rig: preview frames per load condition;
calibrate the simulated rig from rendered ChArUco views; record one fast fake-rig session per load
with `programs/cycles.yaml` and that calibration; label the sessions and compare with the
simulator's truth; save a Rerun view of one session; export an ST-Net dataset; train ST-Net
briefly on it and print its test RMSE; train TFE-Net, FF-Net, SFE-Net and the ESN briefly;
evaluate every demo run (`tdcr evaluate`: Table I and II in the terminal, a report with plots);
estimate one recorded session offline with the demo's ST-Net (`tdcr estimate --recording`).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)

LOADS = ("free", "fe1", "fe2", "fe3")


def step_previews(ctx: dict, args) -> list[str]:
    """One preview per load condition, the robot bent 40 degrees."""
    from tdcr.progress import bar as progress_bar

    from sim.preview import render_preview, save_png

    lines = []
    for load in progress_bar(args.loads, desc="previews", unit="load", enabled=not args.quiet):
        img, obs, _ = render_preview(load, bend_deg=40.0, direction_deg=args.direction)
        lines.append(str(save_png(ctx["out"] / f"preview_{load}.png", img)))
    return lines


def step_calibrate(ctx: dict, args) -> list[str]:
    """Intrinsics, extrinsics, depth bias, marker colours from rendered board views."""
    from calibration.sim import calibrate_simulated_rig, calibration_errors
    from sim.world import WorldConfig

    path = ctx["out"] / "calibration.json"
    cal = calibrate_simulated_rig(WorldConfig(), out_path=path)
    ctx["calibration"] = path
    err = calibration_errors(cal, WorldConfig())
    figures = ", ".join(f"{k} {v:.3g}" for k, v in err.items() if isinstance(v, (int, float)))
    return [f"{path} (id {cal.id})", f"against the simulator's truth: {figures}"]


def step_record(ctx: dict, args) -> list[str]:
    """One fast fake-rig session per load condition."""
    from capture.daemon import record_fake

    ctx["sessions"] = []
    lines = []
    for load in args.loads:
        summary = record_fake(load, out_dir=str(args.recordings), program=args.program, fast=True,
                              calibration=str(ctx["calibration"]), status=not args.quiet,
                              duration_s=args.duration)
        ctx["sessions"].append(Path(summary.path))
        lines.append(summary.line())
    return lines


def step_label(ctx: dict, args) -> list[str]:
    """Labels beside each session, accuracy against the simulator's truth."""
    from labeling.pipeline import format_summary, label_sessions

    summary = label_sessions(ctx["sessions"], jobs=args.jobs, progress=not args.quiet)
    if not summary.ok:
        raise RuntimeError("labelling failed:\n" + format_summary(summary))
    return format_summary(summary).splitlines()


def step_view(ctx: dict, args) -> list[str]:
    """A Rerun recording of one session (with its labels)."""
    from viewer.cli import save_rrd

    session = ctx["sessions"][1 if len(ctx["sessions"]) > 1 else 0]
    rrd = ctx["out"] / (session.name.removesuffix(".mcap") + ".rrd")
    save_rrd([session], rrd)
    return [str(rrd), f"open it with:  .venv/bin/rerun {rrd}    (or: .venv/bin/tdcr view {session})"]


def step_export(ctx: dict, args) -> list[str]:
    """An ST-Net dataset from the labelled sessions (default split: blocked by motion cycle)."""
    from training.export import ExportOptions, export_dataset, format_summary
    from training.splits import SplitPolicy

    out = Path(args.dataset)
    options = ExportOptions(overwrite=True, progress=not args.quiet, split=SplitPolicy(kind=args.split))
    summary = export_dataset(ctx["sessions"], out, options)
    return [str(out)] + format_summary(summary).splitlines()


def step_train(ctx: dict, args) -> list[str]:
    """A short ST-Net training (cpu profile) on the exported dataset, its test RMSE."""
    from training.stnet.demo import demo_step

    return demo_step(args.dataset, ctx["out"] / "stnet", quiet=args.quiet)


# the other models of the paper: `tdcr train` flags beyond the dataset and out; the ablations with
# an SFE reuse ST-Net's pretrained encoder and its cached features, so each trains in seconds
MODELS = {
    "tfe": ["--epochs", "30", "--patience", "10"],
    "ff": ["--epochs", "30", "--patience", "10"],
    "sfe": ["--epochs", "30", "--patience", "10"],
    "esn": ["--esn-trials", "4", "--esn-seeds", "1"],
}


def step_train_models(ctx: dict, args) -> list[str]:
    """Short trainings of the other models on the same dataset, each one's test RMSE."""
    from training import train as train_cli
    from training.runs import RunFolder

    stnet = ctx["out"] / "stnet"
    lines = []
    for model in args.models:
        out = ctx["out"] / model
        argv = ["--model", model, "--dataset", str(args.dataset), "--out", str(out), "--overwrite", *MODELS[model]]
        if model in ("ff", "sfe"):
            argv += ["--sfe-from", str(stnet), "--feature-cache", str(stnet / "cache")]
        t0 = time.perf_counter()
        if train_cli.main(argv) != 0:
            raise RuntimeError(f"tdcr train {' '.join(argv)} failed")
        info = RunFolder.open(out).info()
        test = ", ".join(f"test RMSE {v['rmse_mm']:.2f} mm" if split == "test" else f"{split} {v['rmse_mm']:.2f} mm"
                         for split, v in ((info.get("results") or {}).get("test") or {}).items()
                         if isinstance(v, dict) and "rmse_mm" in v)
        if not test and "chosen_val_rmse_mm" in info:       # the ESN: its search's validation figure
            test = f"validation RMSE {info['chosen_val_rmse_mm']:.2f} mm of the chosen hyperparameters"
        lines.append(f"{out}: {model}, {test or 'see Table I/II below'} ({time.perf_counter() - t0:.0f} s)")
    return lines


def step_evaluate(ctx: dict, args) -> list[str]:
    """`tdcr evaluate` of the demo's runs: Table I and II, the report with its plots."""
    import io

    from training.evaluate import EvalConfig, evaluate, print_tables

    runs = [ctx["out"] / m for m in ("stnet", *args.models)]
    report_dir = ctx["out"] / "report"
    report = evaluate(runs, report_dir, EvalConfig(overwrite=True))
    buf = io.StringIO()
    print_tables(report, file=buf)
    ctx["report"] = report_dir
    return buf.getvalue().strip("\n").splitlines() + [
        "", f"report: {report_dir / 'report.md'} ({len(report['plots'])} plots)",
        f"(tdcr evaluate {' '.join(map(str, runs))} --out {report_dir})"]


def step_estimate(ctx: dict, args) -> list[str]:
    """An offline estimate of one demo session with the demo's ST-Net: the sidecar, its error."""
    from training.estimate.model import load_model
    from training.estimate.offline import estimate_recording

    session = ctx["sessions"][0]
    model = load_model(ctx["out"] / "stnet")
    s = estimate_recording(session, model, overwrite=True, progress=not args.quiet)
    rmse = s.get("rmse_truth_mm")
    return [s["sidecar"],
            f"{s['estimates']} estimates of {s['frames']} frames at {s['frames_per_s']:.0f} frames/s, "
            f"RMSE against /sim/truth " + (f"{rmse:.2f} mm" if rmse is not None else "n/a")
            + " (the whole session: training and test frames)",
            f"(tdcr estimate --recording {session} --model {ctx['out'] / 'stnet'}; tdcr view {session})"]


STEPS = [
    ("previews of the simulated rig", step_previews),
    ("calibrate the simulated rig", step_calibrate),
    ("record one session per load condition", step_record),
    ("label the sessions", step_label),
    ("save a Rerun view", step_view),
    ("export an ST-Net dataset", step_export),
    ("train ST-Net (cpu profile, short)", step_train),
    ("train the other models (short)", step_train_models),
    ("evaluate the demo's runs", step_evaluate),
    ("estimate one session offline with ST-Net", step_estimate),
]


def _models(text: str) -> tuple[str, ...]:
    names = tuple(m for m in text.split(",") if m)
    unknown = [m for m in names if m not in MODELS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown model(s) {', '.join(unknown)} (known: {', '.join(MODELS)})")
    return names


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr demo", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--out", default="runs/demo", help="folder for previews, calibration and the .rrd")
    ap.add_argument("--recordings", default="recordings/demo", help="folder for the demo sessions")
    ap.add_argument("--dataset", default="datasets/demo", help="folder of the exported dataset")
    ap.add_argument("--program", default="programs/cycles.yaml", help="motion program of the sessions")
    ap.add_argument("--duration", type=float, default=None, help="seconds per session (default: the program's)")
    ap.add_argument("--loads", type=lambda s: tuple(s.split(",")), default=LOADS,
                    help="load conditions, comma-separated")
    ap.add_argument("--split", default="blocked", help="dataset split policy (blocked, random, per-load, ...)")
    ap.add_argument("--models", type=_models, default=",".join(MODELS),
                    help=f"models trained besides ST-Net, comma-separated (of {','.join(MODELS)}; '' for none)")
    ap.add_argument("--jobs", type=int, default=2, help="labelling processes")
    ap.add_argument("--direction", type=float, default=30.0, help="bending direction of the previews, deg")
    ap.add_argument("--quiet", action="store_true", help="no progress bars or status lines")
    args = ap.parse_args(argv)
    ctx = {"out": Path(args.out)}
    ctx["out"].mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    for i, (title, step) in enumerate(STEPS, 1):
        t0 = time.perf_counter()
        print(f"[{i}/{len(STEPS)}] {title}", flush=True)
        try:
            lines = step(ctx, args)
        except Exception as exc:  # one clear line, not a traceback, for a failed step
            log.debug("step failed", exc_info=True)
            print(f"tdcr demo: step {i} ({title}) failed: {exc}", file=sys.stderr)
            return 1
        for line in lines:
            print(f"    {line}", flush=True)
        print(f"    ({time.perf_counter() - t0:.1f} s)", flush=True)
    print(f"demo done in {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
