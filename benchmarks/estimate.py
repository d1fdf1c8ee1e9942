"""`tdcr bench estimate --json`: live estimation on the simulated rig, and offline speed.

With no `--run`, a CPU-profile ST-Net is made first, through the toolkit's own steps: one
fake-rig session of the motion program (`capture.daemon.record_fake`, fast mode, with the
fake rig's own calibration: the simulated camera's truth and its marker colour model),
labelled by the labeller, exported (blocked split: whole motion cycles held out), trained with
`training.train.main(["--model", "stnet", "--profile", "cpu", ...])`. Then:

- live: a `--live-duration` session on the fake rig in real time at 30 fps running the program
  (`training.estimate.live.run_live`, the path of `tdcr estimate --rig fake`): `estimate_hz`,
  `skipped_frames`, `latency_p50_ms` / `latency_p95_ms` (frame mid-exposure -> estimate
  published, host clock; `arrival_p50_ms`: frame -> handed over by the capture, `compute_p50_ms`:
  preprocessing, model and shape fit), `live_rmse_truth_mm` (RMS 3D error of the estimated markers against
  /sim/truth's backbone points);
- offline: the model's test-split predictions against the simulator's truth at the same frames
  (`offline_test_rmse_truth_mm`) and against the labels (`offline_test_rmse_label_mm`), and
  `frames_per_s` of `tdcr estimate --recording` over the training session.

Without `training.stnet` (and no `--run`) it prints `{"skipped": reason}`.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def _missing() -> str | None:
    for mod in ("training.stnet", "training.train", "training.bezier"):
        try:
            if importlib.util.find_spec(mod) is None:
                return f"{mod} is not in this build (needed to train the CPU ST-Net and fit its shape)"
        except ModuleNotFoundError:
            return f"{mod} is not in this build"
    return None


def make_run(work: Path, args) -> tuple[Path, Path]:
    """Record, label, export, train: (run folder, the recording)."""
    from capture.daemon import record_fake
    from labeling.pipeline import label_session
    from training.export import ExportOptions, export_dataset
    from training.train import main as train_main

    rec_dir = work / "recordings"
    t0 = time.perf_counter()
    s = record_fake(args.load, out_dir=str(rec_dir), program=args.program, fast=True, status=False,
                    duration_s=args.train_duration, seed=args.seed, calibration=args.calibration)
    log.info("recorded %s (%d frames) in %.0f s", s.path, s.frames, time.perf_counter() - t0)
    label_session(s.path)
    ds = work / "dataset"
    export_dataset([s.path], ds, ExportOptions(history=args.history, image_size=(args.image_size, args.image_size),
                                               overwrite=True, progress=False))
    run = work / "run"
    argv = ["--model", "stnet", "--dataset", str(ds.resolve()), "--out", str(run), "--profile", "cpu",
            "--seed", str(args.seed), "--overwrite"]
    if args.epochs:
        argv += ["--epochs", str(args.epochs)]
    argv += list(args.train_arg or [])
    rc = train_main(argv)
    if rc:
        raise RuntimeError(f"training.train.main({argv}) exited {rc}")
    return run, Path(s.path)


def offline_test_rmse(model) -> dict:
    """The trainer's test predictions against the labels and the simulator's truth (mm)."""
    from training.data import ShapeDataset
    from training.estimate.source import read_session
    from training.runs import RunError, RunFolder

    try:
        pred = RunFolder.open(model.run_dir).load_predictions("test")
    except RunError as exc:
        return {"offline_test_note": str(exc)}
    ds = ShapeDataset(model.dataset_root, "test", markers=[int(m) for m in pred["markers"]],
                      fields=("target", "session", "frame_time_ns"))
    batch = ds[np.asarray(pred["index"], np.int64)]
    pts = np.asarray(pred["points"], float)
    tgt = batch["target"].numpy().astype(float)
    out = {"offline_test_samples": int(len(pts)),
           "offline_test_rmse_label_mm": float(np.sqrt(np.mean(np.sum((pts - tgt) ** 2, -1))) * 1e3)}
    truth_sq = []
    sessions: dict[int, dict] = {}
    for k, (si, t) in enumerate(zip(batch["session"].tolist(), batch["frame_time_ns"].tolist())):
        if si not in sessions:
            sessions[si] = read_session(ds.sources[si]["path"]).truth
        tr = sessions[si].get(int(t))
        if tr is not None:
            tp = tr[[int(m) - 1 for m in pred["markers"]]]
            truth_sq.append(np.mean(np.sum((pts[k] - tp) ** 2, -1)))
    if truth_sq:
        out["offline_test_rmse_truth_mm"] = float(np.sqrt(np.mean(truth_sq)) * 1e3)
    return out


def _open_rig(settings: dict):
    """training.estimate.live.OpenRig over the capture daemon, as `tdcr estimate --rig` opens it."""
    from capture.daemon import SessionConfig, open_session

    return open_session(SessionConfig(**settings))


def run(args) -> dict:
    import torch

    from training.estimate.live import LiveConfig, run_live
    from training.estimate.model import load_model, set_threads
    from training.estimate.offline import estimate_recording

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="tdcr-bench-estimate-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        if args.run:
            run_dir, recording = Path(args.run), (Path(args.recording) if args.recording else None)
        else:
            run_dir, recording = make_run(work, args)
        prep_s = time.perf_counter() - t0
        set_threads(args.threads)       # after training (which uses the machine's cores)
        model = load_model(run_dir)
        out: dict = {"model": model.name, "run": str(run_dir), "torch_threads": torch.get_num_threads(),
                     "prepare_s": round(prep_s, 1), "load": args.load, "program": args.program}
        if recording is not None:
            off = estimate_recording(recording, model, work / "offline.estimate.mcap", overwrite=True,
                                     progress=False)
            out.update({"frames_per_s": off["frames_per_s"], "offline_frames": off["estimates"],
                        "offline_compute_ms_mean": off["compute_ms_mean"],
                        "offline_session_rmse_truth_mm": off["rmse_truth_mm"]})
        out.update(offline_test_rmse(model))
        live = run_live(LiveConfig(rig="fake", program=args.program, load=args.load, duration_s=args.live_duration,
                                   fps=30, seed=args.seed + 1, viewer="none", status=False,
                                   calibration=args.calibration), model, _open_rig)
        for key in ("estimate_hz", "skipped_frames", "latency_p50_ms", "latency_p95_ms", "latency_max_ms",
                    "arrival_p50_ms", "compute_p50_ms", "live_rmse_truth_mm", "estimates", "frames", "frames_without_history", "history_restarts",
                    "capture_dropped", "duration_s"):
            out[key if key not in ("estimates", "frames", "duration_s") else f"live_{key}"] = live[key]
        ref = out.get("offline_test_rmse_truth_mm")
        if ref and live["live_rmse_truth_mm"] is not None:
            out["live_vs_offline_rmse"] = live["live_rmse_truth_mm"] / ref
        # the same program's frames estimated offline (all of them, training frames too): the
        # comparison that sees the same motion as the live session
        ses = out.get("offline_session_rmse_truth_mm")
        if ses and live["live_rmse_truth_mm"] is not None:
            out["live_vs_offline_session_rmse"] = live["live_rmse_truth_mm"] / ses
        out["goals"] = {"skipped_frames_0": live["skipped_frames"] == 0,
                        "latency_p95_le_50ms": (live["latency_p95_ms"] or 1e9) <= 50.0,
                        "live_rmse_within_10pct": (abs(out["live_vs_offline_rmse"] - 1.0) <= 0.10
                                                   if "live_vs_offline_rmse" in out else None)}
        return out
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr bench estimate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (the default output anyway)")
    ap.add_argument("--run", default=None, help="use this run folder instead of training one")
    ap.add_argument("--recording", default=None, help="with --run: recording for the offline frames_per_s")
    ap.add_argument("--calibration", default=None,
                    help="calibration.json of the fake rig's sessions (default: the rig's own, the simulated "
                         "camera's truth with its marker colour model)")
    ap.add_argument("--program", default="programs/cycles.yaml")
    ap.add_argument("--load", default="free")
    ap.add_argument("--train-duration", type=float, default=None, help="seconds recorded for training (default: "
                                                                       "the program's)")
    ap.add_argument("--live-duration", type=float, default=20.0, help="seconds of the live session")
    ap.add_argument("--history", type=int, default=10)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--epochs", type=int, default=None, help="training epochs (default: the cpu profile's)")
    ap.add_argument("--train-arg", action="append", metavar="ARG",
                    help="extra argument for tdcr train, repeatable (e.g. --train-arg=--pretrain-epochs=2)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for estimation (as tdcr estimate)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", default=None, help="work folder to keep (default: a temporary one, removed)")
    args = ap.parse_args(argv)
    if not args.run:
        reason = _missing()
        if reason:
            print(json.dumps({"skipped": reason}))
            return 0
    try:
        out = run(args)
    except Exception as exc:
        log.debug("bench failed", exc_info=True)
        print(f"tdcr bench estimate: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(out, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
