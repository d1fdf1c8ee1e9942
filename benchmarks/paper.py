"""`tdcr bench paper --json`: the paper's whole experiment on the simulated rig, one command.

Stages, each timed (`stage_s`) and each reused from a previous run in the same work folder when
its inputs and settings are unchanged (`--fresh` redoes everything):

1. calibrate the simulated rig (rendered ChArUco views, as `tdcr demo`; `--calibration truth`
   uses the simulator's own camera model instead);
2. record `--sessions-per-load` fast fake-rig sessions of `programs/cycles.yaml` in each load
   condition (free, fe1, fe2, fe3), different seeds;
3. label them (`labeling.pipeline`), with the labeller's accuracy against the truth;
4. export the paper's dataset: markers 3-5, blocked split stratified per load (no test history
   window overlaps training), simulator truth included; optionally the same sessions split at
   random (`--random-split`, the paper's 8:2) and leave-one-load-out (`--unseen-load LOAD`);
5. pretrain the SFE once (`tdcr train --pretrain-sfe`) and train ST-Net, FF-Net, SFE-Net, TFE-Net
   (reusing it), ESN and MoSSNet through `training.train.main`; a model whose code is not
   importable in this build is skipped, with the reason in `skipped`;
6. evaluate all runs (`training.evaluate`) into `<work>/report` (report.md, report.json, plots).

The JSON: `rmse_label_mm`, `rmse_truth_mm` and `max_error_mm` per model (free space, markers
3-5, Table I's overall), `table2` (per model and load, against labels and truth),
`backbone_error_mean_mm` and `tip_error_mm` per model (Bezier shape vs the dense true backbone),
`orderings` (whether the paper's findings hold here), `stage_s`, `label_accuracy`, `skipped`,
`notes`, `settings`, and the paper's own values for comparison.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import io
import json
import logging
import shutil
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)

LOADS = ("free", "fe1", "fe2", "fe3")
MODELS = ("stnet", "ff", "sfe", "tfe", "esn", "mossnet")
SFE_MODELS = ("stnet", "ff", "sfe")            # the models with an image encoder to pretrain
STATE = "state.json"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tdcr bench paper", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object")
    ap.add_argument("--work", default="runs/bench-paper", help="work folder: recordings, datasets, runs, report")
    ap.add_argument("--fresh", action="store_true", help="remove the work folder first (redo every stage)")
    ap.add_argument("--loads", type=lambda s: tuple(v for v in s.split(",") if v), default=LOADS)
    ap.add_argument("--sessions-per-load", type=int, default=2, help="fake-rig sessions per load condition")
    ap.add_argument("--program", default="programs/cycles.yaml", help="motion program of every session")
    ap.add_argument("--duration", type=float, default=None, help="seconds per session (default: the program's)")
    ap.add_argument("--calibration", choices=("measured", "truth"), default="measured",
                    help="calibrate the simulated rig from rendered board views, or use its true camera "
                    "model (marker colours fitted on truth-labelled pixels, as tdcr bench label)")
    ap.add_argument("--models", type=lambda s: tuple(v for v in s.split(",") if v), default=MODELS)
    ap.add_argument("--profile", default="cpu", help="training profile (tdcr train --profile)")
    ap.add_argument("--epochs", type=int, default=None, help="maximum epochs per model (default: the profile's)")
    ap.add_argument("--pretrain-epochs", type=int, default=None, help="SFE pretraining epochs (default: the profile's)")
    ap.add_argument("--history", type=int, default=10, help="tendon history T of the dataset")
    ap.add_argument("--image-size", type=int, default=128, help="dataset image side, px")
    ap.add_argument("--random-split", action="store_true",
                    help="also export and train on the paper's random 8:2 split (how much it flatters)")
    ap.add_argument("--unseen-load", default=None, help="also a leave-one-load-out dataset holding out LOAD")
    ap.add_argument("--jobs", type=int, default=2, help="labelling and export processes")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--tiny", action="store_true", help="plumbing check: one 6 s session per load, "
                    "1 epoch, no pretraining epochs beyond 1 (figures are meaningless)")
    ap.add_argument("--quiet", action="store_true", help="no progress output")
    return ap


# ---------------------------------------------------------------------------------------------
# stage bookkeeping


class Stages:
    """Which stages are done, with the settings they were done with (work/state.json)."""

    def __init__(self, work: Path) -> None:
        self.path = work / STATE
        self.done: dict = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.seconds: dict[str, float] = {}

    def fresh(self, name: str, key: dict) -> bool:
        """True when `name` must run (never done, or done with other settings)."""
        return self.done.get(name, {}).get("key") != key

    def mark(self, name: str, key: dict, **info) -> None:
        from tdcr.atomic import write_bytes_atomic

        self.done[name] = {"key": key, **info}
        write_bytes_atomic(self.path, (json.dumps(self.done, indent=1, sort_keys=True) + "\n").encode())

    @contextlib.contextmanager
    def timed(self, name: str, quiet: bool):
        if not quiet:
            print(f"tdcr bench paper: {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = round(time.perf_counter() - t0, 1)


# ---------------------------------------------------------------------------------------------
# stages


def stage_calibrate(work: Path, args, st: Stages) -> str:
    """calibration.json of the simulated rig: measured from board views, or its truth + marker colours."""
    path = work / "calibration.json"
    key = {"calibration": args.calibration}
    if path.is_file() and not st.fresh("calibrate", key):
        return str(path)
    from sim.world import SimWorld, WorldConfig

    if args.calibration == "truth":
        from tdcr.calibration_file import save_calibration
        from labeling.simcal import sim_calibration

        save_calibration(sim_calibration(SimWorld(WorldConfig())), path)
    else:
        from calibration.sim import calibrate_simulated_rig

        calibrate_simulated_rig(WorldConfig(), out_path=path)
    st.mark("calibrate", key, path=str(path))
    return str(path)


def stage_record(work: Path, args, calibration: str | None, st: Stages) -> list[Path]:
    from capture.daemon import record_fake

    from training.runs import sha256_file

    out = work / "recordings"
    out.mkdir(parents=True, exist_ok=True)
    cal_sha = sha256_file(calibration) if calibration else None
    prog_sha = sha256_file(args.program)
    paths = []
    for load in args.loads:
        for k in range(args.sessions_per_load):
            name = f"{load}_{k}"
            key = {"program": args.program, "program_sha256": prog_sha, "duration": args.duration, "calibration_sha256": cal_sha, "seed": k,
                   "load": load}
            prev = st.done.get(f"record/{name}", {})
            if not st.fresh(f"record/{name}", key) and Path(prev.get("path", "")).is_file():
                paths.append(Path(prev["path"]))
                continue
            for old in out.glob(f"{name}*.mcap"):
                old.unlink()
            summary = record_fake(load, out_dir=str(out), program=args.program, fast=True,
                                  calibration=calibration, status=False, duration_s=args.duration, seed=k,
                                  session_name=name)
            st.mark(f"record/{name}", key, path=str(summary.path), frames=int(summary.frames))
            paths.append(Path(summary.path))
    return paths


def stage_label(paths: list[Path], args, st: Stages) -> dict | None:
    from tdcr.recording import sidecar_path

    todo = [p for p in paths if not sidecar_path(p).is_file()
            or st.fresh(f"label/{p.name}", {"size": p.stat().st_size})]
    if todo:
        from labeling.pipeline import label_sessions

        summary = label_sessions(todo, jobs=args.jobs, progress=not args.quiet)
        if not summary.ok:
            raise RuntimeError(f"labelling failed: {summary.to_dict()}")
        for p in todo:
            st.mark(f"label/{p.name}", {"size": p.stat().st_size})
        acc = summary.to_dict().get("accuracy")
        st.mark("label", {"sessions": sorted(p.name for p in paths)}, accuracy=acc)
    return st.done.get("label", {}).get("accuracy")


def stage_export(paths: list[Path], work: Path, name: str, args, st: Stages, **split) -> Path:
    from training.export import ExportOptions, export_dataset
    from training.splits import SplitPolicy

    out = work / "datasets" / name
    key = {"sessions": sorted(str(p) for p in paths), "history": args.history, "image": args.image_size,
           "split": split, "markers": [3, 4, 5]}
    if (out / "manifest.json").is_file() and not st.fresh(f"export/{name}", key):
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    opts = ExportOptions(history=args.history, image_size=(args.image_size, args.image_size), markers=(3, 4, 5),
                         split=SplitPolicy(**split), overwrite=True, progress=not args.quiet, jobs=args.jobs)
    export_dataset(paths, out, opts)
    st.mark(f"export/{name}", key)
    return out


def _importable(module: str) -> str | None:
    """None when `module` can be imported, else why not."""
    try:
        importlib.import_module(module)
    except Exception as exc:  # missing family, or a broken import: both mean "cannot train here"
        return f"{module} not importable ({type(exc).__name__}: {exc})"
    return None


class _Tee(io.TextIOBase):
    """Writes to a stream and keeps a copy (the tail of a failed training names its reason)."""

    def __init__(self, stream, copy: io.StringIO) -> None:
        self.stream, self.copy = stream, copy

    def write(self, text: str) -> int:
        self.copy.write(text)
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()


def train_model(argv: list[str], quiet: bool) -> tuple[int, str]:
    """training.train.main(argv) -> (exit status, the tail of what it printed)."""
    from training import train

    buf = io.StringIO()
    out = buf if quiet else _Tee(sys.stderr, buf)
    try:                                      # stdout is the bench's JSON: train's lines go to stderr
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            rc = train.main(argv)
    except SystemExit as exc:                 # argparse: a flag this build does not know
        rc = int(exc.code) if isinstance(exc.code, int) else 2
    return int(rc or 0), buf.getvalue()[-500:]


def _run_done(path: Path) -> bool:
    info = path / "run.json"
    if not info.is_file():
        return False
    try:
        doc = json.loads(info.read_text())
    except ValueError:
        return False
    return bool(doc.get("ended")) and any(path.glob("predictions_test*.npz"))


def stage_train(datasets: dict[str, Path], work: Path, args, st: Stages, skipped: dict, notes: list) -> dict[str, list[Path]]:
    """Run folders per dataset name; models that cannot train here go to `skipped`."""
    from training.runs import TRAINERS

    why = _importable("training.train")
    runs: dict[str, list[Path]] = {name: [] for name in datasets}
    if why:
        for m in args.models:
            skipped[m] = why
        return runs
    common = ["--profile", args.profile, "--seed", str(args.seed), "--overwrite"]
    if args.epochs is not None:
        common += ["--epochs", str(args.epochs)]
    for dname, ds in datasets.items():
        pretrained = None
        if any(m in SFE_MODELS for m in args.models) and not _importable(TRAINERS["stnet"].partition(":")[0]):
            pre = work / "runs" / dname / "sfe_pretrain"
            argv = ["--model", "stnet", "--pretrain-sfe", "--dataset", str(ds), "--out", str(pre), *common]
            if args.pretrain_epochs is not None:
                argv += ["--pretrain-epochs", str(args.pretrain_epochs)]
            key = {"argv": argv}
            if (pre / "run.json").is_file() and not st.fresh(f"pretrain/{dname}", key):
                pretrained = pre
            else:
                with st.timed(f"pretrain_sfe/{dname}", args.quiet):
                    rc, tail = train_model(argv, args.quiet)
                if rc == 0:
                    pretrained = pre
                    st.mark(f"pretrain/{dname}", key)
                else:
                    notes.append(f"SFE pretraining on {dname} failed (exit {rc}): {tail.strip()[-200:]}; "
                                 f"image models train without a shared pretrained SFE")
        for m in args.models:
            module = TRAINERS.get(m, "").partition(":")[0]
            why = _importable(module) if module else f"unknown model {m!r}"
            if why:
                skipped[m] = why
                continue
            out = work / "runs" / dname / m
            argv = ["--model", m, "--dataset", str(ds), "--out", str(out), *common]
            if m in SFE_MODELS and pretrained is not None:
                argv += ["--sfe-from", str(pretrained)]
                if args.pretrain_epochs is not None:
                    argv += ["--pretrain-epochs", str(args.pretrain_epochs)]
            key = {"argv": argv}
            if _run_done(out) and not st.fresh(f"train/{dname}/{m}", key):
                runs[dname].append(out)
                continue
            with st.timed(f"train/{dname}/{m}", args.quiet):
                rc, tail = train_model(argv, args.quiet)
            if rc != 0 or not _run_done(out):
                skipped[f"{m}@{dname}"] = f"tdcr train exit {rc}: {tail.strip()[-300:]}"
                continue
            st.mark(f"train/{dname}/{m}", key)
            runs[dname].append(out)
    return runs


def _extract(report: dict) -> dict:
    """The bench's figures from report.json (the main table's runs, free space for Table I)."""
    out: dict = {"rmse_label_mm": {}, "rmse_truth_mm": {}, "max_error_mm": {}, "table2": {},
                 "backbone_error_mean_mm": {}, "tip_error_mm": {}, "rmse_all_loads_label_mm": {}}
    for e in report["main"]:
        m = e["model"]
        t1 = e["table1"]
        out["rmse_label_mm"][m] = t1["label"]["overall"]["rmse_mm"]
        out["rmse_truth_mm"][m] = (t1.get("truth") or {}).get("overall", {}).get("rmse_mm")
        out["max_error_mm"][m] = {"label": t1["label"]["overall"]["max_mm"],
                                  "truth": (t1.get("truth") or {}).get("overall", {}).get("max_mm")}
        out["rmse_all_loads_label_mm"][m] = e["all"]["label"]["overall"]["rmse_mm"]
        out["table2"][m] = {load: {"label": v["rmse_mm"],
                                   "truth": ((e["table2"].get("truth") or {}).get(load) or {}).get("rmse_mm")}
                            for load, v in e["table2"]["label"].items()}
        b = e.get("backbone") or {}
        out["backbone_error_mean_mm"][m] = b.get("mean_mm")
        out["tip_error_mm"][m] = b.get("tip_mean_mm")
    out["orderings"] = report.get("orderings", {})
    out["orderings_truth"] = report.get("orderings_truth", {})
    out["unseen_load"] = report.get("unseen_load", [])
    out["split_comparison"] = report.get("split_comparison", [])
    out["labels_vs_truth_rmse_mm"] = next(((e.get("labels_vs_truth") or {}).get("overall", {}).get("rmse_mm")
                                           for e in report["main"]), None)
    return out


def run(args) -> dict:
    work = Path(args.work)
    if args.fresh and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    if args.tiny:
        args.sessions_per_load = 1
        args.duration = args.duration or 6.0
        args.epochs = args.epochs or 1
        args.pretrain_epochs = args.pretrain_epochs or 1
        args.image_size = min(args.image_size, 64)
    st = Stages(work)
    t_all = time.perf_counter()
    skipped: dict[str, str] = {}
    notes: list[str] = []
    with st.timed("calibrate", args.quiet):
        calibration = stage_calibrate(work, args, st)
    with st.timed("record", args.quiet):
        paths = stage_record(work, args, calibration, st)
    with st.timed("label", args.quiet):
        label_acc = stage_label(paths, args, st)
    datasets = {}
    with st.timed("export", args.quiet):
        datasets["blocked"] = stage_export(paths, work, "blocked", args, st, kind="blocked")
        if args.random_split:
            datasets["random"] = stage_export(paths, work, "random", args, st, kind="random")
        if args.unseen_load:
            datasets[f"loo_{args.unseen_load}"] = stage_export(paths, work, f"loo_{args.unseen_load}", args, st,
                                                               kind="leave-one-load-out", test_load=args.unseen_load)
    t0 = time.perf_counter()
    runs = stage_train(datasets, work, args, st, skipped, notes)
    st.seconds["train_total"] = round(time.perf_counter() - t0, 1)
    all_runs = [r for rs in runs.values() for r in rs]
    result: dict = {}
    if all_runs:
        from training.evaluate import EvalConfig, evaluate

        with st.timed("evaluate", args.quiet):
            report = evaluate(all_runs, work / "report", EvalConfig(overwrite=True))
        result.update(_extract(report))
        result["report"] = str(work / "report" / "report.md")
        notes += report.get("notes", [])
    else:
        notes.append("no model trained in this build: no evaluation (see 'skipped')")
    from training.dataset_format import read_manifest
    from training.report.tables import PAPER_TABLE1, PAPER_TABLE2

    manifest = read_manifest(datasets["blocked"])
    result.update({
        "stage_s": st.seconds, "total_s": round(time.perf_counter() - t_all, 1),
        "label_accuracy": label_acc, "skipped": skipped, "notes": notes,
        "dataset": {"path": str(datasets["blocked"]), "counts": {k: v["total"] for k, v in manifest["counts"].items()},
                    "by_load_test": manifest["counts"]["test"]["by_load"], "markers": manifest["markers"]},
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()},
        "paper": {"rmse_mm": {m: PAPER_TABLE1["overall"][m][0] for m in PAPER_TABLE1["overall"]},
                  "max_error_mm": {m: PAPER_TABLE1["overall"][m][1] for m in PAPER_TABLE1["overall"]},
                  "table2": PAPER_TABLE2},
    })
    for key in ("rmse_label_mm", "rmse_truth_mm", "table2", "max_error_mm", "backbone_error_mean_mm",
                "tip_error_mm", "orderings"):
        result.setdefault(key, {})
    return result


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    try:
        result = run(args)
    except Exception as exc:  # one line naming the stage's failure, not a traceback
        log.debug("bench paper failed", exc_info=True)
        print(f"tdcr bench paper: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result, sort_keys=True, allow_nan=False))
    else:
        from training.evaluate import print_tables

        rep = Path(args.work) / "report" / "report.json"
        if rep.is_file():
            print_tables(rep)
        print(json.dumps({k: result[k] for k in ("stage_s", "skipped", "orderings")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
