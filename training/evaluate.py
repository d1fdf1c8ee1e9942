"""`tdcr evaluate RUN [RUN ...] --out reports/NAME`: the paper's tables and figures from run folders.

Reads each run's `predictions_<split>.npz` and the dataset it was trained on (never re-trains;
the dataset's manifest must be the one the run recorded), and writes `report.md`, `report.json`
and PNG plots into `reports/NAME/` (built in a temporary folder beside it and renamed into place):

- Table I: RMSE and Max per coordinate of each predicted marker and overall (free-space frames),
  Table II: RMSE per load condition; both against the labels (as the paper) and, for datasets
  exported from the simulated rig, against the simulator's truth, with the paper's numbers beside;
- the Bezier shape (paper II-C, `training.bezier`) through each model's predicted points against
  the dense true backbone: mean, max and tip error, and the error profile along the backbone;
- runs on leave-one-load-out datasets: a table of accuracy on the load never seen in training;
  runs on randomly split datasets beside runs of the same model on blocked ones: how much the
  random split flatters each model;
- plots: error along the backbone, predicted vs true shapes per load, ST-Net's attention maps
  over the input image (predictors with an `attention(history, image)` method), error over time
  along a test session.

Report format: docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tdcr.atomic import fsync_dir, publish_dir, write_bytes_atomic

from . import bezier
from . import dataset_format as F
from .report import metrics as MX
from .report import plots as P
from .report import tables as TB
from .runs import RunError, RunFolder, sha256_file

log = logging.getLogger(__name__)

REPORT_FORMAT = "tdcr-report"
REPORT_VERSION = 1
MAIN_KINDS = ("blocked", "per-load")          # split kinds whose runs fill Tables I and II


class EvaluateError(Exception):
    """A run or dataset that cannot be evaluated; the message names the file and field."""


@dataclass(frozen=True)
class EvalConfig:
    splits: tuple[str, ...] = ()              # () = "test" if a run has it, else all its test* splits
    dataset: str | None = None                # use this dataset instead of the runs' own (same manifest)
    allow_dataset_mismatch: bool = False      # evaluate even if the manifest differs from the run's
    frames_per_load: int = 3                  # shape plots: test frames per load condition
    attention: bool = True                    # attention maps (loads the ST-Net model, torch)
    reparameterise: int = 0                   # closest-point iterations of the Bezier fit
    device: str = "cpu"
    overwrite: bool = False


# ---------------------------------------------------------------------------------------------
# reading runs


def _dataset_of(run: RunFolder, info: dict, cfg: EvalConfig) -> tuple[Path, dict]:
    ds = info.get("dataset") or {}
    path = Path(cfg.dataset) if cfg.dataset else Path(ds.get("path", ""))
    if not str(path) or not (path / F.MANIFEST).is_file():
        raise EvaluateError(f"{run.path / 'run.json'}: field 'dataset.path' is {ds.get('path')!r}, which has "
                            f"no {F.MANIFEST} (give --dataset)")
    want = ds.get("manifest_sha256")
    have = sha256_file(path / F.MANIFEST)
    if want and want != have and not cfg.allow_dataset_mismatch:
        raise EvaluateError(f"{path / F.MANIFEST}: sha256 {have[:12]}... differs from the run's "
                            f"dataset.manifest_sha256 {want[:12]}... ({run.path / 'run.json'}); the predictions "
                            f"index another dataset (--allow-dataset-mismatch to evaluate anyway)")
    try:
        return path, F.read_manifest(path)
    except F.DatasetError as exc:
        raise EvaluateError(str(exc)) from exc


def _splits_of(run: RunFolder, cfg: EvalConfig) -> list[str]:
    have = run.prediction_splits()
    if cfg.splits:
        missing = [s for s in cfg.splits if s not in have]
        if missing:
            raise EvaluateError(f"{run.path}: no predictions for split(s) {missing} (have {have or 'none'})")
        return list(cfg.splits)
    if "test" in have:
        return ["test"]
    tests = [s for s in have if s.startswith("test")]
    if not tests:
        raise EvaluateError(f"{run.path}: no predictions_test*.npz (have {have or 'none'})")
    return tests


def _robot(manifest: dict) -> dict:
    """The robot description (length, marker_s): the manifest's, else the one every source shares."""
    if manifest.get("robot"):
        return manifest["robot"]
    per_source = [json.dumps(s.get("robot"), sort_keys=True) for s in manifest.get("sources", [])]
    if per_source and len(set(per_source)) == 1 and manifest["sources"][0].get("robot"):
        return manifest["sources"][0]["robot"]
    return {}


def load_run(path: str | Path, cfg: EvalConfig) -> dict:
    """A run's predictions of the chosen splits with the matching dataset rows, pooled."""
    try:
        run = RunFolder.open(path)
        info = run.info()
    except RunError as exc:
        raise EvaluateError(str(exc)) from exc
    root, manifest = _dataset_of(run, info, cfg)
    ds_markers = list(manifest["markers"])
    has_truth = bool(manifest.get("truth"))
    names = ["targets", "load", "session", "frame_time_ns"] + (list(F.TRUTH_ARRAYS) if has_truth else [])
    parts: dict[str, list[np.ndarray]] = {k: [] for k in names + ["pred", "index", "split"]}
    markers = None
    splits = _splits_of(run, cfg)
    for split in splits:
        try:
            pr = run.load_predictions(split)
        except RunError as exc:
            raise EvaluateError(str(exc)) from exc
        where = run.predictions_path(split)
        mk = [int(m) for m in pr["markers"]]
        if markers is not None and mk != markers:
            raise EvaluateError(f"{where}: markers {mk} differ from the run's other splits ({markers})")
        markers = mk
        missing = [m for m in mk if m not in ds_markers]
        if missing:
            raise EvaluateError(f"{where}: markers {missing} are not in the dataset {root} (has {ds_markers})")
        if split not in manifest["splits"]:
            raise EvaluateError(f"{where}: split {split!r} is not in {root / F.MANIFEST} (has {manifest['splits']})")
        n = int(manifest["counts"][split]["total"])
        idx = np.asarray(pr["index"], np.int64)
        pts = np.asarray(pr["points"], np.float64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise EvaluateError(f"{where}: index outside the {n} samples of split {split!r}")
        if len(np.unique(idx)) != len(idx):
            raise EvaluateError(f"{where}: a sample index appears twice")
        if not np.all(np.isfinite(pts)):
            raise EvaluateError(f"{where}: non-finite predicted points")
        arrays = F.open_split(root, split, manifest, names)
        kk = np.array([ds_markers.index(m) for m in mk])
        for k in names:
            a = np.asarray(arrays[k][idx])
            if k in ("targets", "truth_backbone_at_markers", "truth_markers"):
                a = a[:, kk]
            parts[k].append(a)
        parts["pred"].append(pts)
        parts["index"].append(idx)
        parts["split"].append(np.full(len(idx), splits.index(split)))
    data = {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}
    robot = _robot(manifest)
    marker_s = None
    if robot.get("marker_s") and max(markers) <= len(robot["marker_s"]):
        marker_s = [float(robot["marker_s"][m - 1]) for m in markers]
    return {"path": str(path), "name": Path(path).name, "model": str(info.get("model", "?")), "info": info,
            "run": run, "dataset": str(root), "manifest": manifest, "splits": splits, "markers": markers,
            "split_kind": manifest.get("split", {}).get("kind", "?"), "has_truth": has_truth,
            "marker_s": marker_s, "length": robot.get("length"), "data": data}


# ---------------------------------------------------------------------------------------------
# metrics of one run


def _unseen_loads(r: dict) -> list[str]:
    """Loads in the evaluated frames that no training frame had (leave-one-load-out, or a run.json
    `train_splits` naming per-load training splits)."""
    manifest = r["manifest"]
    train = r["info"].get("train_splits") or [s for s in manifest["splits"] if s.startswith("train")]
    seen = {l for s in train for l, n in manifest["counts"].get(s, {}).get("by_load", {}).items() if n}
    present = {manifest["loads"][int(i)] for i in np.unique(r["data"]["load"])}
    return sorted(present - seen)


def _free_subset(r: dict) -> tuple[np.ndarray, str]:
    loads = r["manifest"]["loads"]
    load = r["data"]["load"]
    if "free" in loads:
        sel = load == loads.index("free")
        if sel.any():
            return sel, "free"
    return np.ones(len(load), bool), "all"


def evaluate_run(r: dict, cfg: EvalConfig) -> dict:
    """report.json's entry for one run (its arrays stay in r['data'] for the plots)."""
    d, mk, loads = r["data"], r["markers"], r["manifest"]["loads"]
    pred, lab = d["pred"], d["targets"].astype(np.float64)
    truth = d["truth_backbone_at_markers"].astype(np.float64) if r["has_truth"] else None
    free, subset = _free_subset(r)
    entry: dict = {
        "run": r["path"], "name": r["name"], "model": r["model"], "dataset": r["dataset"],
        "split_kind": r["split_kind"], "splits": r["splits"], "markers": mk, "n": int(len(pred)),
        "profile": r["info"].get("profile"), "train_s": r["info"].get("train_s"),
        "table1": {"subset": subset, "label": MX.point_errors(pred[free], lab[free], mk),
                   "truth": MX.point_errors(pred[free], truth[free], mk) if truth is not None else None},
        "table2": {"label": MX.by_load(pred, lab, d["load"], loads, mk),
                   "truth": MX.by_load(pred, truth, d["load"], loads, mk) if truth is not None else None},
        "all": {"label": MX.point_errors(pred, lab, mk),
                "truth": MX.point_errors(pred, truth, mk) if truth is not None else None},
        "labels_vs_truth": MX.point_errors(lab, truth, mk) if truth is not None else None,
        "backbone": None, "notes": [],
    }
    entry["unseen_loads"] = _unseen_loads(r)
    if truth is None:
        entry["notes"].append("dataset has no simulator truth: errors against the labels only")
    elif r["marker_s"] is None or not r["length"]:
        entry["notes"].append(f"{r['dataset']}: manifest has no robot marker_s/length: no Bezier shape errors")
    else:
        s, bb = d["truth_backbone_s"].astype(np.float64), d["truth_backbone"].astype(np.float64)
        control, err = MX.shape_errors(pred, r["marker_s"], r["length"], s, bb, cfg.reparameterise)
        r["control"], r["backbone_err"] = control, err
        entry["backbone"] = MX.backbone_summary(err, s, d["load"], loads)
        lc, lerr = MX.shape_errors(lab, r["marker_s"], r["length"], s, bb, cfg.reparameterise)
        r["label_control"] = lc
        entry["backbone_from_labels"] = MX.backbone_summary(lerr, s)
        _, terr = MX.shape_errors(truth, r["marker_s"], r["length"], s, bb, cfg.reparameterise)
        entry["backbone_from_truth_points"] = MX.backbone_summary(terr, s)
    return entry


# ---------------------------------------------------------------------------------------------
# tables across runs


def _unseen(entries: list[dict], main: list[dict]) -> list[dict]:
    rows = []
    for e in entries:
        for load in e.get("unseen_loads", []):
            seen = next((m for m in main if m["model"] == e["model"] and load in m["table2"]["label"]
                         and load not in m.get("unseen_loads", [])), None)
            rows.append({"model": e["model"], "name": e["name"], "load": load,
                         "rmse_label_mm": e["table2"]["label"][load]["rmse_mm"],
                         "rmse_truth_mm": ((e["table2"]["truth"] or {}).get(load) or {}).get("rmse_mm"),
                         "seen_rmse_label_mm": seen["table2"]["label"][load]["rmse_mm"] if seen else None,
                         "seen_run": seen["name"] if seen else None})
    return rows


def _split_comparison(entries: list[dict], main: list[dict]) -> list[dict]:
    rows = []
    for e in entries:
        if e["split_kind"] != "random":
            continue
        other = next((m for m in main if m["model"] == e["model"]), None)
        if other is None:
            continue
        rows.append({"model": e["model"], "random_run": e["name"], "blocked_run": other["name"],
                     "random_rmse_mm": e["all"]["label"]["overall"]["rmse_mm"],
                     "blocked_rmse_mm": other["all"]["label"]["overall"]["rmse_mm"],
                     "random_rmse_truth_mm": (e["all"]["truth"] or {}).get("overall", {}).get("rmse_mm"),
                     "blocked_rmse_truth_mm": (other["all"]["truth"] or {}).get("overall", {}).get("rmse_mm")})
    return rows


def _orderings(main: list[dict], ref: str = "label") -> dict:
    """Whether the paper's findings hold here (free-space RMSE against the labels, or the truth)."""
    by = {}
    for e in main:
        if e["table1"].get(ref) and e["table1"][ref].get("n"):
            by.setdefault(e["model"], e)
    rm = lambda m: by[m]["table1"][ref]["overall"]["rmse_mm"] if m in by else None
    out = {}
    for a, b in (("stnet", "ff"), ("ff", "tfe"), ("ff", "sfe")):
        if rm(a) is not None and rm(b) is not None:
            out[f"{a}_lt_{b}"] = bool(rm(a) < rm(b))
    for other in ("esn", "mossnet"):
        if "stnet" in by and other in by:
            a, b = by["stnet"]["table2"][ref], by[other]["table2"][ref]
            ls = set(a) & set(b)
            if ls:
                out[f"stnet_lt_{other}_all_loads"] = bool(all(a[l]["rmse_mm"] < b[l]["rmse_mm"] for l in ls))
    return out


# ---------------------------------------------------------------------------------------------
# plots


def _pick_frames(r: dict, per_load: int) -> list[int]:
    """Rows of r['data']: evenly spaced frames of each load (with truth when there is some)."""
    d = r["data"]
    ok = np.isfinite(d["truth_backbone"]).all((1, 2)) if r["has_truth"] else np.ones(len(d["load"]), bool)
    rows = []
    for li in range(len(r["manifest"]["loads"])):
        cand = np.flatnonzero((d["load"] == li) & ok)
        if len(cand):
            take = np.linspace(0, len(cand) - 1, min(per_load, len(cand))).round().astype(int)
            rows += cand[np.unique(take)].tolist()
    return rows


def _key(r: dict, row: int) -> tuple:
    d = r["data"]
    return (r["dataset"], int(d["session"][row]), int(d["frame_time_ns"][row]))


def _plots(runs: list[dict], main: list[dict], cfg: EvalConfig, notes: list[str]) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    main_runs = [r for r in runs if r["entry"] in main]
    # error along the backbone
    series = []
    for i, r in enumerate(main_runs):
        b = r["entry"]["backbone"]
        if b and b.get("n"):
            s = np.asarray(b["profile"]["s_m"]) * MX.MM
            lbl = TB.model_label(r["entry"])
            series.append({"x": s, "y": b["profile"]["mean_mm"], "label": f"{lbl} mean", "colour": i})
            series.append({"x": s, "y": b["profile"]["p95_mm"], "label": f"{lbl} p95", "colour": i, "dashed": True})
    if series:
        out["backbone_error.png"] = P.line_chart(series, "arc length s (mm)", "error (mm)",
                                                 "Bezier shape vs true backbone along the backbone (test frames)")
    if not main_runs:
        return out
    ref = main_runs[0]
    rows = _pick_frames(ref, cfg.frames_per_load)
    lookup = [{_key(r, k): k for k in range(len(r["data"]["load"]))} for r in main_runs]
    loads = ref["manifest"]["loads"]
    t_curve = np.linspace(0, 1, 60)
    first_t = {int(x): int(ref["data"]["frame_time_ns"][ref["data"]["session"] == x].min())
               for x in np.unique(ref["data"]["session"])}
    for li, load in enumerate(loads):
        frames = []
        for row in rows:
            if ref["data"]["load"][row] != li:
                continue
            key = _key(ref, row)
            t_s = (ref["data"]["frame_time_ns"][row] - first_t[int(ref["data"]["session"][row])]) * 1e-9
            fr = {"title": f"{load}, session {int(ref['data']['session'][row])}, t = {t_s:.2f} s",
                  "truth": ref["data"]["truth_backbone"][row].astype(float) * MX.MM if ref["has_truth"] else None,
                  "curves": [], "points": []}
            fr["points"].append(("labels", ref["data"]["targets"][row].astype(float) * MX.MM, 7))
            for i, r in enumerate(main_runs):
                k = lookup[i].get(key)
                if k is None:
                    continue
                if "control" in r:
                    curve = bezier.evaluate(r["control"][k:k + 1], t_curve)[0] * MX.MM
                    fr["curves"].append((TB.model_label(r["entry"]), curve, i))
                fr["points"].append((None, r["data"]["pred"][k] * MX.MM, i))
            frames.append(fr)
        if frames:
            out[f"shapes_{load}.png"] = P.shapes(frames, f"predicted Bezier (dashed) vs true backbone (black), "
                                                         f"load {load}: x-z (top), y-z (bottom), mm")
    # error over time along the test session with the most frames
    sess, counts = np.unique(ref["data"]["session"], return_counts=True)
    if len(sess):
        s0 = int(sess[np.argmax(counts)])
        series = []
        for i, r in enumerate(main_runs):
            if r["dataset"] != ref["dataset"]:
                continue
            d = r["data"]
            sel = np.flatnonzero(d["session"] == s0)
            sel = sel[np.argsort(d["frame_time_ns"][sel])]
            if not len(sel):
                continue
            gt = d["truth_backbone_at_markers"][sel] if r["has_truth"] else d["targets"][sel]
            err = MX.euclid_errors(d["pred"][sel], gt) * MX.MM
            t = (d["frame_time_ns"][sel] - ref["data"]["frame_time_ns"][ref["data"]["session"] == s0].min()) * 1e-9
            gaps = np.flatnonzero(np.diff(t) > 5 * np.median(np.diff(t))) + 1 if len(t) > 2 else []
            t, err = np.insert(t, gaps, np.nan), np.insert(err, gaps, np.nan)
            series.append({"x": t, "y": err, "label": TB.model_label(r["entry"]), "colour": i})
        if series:
            src = ref["manifest"]["sources"][s0]
            what = "truth" if ref["has_truth"] else "labels"
            out["error_over_time.png"] = P.line_chart(
                series, "time in session (s)", "mean marker error (mm)",
                f"error against the {what} over the test frames of {src.get('name', s0)} ({src.get('load')})")
    if cfg.attention:
        for i, r in enumerate(main_runs):
            if r["model"] != "stnet":
                continue
            try:
                png = _attention_plot(r, _pick_frames(r, 1), cfg)
            except Exception as exc:      # the model code may not be importable here; say so
                notes.append(f"{r['name']}: no attention maps ({type(exc).__name__}: {exc})")
                continue
            if png is None:
                notes.append(f"{r['name']}: the predictor has no attention(history, image) method")
            else:
                out[f"attention_{r['name']}.png"] = png
    return out


def _attention_plot(r: dict, rows: list[int], cfg: EvalConfig) -> bytes | None:
    from .runs import load_predictor

    pred = load_predictor(r["path"], cfg.device)
    fn = getattr(pred, "attention", None)
    if fn is None:
        return None
    d = r["data"]
    images, maps, titles = [], [], []
    root, manifest = Path(r["dataset"]), r["manifest"]
    for row in rows:
        split = r["splits"][int(d["split"][row])]
        arr = F.open_split(root, split, manifest, ("tendon_history", "images"))
        i = int(d["index"][row])
        hist = np.asarray(arr["tendon_history"][i:i + 1], np.float32)
        img = np.asarray(arr["images"][i:i + 1])
        m = np.asarray(fn(hist, img), np.float32)
        if m.ndim == 4:
            m = m[:, 0]
        images.append(img[0])
        maps.append(m[0])
        titles.append(f"{manifest['loads'][int(d['load'][row])]}")
    return P.attention(images, maps, titles, f"{r['name']}: FF spatial attention M over the input image")


# ---------------------------------------------------------------------------------------------
# the report


def build_report(run_dirs: list[str | Path], cfg: EvalConfig) -> tuple[dict, dict[str, bytes]]:
    """(report.json's object, PNG files by name)."""
    if not run_dirs:
        raise EvaluateError("no run folders given")
    runs = [load_run(p, cfg) for p in run_dirs]
    for r in runs:
        r["entry"] = evaluate_run(r, cfg)
    entries = [r["entry"] for r in runs]
    main = [e for e in entries if e["split_kind"] in MAIN_KINDS]
    notes: list[str] = []
    if not main:
        main = [e for e in entries if e["split_kind"] == "random"]
        if main:
            notes.append("no run on a blocked or per-load dataset: Tables I and II are on the random split")
    models = [e["model"] for e in main]
    for e in main:
        e["duplicate"] = models.count(e["model"]) > 1
    report = {
        "format": REPORT_FORMAT, "format_version": REPORT_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": {"splits": list(cfg.splits), "reparameterise": cfg.reparameterise,
                   "frames_per_load": cfg.frames_per_load},
        "runs": entries, "main": main,
        "unseen_load": _unseen(entries, main), "split_comparison": _split_comparison(entries, main),
        "orderings": _orderings(main), "orderings_truth": _orderings(main, "truth"), "notes": notes,
        "paper": {"table1": {c: {m: list(v) for m, v in row.items()} for c, row in TB.PAPER_TABLE1.items()},
                  "table2": TB.PAPER_TABLE2},
    }
    plots = _plots(runs, main, cfg, notes)
    report["plots"] = sorted(plots)
    return report, plots


def render_markdown(report: dict) -> str:
    L = [f"# Evaluation report", "", f"Created {report['created']} by `tdcr evaluate`. Errors in mm; "
         f"'labels' = against the dataset's labels (as the paper), 'truth' = against the simulator's "
         f"true backbone at the markers, 'paper' = the paper's value.", ""]
    L += ["## Runs", "", "| run | model | dataset | split kind | splits | frames | markers |", "|---|---|---|---|---|---:|---|"]
    for e in report["runs"]:
        L.append(f"| {e['name']} | {TB.MODEL_NAMES.get(e['model'], e['model'])} | {e['dataset']} | {e['split_kind']} | "
                 f"{', '.join(e['splits'])} | {e['n']} | {e['markers']} |")
    subset = {e["table1"]["subset"] for e in report["main"]}
    if report["main"]:
        L += ["", f"## Table I: RMSE per coordinate ({'free-space frames' if subset == {'free'} else 'frames: ' + ', '.join(sorted(subset))})", "",
              TB.markdown(*TB.table1_rows(report, "rmse_mm")), "",
              "## Table I: Max error per coordinate", "", TB.markdown(*TB.table1_rows(report, "max_mm")), "",
              "## Table II: RMSE per load condition", "", TB.markdown(*TB.table2_rows(report)), ""]
        bb = [e for e in report["main"] if e.get("backbone")]
        if bb:
            L += ["## Shape: Bezier through the predicted points vs the dense true backbone", "",
                  "| model | mean | max | tip mean | tip max | Bezier through the labels: mean | through the true points: mean |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
            for e in bb:
                b, lb, tb = e["backbone"], e.get("backbone_from_labels") or {}, e.get("backbone_from_truth_points") or {}
                L.append(f"| {TB.model_label(e)} | {b['mean_mm']:.3f} | {b['max_mm']:.3f} | {b['tip_mean_mm']:.3f} | "
                         f"{b['tip_max_mm']:.3f} | {lb.get('mean_mm', float('nan')):.3f} | {tb.get('mean_mm', float('nan')):.3f} |")
            L.append("")
        lt = [e for e in report["main"] if e.get("labels_vs_truth")]
        if lt:
            L += ["The labels' own error against the truth, all test frames (what a model predicting the truth "
                  "exactly would score against the labels): " + "; ".join(
                f"{e['name']}: RMSE {e['labels_vs_truth']['overall']['rmse_mm']:.3f}, max "
                f"{e['labels_vs_truth']['overall']['max_mm']:.3f}" for e in lt[:1]), ""]
    if report["unseen_load"]:
        L += ["## A load never seen in training (leave-one-load-out)", "", TB.markdown(*TB.unseen_rows(report)), ""]
    if report["split_comparison"]:
        L += ["## Random vs blocked split (RMSE against the labels, all test frames)", "",
              TB.markdown(*TB.split_rows(report)), ""]
    if report["orderings"]:
        truth = report.get("orderings_truth") or {}
        L += ["## The paper's orderings here (free-space RMSE)", "", "| ordering | against the labels | against the truth |",
              "|---|---|---|"] + [f"| `{k}` | {v} | {truth.get(k, '-')} |" for k, v in report["orderings"].items()] + [""]
    if report["plots"]:
        L += ["## Plots", ""] + [f"![{p}]({p})" for p in report["plots"]] + [""]
    notes = report["notes"] + [f"{e['name']}: {n}" for e in report["runs"] for n in e["notes"]]
    if notes:
        L += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(L)


def print_tables(report_json: dict | str | Path, file=None) -> None:
    """Table I (RMSE and Max) and Table II of a report in the terminal."""
    report = report_json if isinstance(report_json, dict) else json.loads(Path(report_json).read_text())
    file = file or sys.stdout
    if not report["main"]:
        print("no run on a blocked, per-load or random dataset to tabulate", file=file)
        return
    for title, rows in (("Table I: RMSE per coordinate, mm", TB.table1_rows(report, "rmse_mm")),
                        ("Table I: Max error per coordinate, mm", TB.table1_rows(report, "max_mm")),
                        ("Table II: RMSE per load condition, mm", TB.table2_rows(report))):
        print(f"\n{title}\n{TB.text(*rows)}", file=file)


def write_report(out: str | Path, report: dict, plots: dict[str, bytes], overwrite: bool = False) -> Path:
    """report.md, report.json and the PNGs into `out`, built beside it and renamed into place."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise EvaluateError(f"{out}: exists (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        for name, data in plots.items():
            write_bytes_atomic(tmp / name, data)
        write_bytes_atomic(tmp / "report.json", (json.dumps(report, indent=1, allow_nan=False) + "\n").encode())
        write_bytes_atomic(tmp / "report.md", render_markdown(report).encode())
        fsync_dir(tmp)
        publish_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _clean(o):
    """NaN -> None, numpy scalars -> Python (report.json is strict JSON)."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.integer):
        return int(o)
    return o


def evaluate(run_dirs: list[str | Path], out: str | Path, cfg: EvalConfig | None = None) -> dict:
    """Evaluate runs and write the report folder; returns report.json's object."""
    cfg = cfg or EvalConfig()
    out = Path(out)
    if out.exists() and not cfg.overwrite:
        raise EvaluateError(f"{out}: exists (pass --overwrite to replace it)")
    report, plots = build_report(run_dirs, cfg)
    report = _clean(report)
    write_report(out, report, plots, cfg.overwrite)
    return report


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tdcr evaluate", description="Evaluate trained runs (their "
                                 "predictions_<split>.npz against the dataset's labels and, for simulated "
                                 "sessions, the truth): Table I and II beside the paper's, Bezier shape errors, "
                                 "plots. Never re-trains. See docs/evaluation.md.")
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (runs/<name>, made by tdcr train)")
    ap.add_argument("--out", type=Path, required=True, help="report folder to create, e.g. reports/<name>")
    ap.add_argument("--split", action="append", default=[], help="test split to evaluate (repeatable; default: "
                    "'test' if the run has it, else every test* split it has predictions for)")
    ap.add_argument("--dataset", help="read this dataset instead of the one in run.json (same manifest)")
    ap.add_argument("--allow-dataset-mismatch", action="store_true",
                    help="evaluate even when the dataset's manifest differs from the run's")
    ap.add_argument("--frames-per-load", type=int, default=3, help="test frames per load in the shape plots")
    ap.add_argument("--no-attention", action="store_true", help="skip the attention maps (no model loading)")
    ap.add_argument("--reparameterise", type=int, default=0,
                    help="closest-point re-parameterisation iterations of the Bezier fit")
    ap.add_argument("--device", default="cpu", help="device for the attention maps")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing report folder")
    ap.add_argument("--quiet", action="store_true", help="do not print the tables")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = EvalConfig(splits=tuple(args.split), dataset=args.dataset,
                     allow_dataset_mismatch=args.allow_dataset_mismatch, frames_per_load=args.frames_per_load,
                     attention=not args.no_attention, reparameterise=args.reparameterise, device=args.device,
                     overwrite=args.overwrite)
    try:
        report = evaluate(args.runs, args.out, cfg)
    except (EvaluateError, F.DatasetError, ValueError) as exc:
        print(f"tdcr evaluate: {exc}", file=sys.stderr)
        return 1
    if not args.quiet:
        print_tables(report)
    print(f"report: {args.out / 'report.md'} ({len(report['plots'])} plots)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
