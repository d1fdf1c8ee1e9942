"""`tdcr bench train --json`: ST-Net, its ablations and the baselines trained and timed on CPU.

The data: fake-rig sessions in the free condition with the paper's protocol
(programs/cycles.yaml), recorded through the capture daemon, labelled by the labeller with the
simulated camera's calibration and exported with markers 3,4,5 and the default blocked 8:2
split; made once under --dir and reused (a dataset given with --dataset is used as it is).
Steps: the SFE pretrained once (`tdcr train --pretrain-sfe`), each model trained with the cpu
profile (models with an SFE reuse that encoder, frozen, features cached once in a shared cache),
one end-to-end epoch measured with --finetune-sfe, each model's inference timed at batch 1 on
one thread through its predictor; the baselines (ESN, MoSSNet) through their own `bench_rows`
(cpu profile; the ESN's `params` are its trained readout weights). RMSE: the Euclidean error of
the predicted marker points against the dataset's labels (`test_rmse_mm`) and against the
simulator's truth `truth_backbone_at_markers` where the dataset carries it (`test_rmse_truth_mm`). Training uses --threads threads (default 2).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MODELS = ("stnet", "ff", "sfe", "tfe")
BASELINES = ("esn", "mossnet")


def _available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def make_dataset(work: Path, sessions: int, program: str, image: int) -> Path:
    """Record, label and export the free-condition sessions (reused when already there)."""
    from training.dataset_format import read_manifest
    out = work / f"dataset-free-{sessions}x-{image}px"
    if (out / "manifest.json").is_file():
        read_manifest(out)
        return out
    from tdcr.calibration_file import save_calibration
    from capture.daemon import record_fake
    from labeling.pipeline import format_summary, label_sessions
    from labeling.simcal import sim_calibration
    from sim.world import SimWorld, WorldConfig
    from training.export import ExportOptions, export_dataset

    rec = work / "recordings"
    rec.mkdir(parents=True, exist_ok=True)
    cal_path = rec / "bench-train.calibration.json"
    save_calibration(sim_calibration(SimWorld(WorldConfig())), cal_path)
    paths = []
    for i in range(sessions):
        name = f"bench-train-free-{i}"
        p = rec / f"{name}.mcap"
        if not p.exists():
            for stale in (p, p.with_name(p.name + ".part"), p.with_name(f"{name}.labels.mcap")):
                stale.unlink(missing_ok=True)
            log.info("bench train: recording %s", name)
            p = Path(record_fake("free", str(rec), program, fast=True, calibration=str(cal_path),
                                 session_name=name, status=False, seed=i).path)
        paths.append(p)
    summary = label_sessions(paths, jobs=1, progress=False)
    if not summary.ok:
        raise RuntimeError("labelling failed: " + format_summary(summary))
    export_dataset(paths, out, ExportOptions(markers=(3, 4, 5), image_size=(image, image), progress=False, jobs=1))
    return out


def train(argv: list[str]) -> dict:
    from training import train as train_cli
    from training.runs import RunFolder
    out = argv[argv.index("--out") + 1]
    t0 = time.perf_counter()
    rc = train_cli.main(argv)
    if rc != 0:
        raise RuntimeError(f"tdcr train {' '.join(argv)} exited {rc}")
    run = RunFolder.open(out)
    return {"run": run, "wall_s": time.perf_counter() - t0}


TRUTH = "truth_backbone_at_markers"     # docs/datasets.md: the true backbone at the markers' arc lengths


def truth_array(dataset: Path, split: str, manifest: dict) -> np.ndarray | None:
    """The simulator's truth of the targets, when the export carries it ([N, K, 3] metres)."""
    if TRUTH not in manifest["arrays"][split]:
        return None
    return np.load(dataset / split / f"{TRUTH}.npy", mmap_mode="r")


def score(run, dataset: Path, manifest: dict) -> dict:
    """Test RMSE against the labels and, where the dataset has it, the truth (rows without truth left out)."""
    from training.data import ShapeDataset
    pred = run.load_predictions("test")
    markers = [int(m) for m in pred["markers"]]
    ds = ShapeDataset(dataset, "test", markers=markers, fields=("target",))
    target = ds[pred["index"]]["target"].numpy()
    err = lambda a, b: float(1e3 * np.sqrt(np.mean(np.sum((a.astype(np.float64) - b) ** 2, -1))))
    out = {"test_rmse_mm": round(err(pred["points"], target), 4), "test_n": int(len(target))}
    truth = truth_array(dataset, "test", manifest)
    if truth is not None:
        all_m = list(manifest["markers"])
        t = np.asarray(truth[pred["index"]], np.float64)[:, [all_m.index(m) for m in markers]]
        ok = np.isfinite(t).all(axis=(1, 2))
        if ok.any():
            out["test_rmse_truth_mm"] = round(err(pred["points"][ok], t[ok]), 4)
            out["test_n_truth"] = int(ok.sum())
    return out


def baseline_row(model: str, dataset: Path, manifest: dict, runs: Path, epochs: int | None) -> dict:
    """A baseline's own `bench_rows` (cpu profile, its measure of params and speed), scored like the others."""
    import torch
    from training.runs import RunFolder
    module = importlib.import_module(f"training.baselines.{model}")
    threads = torch.get_num_threads()
    try:
        row = module.bench_rows(dataset, runs, **({"epochs": epochs} if epochs and model == "mossnet" else {}))
    finally:
        torch.set_num_threads(threads)
    row.update(score(RunFolder.open(runs / model), dataset, manifest))
    return row


def infer_hz(run_dir, dataset: Path, n: int = 60) -> float:
    """Batch-1 predictions a second on one thread, through the run's predictor (median call)."""
    import torch
    from training.runs import load_predictor
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        p = load_predictor(run_dir)
        hist = np.load(dataset / "test" / "tendon_history.npy", mmap_mode="r")
        imgs = np.load(dataset / "test" / "images.npy", mmap_mode="r")
        p.reset()
        times = []
        for i in range(min(n + 5, len(hist))):
            h, im = np.asarray(hist[i:i + 1]), np.asarray(imgs[i:i + 1])
            t0 = time.perf_counter()
            p.predict(h, im)
            times.append(time.perf_counter() - t0)
        return round(1.0 / float(np.median(times[5:])), 1)
    finally:
        torch.set_num_threads(threads)


def paper_profile(T: int = 10, n_points: int = 3, n: int = 5) -> dict:
    n = max(1, n)
    """ST-Net at the paper's size (256 px, widths 64..1024): parameters and one-thread inference."""
    import torch
    from training.stnet.config import model_config
    from training.stnet.model import STNet, count_params
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        m = STNet(model_config("stnet", "paper", n_points=n_points, history_T=T)).eval()
        img = torch.randint(0, 255, (1, 3, 256, 256), dtype=torch.uint8)
        h = torch.zeros(1, T, 4)
        times = []
        with torch.inference_mode():
            for _ in range(n + 1):
                t0 = time.perf_counter()
                m(history=h, image=img)
                times.append(time.perf_counter() - t0)
        return {"params": count_params(m), "infer_hz_1core": round(1.0 / float(np.median(times[1:])), 2),
                "image_size": 256, "widths": list(m.cfg.widths)}
    finally:
        torch.set_num_threads(threads)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr bench train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (the default output)")
    ap.add_argument("--dataset", help="use this exported dataset instead of making one")
    ap.add_argument("--dir", default="runs/bench-train", help="work folder: recordings, dataset, runs, cache")
    ap.add_argument("--sessions", type=int, default=2, help="free-condition sessions to record")
    ap.add_argument("--program", default="programs/cycles.yaml", help="motion program of the sessions")
    ap.add_argument("--image", type=int, default=128, help="exported image side, px (the cpu profile uses 64)")
    ap.add_argument("--models", default=",".join(MODELS + BASELINES), help="models, comma-separated")
    ap.add_argument("--epochs", type=int, help="training epochs (default: the cpu profile's)")
    ap.add_argument("--pretrain-epochs", type=int, default=5, help="SFE pretraining epochs")
    ap.add_argument("--pretrain-samples", type=int, default=256, help="SFE pretraining images")
    ap.add_argument("--threads", type=int, default=2, help="torch threads for training")
    ap.add_argument("--train-args", default="", help="more `tdcr train` flags for every model, e.g. "
                    "'--image-size 32 --widths 8,16,32' (the JSON then describes that model, not the cpu profile)")
    ap.add_argument("--paper-iters", type=int, default=5, help="timed paper-profile inferences")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    import torch
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    work = Path(args.dir)
    t0 = time.perf_counter()
    dataset = Path(args.dataset) if args.dataset else make_dataset(work, args.sessions, args.program, args.image)
    from training.dataset_format import read_manifest
    manifest = read_manifest(dataset)
    data_s = time.perf_counter() - t0
    runs, cache = work / "runs", work / "cache"
    import shlex
    common = ["--dataset", str(dataset), "--overwrite", "--feature-cache", str(cache), *shlex.split(args.train_args)]
    epochs = ["--epochs", str(args.epochs)] if args.epochs else []
    models = [m for m in args.models.split(",") if m]
    out: dict = {"dataset": {"path": str(dataset), "counts": {k: v["total"] for k, v in manifest["counts"].items()},
                             "dims": manifest["dims"], "markers": manifest["markers"], "made_s": round(data_s, 1)},
                 "threads_train": args.threads, "threads_infer": 1, "profile": "cpu", "models": {},
                 "train_args": args.train_args,
                 "load_avg_start": [round(v, 2) for v in os.getloadavg()]}
    pre = runs / "sfe-pretrain"
    if any(m in ("stnet", "ff", "sfe") for m in models):
        r = train(["--model", "stnet", "--out", str(pre), "--pretrain-sfe", "--pretrain-epochs",
                   str(args.pretrain_epochs), "--pretrain-samples", str(args.pretrain_samples), *common])
        s = r["run"].info()["results"]["sfe"]
        out["sfe_pretrain_s_per_epoch"] = round(s["pretrain_s_per_epoch"], 2)
        out["sfe_pretrain"] = {"images": s["pretrain_images"], "epochs": s["pretrain_epochs_run"],
                               "val_loss": round(s["pretrain_val_loss"], 4), "s": s["pretrain_s"],
                               "perceptual": s["perceptual"]}
    for model in models:
        if model in BASELINES and not _available(f"training.baselines.{model}"):
            out["models"][model] = {"skipped": f"training.baselines.{model} is not in this build"}
            continue
        try:
            if model in BASELINES:
                row = baseline_row(model, dataset, manifest, runs, args.epochs)
            else:
                extra = ["--sfe-from", str(pre)] if model in ("stnet", "ff", "sfe") else []
                r = train(["--model", model, "--out", str(runs / model), *extra, *common, *epochs])
                info = r["run"].info()
                res = info.get("results") or {}
                row = {"params": res.get("params"), "train_s": info.get("train_s"),
                       **score(r["run"], dataset, manifest), "infer_hz_1core": infer_hz(r["run"].path, dataset),
                       "train_s_per_epoch": res.get("train_s_per_epoch"), "epochs": res.get("epochs_run"),
                       "best_epoch": res.get("best_epoch"), "features_s": res.get("features_s")}
        except Exception as exc:  # one model's failure is reported, the others still run
            log.warning("bench train: %s failed: %s", model, exc)
            out["models"][model] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        out["models"][model] = row
        log.info("bench train: %s %s", model, row)
    if "stnet" in out["models"] and "train_s_per_epoch" in out["models"]["stnet"]:
        out["train_s_per_epoch"] = out["models"]["stnet"]["train_s_per_epoch"]
        r = train(["--model", "stnet", "--out", str(runs / "stnet-e2e"), "--sfe-from", str(pre), "--finetune-sfe",
                   *common, "--epochs", "2"])
        out["train_s_per_epoch_e2e"] = r["run"].info()["results"]["train_s_per_epoch"]
    out["paper_profile"] = paper_profile(int(manifest["dims"]["T"]), len(manifest["markers"]), args.paper_iters)
    out["load_avg_end"] = [round(v, 2) for v in os.getloadavg()]
    out["bench_s"] = round(time.perf_counter() - t_start, 1)
    print(json.dumps(out, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
