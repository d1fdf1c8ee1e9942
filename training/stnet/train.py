"""Training ST-Net and its ablations into a run folder (`tdcr train --model stnet|ff|sfe|tfe`).

Stages: (1) SFE pretraining as an autoencoder (models with an SFE; skipped with --sfe-from,
which reuses another run's pretrained encoder); (2) supervised training, Adam, MSE on normalised
targets, early stopping and the best checkpoint on validation; (3) predictions of every test
split with the best checkpoint. With the SFE frozen (the CPU default) its features are cached.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from training.dataset_format import read_manifest
from training.runs import RunError, RunFolder, now_iso, sha256_file

from . import ddp
from .arrays import SplitData, carve_validation, load_split
from .config import PROFILES, TrainConfig, as_dict, model_config
from .features import cached_features
from .loop import Stage, StopFlag, fit
from .model import STNet, count_params
from .sfe import Encoder
from .plots import loss_curves, write_png
from .predict import predict_normalised
from .pretrain import load_encoder_state, pretrain_sfe

log = logging.getLogger(__name__)


class TrainError(Exception):
    """Bad input or a failed run; one line for the user."""


def _widths(text: str) -> tuple[int, ...]:
    try:
        w = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"widths must be comma-separated integers, got {text!r}") from None
    if not w or min(w) < 1:
        raise argparse.ArgumentTypeError(f"widths must be positive, got {text!r}")
    return w


def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("ST-Net and ablations (stnet, ff, sfe, tfe)")
    g.add_argument("--image-size", type=int, help="network input side in pixels (profile: cpu 64, paper 256)")
    g.add_argument("--widths", type=_widths, help="SFE channel widths per level, e.g. 16,32,64,128,256")
    g.add_argument("--norm", choices=("batch", "group", "none"), help="SFE normalisation layers (default batch)")
    g.add_argument("--patience", type=int, help="early stopping: epochs without a better validation loss")
    g.add_argument("--pretrain-epochs", type=int, help="SFE autoencoder epochs (0: no pretraining)")
    g.add_argument("--pretrain-samples", type=int,
                   help="pretrain on this many training images drawn by the seed (0: all; cpu profile 512)")
    g.add_argument("--perceptual-weight", type=float, help="alpha of the pretraining loss (paper 0.5)")
    g.add_argument("--ssim-weight", type=float, help="beta of the pretraining loss (paper 0.5)")
    g.add_argument("--pretrain-sfe", action="store_true",
                   help="only pretrain the SFE (a run folder that --sfe-from can reuse)")
    g.add_argument("--sfe-from", metavar="RUN", help="reuse the pretrained SFE of this run folder")
    g.add_argument("--finetune-sfe", action=argparse.BooleanOptionalAction, default=None,
                   help="train the SFE end to end (default: on for CUDA, frozen with cached features on CPU)")
    g.add_argument("--feature-cache", metavar="DIR", help="where frozen-SFE features are cached "
                   "(default: RUN/cache; share one between runs of the same dataset)")
    g.add_argument("--amp", action=argparse.BooleanOptionalAction, default=None,
                   help="mixed precision (default: on for CUDA)")


def resolve(args: argparse.Namespace, manifest: dict, device: torch.device):
    """(model config, train config, markers) from the profile, the flags and the dataset."""
    markers = [int(m) for m in (args.markers or manifest["markers"])]
    missing = [m for m in markers if m not in manifest["markers"]]
    if missing:
        raise TrainError(f"{args.dataset}: markers {missing} are not in the dataset (has {manifest['markers']})")
    over = {k: getattr(args, a) for k, a in (("image_size", "image_size"), ("widths", "widths"), ("norm", "norm"))
            if getattr(args, a, None) is not None}
    mcfg = model_config(args.model, args.profile, n_points=len(markers), history_T=int(manifest["dims"]["T"]), **over)
    tover = {k: getattr(args, k) for k in ("lr", "batch_size", "epochs", "patience", "pretrain_epochs",
                                           "perceptual_weight", "ssim_weight", "val_fraction", "pretrain_samples")
             if getattr(args, k, None) is not None}
    tover["finetune_sfe"] = bool(args.finetune_sfe) if args.finetune_sfe is not None else device.type == "cuda"
    tover["amp"] = (bool(args.amp) if args.amp is not None else True) and device.type == "cuda"
    tcfg = replace(PROFILES[args.profile].train, **tover)
    for name in ("lr", "batch_size", "epochs"):
        if getattr(tcfg, name) <= 0:
            raise TrainError(f"--{name.replace('_', '-')} must be positive, got {getattr(tcfg, name)}")
    if mcfg.sfe:
        try:
            Encoder(mcfg.widths, mcfg.norm).out_shape(mcfg.image_size)
        except ValueError as exc:
            raise TrainError(f"--image-size/--widths: {exc}") from None
    return mcfg, tcfg, markers


def _normalisation(manifest: dict, markers: list[int]) -> dict:
    from training.data import ShapeDataset      # the statistics exactly as ShapeDataset applies them
    stats = manifest.get("normalisation", {})
    all_m = list(manifest["markers"])
    mk = [all_m.index(m) for m in markers]
    hm, hs = ShapeDataset._stat(stats.get("tendon_history"), (4,))
    tm, ts = ShapeDataset._stat(stats.get("targets"), (len(all_m), 3))
    im, is_ = ShapeDataset._stat(stats.get("images"), (3,))
    return {"tendon_history": {"mean": hm.tolist(), "std": hs.tolist()},
            "targets": {"mean": tm[mk].tolist(), "std": ts[mk].tolist()},
            "images": {"mean": im.tolist(), "std": is_.tolist(), "units": "[0, 1] per channel"},
            "computed_on": stats.get("computed_on")}


def rmse_m(pred: np.ndarray, target: np.ndarray) -> float:
    """Root mean square of the points' Euclidean errors (metres)."""
    return float(np.sqrt(np.mean(np.sum((np.asarray(pred, np.float64) - target) ** 2, axis=-1))))


def _check_resume(old: dict, new: dict) -> None:
    for key, what in (("model", "model"), ("markers", "markers"), ("history_T", "history T")):
        if old.get(key) != new[key]:
            raise TrainError(f"--resume: the run's {what} is {old.get(key)!r}, this dataset/flags give {new[key]!r}")
    if old.get("dataset", {}).get("manifest_sha256") != new["dataset"]["manifest_sha256"]:
        raise TrainError(f"--resume: dataset manifest differs from the run's ({old.get('dataset', {}).get('path')})")
    diff = sorted(k for part in ("model", "train") for k in set(old["config"][part]) | set(new["config"][part])
                  if old["config"][part].get(k) != new["config"][part].get(k))
    if diff or old.get("seed") != new["seed"]:
        raise TrainError(f"--resume: settings differ from the run's ({', '.join(diff) or 'seed'}); "
                         f"resume with the same flags")


def train_run(args: argparse.Namespace, run: RunFolder) -> dict:
    t_start = time.perf_counter()
    ctx = ddp.init(args.device)
    root = Path(args.dataset)
    manifest = read_manifest(root)       # `tdcr train` checked the dataset against it (unless --no-check)
    mcfg, tcfg, markers = resolve(args, manifest, ctx.device)
    seed = int(args.seed)
    info = {
        "model": args.model, "profile": args.profile,
        "config": {"model": as_dict(mcfg), "train": as_dict(tcfg), "sfe_from": args.sfe_from, "pretrain_only": bool(args.pretrain_sfe)},
        "dataset": {"path": str(root), "manifest_sha256": sha256_file(root / "manifest.json")},
        "markers": markers, "history_T": int(manifest["dims"]["T"]),
        "image_hw": [int(manifest["dims"]["H"]), int(manifest["dims"]["W"])],
        "seed": seed, "device": str(ctx.device), "world_size": ctx.world,
        "software_version": _software_version(), "torch": torch.__version__,
        "normalisation": _normalisation(manifest, markers),
        "calibration_ids": manifest.get("calibration_ids", []), "rig_ids": manifest.get("rig_ids", []),
        "units": {"predictions": "m", "frame": manifest.get("frame", "robot_base")},
    }
    if args.resume:
        old = run.info()
        _check_resume(old, info)
        info = {**old, **{k: v for k, v in info.items() if k not in ("started",)}}
    else:
        info.update(started=now_iso(), ended=None, train_s=None)
    if ctx.main:
        run.write_info(info)

    torch.manual_seed(seed)
    need_images = mcfg.sfe
    train_full = load_split(root, "train", markers, mcfg.image_size if need_images else None)
    if "val" in manifest["splits"]:
        train, val = train_full, load_split(root, "val", markers, mcfg.image_size if need_images else None)
        val_info = {"source": "split val", "n": len(val)}
    else:
        try:
            tr, va = carve_validation(root, tcfg.val_fraction, seed)
        except ValueError as exc:
            raise TrainError(str(exc)) from None
        train, val = train_full.subset(tr), train_full.subset(va, "val")
        val_info = {"source": "carved from train blocks", "fraction": tcfg.val_fraction, "n": len(val),
                    "train_rows_dropped_at_borders": len(train_full) - len(tr) - len(va)}
    log.info("%s: %d training, %d validation samples (%s)", root, len(train), len(val), val_info["source"])

    model = STNet(mcfg, info["normalisation"]["images"]["mean"], info["normalisation"]["images"]["std"]).to(ctx.device)
    results: dict = {"params": count_params(model), "validation": val_info}
    with StopFlag() as stop:
        if mcfg.sfe:
            results["sfe"] = _sfe_stage(args, run, ctx, model, mcfg, tcfg, train, val, info, seed, stop)
            if "perceptual" in results["sfe"]:           # one line: on (which weights) or off (why)
                info["config"]["perceptual_term"] = results["sfe"]["perceptual"]
        if args.pretrain_sfe:
            info.update(ended=now_iso(), train_s=round(time.perf_counter() - t_start, 2), results=results)
            if ctx.main:
                run.write_info(info)
            return info
        frozen = mcfg.sfe and not tcfg.finetune_sfe
        feats = {}
        if frozen:
            for p in model.sfe.parameters():
                p.requires_grad_(False)
            cache = Path(args.feature_cache) if args.feature_cache else run.path / "cache"
            t0 = time.perf_counter()
            full = cached_features(model, train_full.images, cache, info["dataset"]["manifest_sha256"], "train", ctx)
            if "val" in manifest["splits"]:
                feats["val"] = cached_features(model, val.images, cache, info["dataset"]["manifest_sha256"], "val", ctx)
                feats["train"] = full
            else:
                feats["train"], feats["val"] = full[torch.from_numpy(tr)], full[torch.from_numpy(va)]
            results["features_s"] = round(time.perf_counter() - t0, 3)
        summary = _supervised(run, ctx, model, tcfg, train, val, feats, info, seed, stop)
        results.update(summary)

    best = run.load_checkpoint("best", map_location=str(ctx.device))
    model.load_state_dict(best["model"])
    results["best_epoch"] = int(best["epoch"])
    ctx.barrier()
    best_row = [r for r in run.metrics() if r.get("stage") == "train" and r.get("epoch") == results["best_epoch"]]
    if best_row:
        results["val_rmse_mm"] = round(best_row[-1]["val_rmse_mm"], 4)
    tests = list(args.test_splits) if args.test_splits else [s for s in manifest["splits"] if s.startswith("test")]
    results["test"] = {}
    for split in tests:
        if split not in manifest["splits"]:
            raise TrainError(f"--test-splits: {root} has no split {split!r} (have {manifest['splits']})")
        data = load_split(root, split, markers, mcfg.image_size if need_images else None)
        f = cached_features(model, data.images, Path(args.feature_cache) if args.feature_cache else run.path / "cache",
                            info["dataset"]["manifest_sha256"], split, ctx) if frozen else None
        if ctx.main:
            points = _to_metres(predict_normalised(model, data.history, data.images, f, ctx.device).numpy(), info)
            run.save_predictions(split, data.index, points, markers)
            results["test"][split] = {"n": len(data), "rmse_mm": round(1e3 * rmse_m(points, data.targets_m), 4)}
            log.info("%s: RMSE %.3f mm over %d samples (best epoch %d)", split,
                     results["test"][split]["rmse_mm"], len(data), results["best_epoch"] + 1)
    info.update(ended=now_iso(), train_s=round(time.perf_counter() - t_start, 2), results=results)
    if ctx.main:
        run.write_info(info)
        _loss_png(run)
    return info


def _to_metres(pred_norm: np.ndarray, info: dict) -> np.ndarray:
    n = info["normalisation"]["targets"]
    return (pred_norm * np.asarray(n["std"], np.float32) + np.asarray(n["mean"], np.float32)).astype(np.float32)


def _sfe_stage(args, run, ctx, model, mcfg, tcfg, train: SplitData, val: SplitData, info, seed, stop) -> dict:
    if args.sfe_from:
        try:
            src = RunFolder.open(args.sfe_from)
            model.sfe.load_state_dict(load_encoder_state(src, mcfg))
        except RunError as exc:
            raise TrainError(f"--sfe-from: {exc}") from None
        log.info("SFE: pretrained encoder of %s", args.sfe_from)
        return {"pretrained": "from " + str(args.sfe_from)}
    if tcfg.pretrain_epochs <= 0:
        log.info("SFE: not pretrained (--pretrain-epochs 0), random initialisation")
        return {"pretrained": "no"}
    images = train.images
    if tcfg.pretrain_samples and tcfg.pretrain_samples < len(images):
        rows = np.sort(np.random.default_rng(seed).choice(len(images), tcfg.pretrain_samples, replace=False))
        images = images[torch.from_numpy(rows)]
    t0 = time.perf_counter()
    state, summary = pretrain_sfe(run, ctx, mcfg, tcfg, images, val.images,
                                  np.asarray(info["normalisation"]["images"]["mean"]),
                                  np.asarray(info["normalisation"]["images"]["std"]), seed=seed, stop=stop)
    model.sfe.load_state_dict(state)
    return {"pretrained": "in this run", "pretrain_images": len(images), "pretrain_epochs_run": summary["epochs"],
            "pretrain_best_epoch": summary["best_epoch"], "pretrain_val_loss": summary["best_val"],
            "pretrain_s_per_epoch": summary["s_per_epoch"], "pretrain_s": round(time.perf_counter() - t0, 2),
            "perceptual": summary["perceptual"]}


def _supervised(run, ctx, model: STNet, tcfg: TrainConfig, train: SplitData, val: SplitData, feats: dict,
                info: dict, seed: int, stop: StopFlag) -> dict:
    dev = ctx.device
    frozen = bool(feats)
    torch.manual_seed(seed + 1)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    wrapped: nn.Module = model
    if ctx.distributed:
        if dev.type == "cuda" and not frozen:
            wrapped = nn.SyncBatchNorm.convert_sync_batchnorm(model)
        wrapped = nn.parallel.DistributedDataParallel(wrapped, device_ids=[dev] if dev.type == "cuda" else None)
    n_feat = model.head.fc.in_features
    p = model.head.p

    def inputs(data: SplitData, rows: torch.Tensor, f: torch.Tensor | None) -> dict:
        kw = {"history": data.history[rows].to(dev, non_blocking=True)}
        if model.sfe is not None:
            if f is not None:
                kw["features"] = f[rows].to(dev, non_blocking=True)
            else:
                kw["image"] = data.images[rows].to(dev, non_blocking=True)
        return kw

    def step_loss(rows, lo, hi, n_global, gen):
        r = torch.from_numpy(rows)
        keep = None
        if p > 0:
            keep = (torch.rand(n_global, n_feat, generator=gen, device=dev) >= p)[lo:hi]
        if frozen:
            model.sfe.eval()
        out = wrapped(**inputs(train, r, feats.get("train")), keep=keep)
        return ((out.float() - train.targets[r].to(dev)) ** 2).flatten(1).mean(1)

    def validate() -> dict:
        pred = predict_normalised(model, val.history, val.images, feats.get("val"), dev)
        loss = float(((pred - val.targets) ** 2).mean())
        return {"val_loss": loss, "val_rmse_mm": 1e3 * rmse_m(_to_metres(pred.numpy(), info), val.targets_m)}

    stage = Stage("train", "last", "best", tcfg.epochs, tcfg.patience, tcfg.batch_size, len(train), stream=0)
    t0 = time.perf_counter()
    summary = fit(run, ctx, stage, model, wrapped, opt, step_loss, validate, seed=seed, stop=stop, amp=tcfg.amp)
    return {"epochs_run": summary["epochs"], "val_loss": summary["best_val"],
            "train_s_per_epoch": summary["s_per_epoch"], "sfe_frozen": frozen,
            "supervised_s": round(time.perf_counter() - t0, 2)}


def _loss_png(run: RunFolder) -> None:
    rows = run.metrics()
    series = {}
    for stage in ("pretrain", "train"):
        rs = [r for r in rows if r.get("stage") == stage]
        if rs:
            series[f"{stage} train"] = [(r["epoch"], r["train_loss"]) for r in rs]
            series[f"{stage} val"] = [(r["epoch"], r["val_loss"]) for r in rs]
    write_png(run.path / "loss_curve.png", loss_curves(series, f"{run.info().get('model')} loss (log scale)"))


def _software_version() -> str:
    try:
        from importlib.metadata import version
        return version("tdcr-shape")
    except Exception:
        from tdcr import __version__
        return __version__
