"""What both baselines share: reading the dataset's identity, run.json, test splits, errors."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from training import dataset_format as F
from training.runs import RunFolder, now_iso, sha256_file


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tdcr-shape")
    except PackageNotFoundError:
        return "unknown"


def arg(args: argparse.Namespace, name: str, default=None):
    """A flag of the common `tdcr train` set, or `default` when this Namespace lacks it (or it is None)."""
    v = getattr(args, name, None)
    return default if v is None else v


def test_splits(args: argparse.Namespace, manifest: dict) -> list[str]:
    """The splits to predict: `--test-splits` (list or comma string) or every split named test*."""
    want = arg(args, "test_splits")
    have = list(manifest["splits"])
    if want:
        names = [s.strip() for s in (want.split(",") if isinstance(want, str) else want) if s.strip()]
        missing = [s for s in names if s not in have]
        if missing:
            raise F.DatasetError(f"{Path(args.dataset) / F.MANIFEST}: no split {missing} (have {have})")
        return names
    return [s for s in have if s.startswith("test")]


def run_info(args: argparse.Namespace, run: RunFolder, *, model: str, profile: str, config: dict,
             manifest: dict, seed: int, device: str, started: str, **extra) -> dict:
    """The run.json fields every trainer writes (the rest of the file, if the CLI wrote one, is kept)."""
    root = Path(args.dataset)
    dims = manifest["dims"]
    info = {
        "model": model, "profile": profile, "config": config,
        "dataset": {"path": str(root), "manifest_sha256": sha256_file(root / F.MANIFEST)},
        "markers": list(manifest["markers"]), "history_T": int(dims["T"]),
        "image_hw": [int(dims["H"]), int(dims["W"])], "seed": int(seed), "device": device,
        "software_version": software_version(), "started": started,
        "normalisation": manifest.get("normalisation", {}),
        "calibration_ids": list(manifest.get("calibration_ids", [])),
        "rig_ids": list(manifest.get("rig_ids", [])),
        **extra,
    }
    if (run.path / "run.json").is_file():
        old = run.info()
        info["started"] = old.get("started", started)
        return run.update_info(**info)
    run.write_info(info)
    return info


def finish_info(run: RunFolder, train_s: float, **extra) -> dict:
    return run.update_info(ended=now_iso(), train_s=round(float(train_s), 3), **extra)


def rmse_mm(pred: np.ndarray, target: np.ndarray) -> float:
    """Root mean squared Euclidean marker error, mm (over samples and markers)."""
    d = np.asarray(pred, np.float64) - np.asarray(target, np.float64)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=-1))) * 1e3) if d.size else float("nan")


def coord_rmse_mm(pred: np.ndarray, target: np.ndarray) -> list[float]:
    """Per-coordinate (x, y, z) RMSE, mm, as the paper's Table I."""
    d = np.asarray(pred, np.float64) - np.asarray(target, np.float64)
    return [float(v) * 1e3 for v in np.sqrt(np.mean(d.reshape(-1, 3) ** 2, axis=0))]
