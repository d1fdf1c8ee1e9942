"""The run folder: the one contract between training, evaluation and live estimation.

A run folder `runs/<name>/` is written by `tdcr train` and only read afterwards:

- `run.json`: model kind, profile, resolved config, dataset path and manifest sha256, markers,
  history T, seed, device, software version, start and end times (see `docs/runs.md`).
- `metrics.jsonl`: one JSON object per line (an epoch, a fit, a search trial).
- `checkpoints/best.pt`, `checkpoints/last.pt` (models that have weights).
- `predictions_<split>.npz` for every test split (`predictions_test.npz` for the split `test`):
  `index` int64 [N] (sample index in that split), `points` float32 [N, K, 3] (metres,
  robot_base), `markers` int64 [K] (1-based marker numbers), `split` (the split's name).

Evaluation and estimation read run folders through this module; they never guess a model's
preprocessing. Which code trains or loads a model kind is data (`TRAINERS`, `PREDICTORS`), so the
CLI imports only the family it runs.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from tdcr.atomic import write_bytes_atomic

RUN_FORMAT = "tdcr-run"
RUN_FORMAT_VERSION = 1

# model kind -> "module:function"; the function is `train(args: argparse.Namespace, run: RunFolder)`
TRAINERS: dict[str, str] = {
    "stnet": "training.stnet.train:train_run",
    "ff": "training.stnet.train:train_run",
    "sfe": "training.stnet.train:train_run",
    "tfe": "training.stnet.train:train_run",
    "esn": "training.baselines.esn:train_run",
    "mossnet": "training.baselines.mossnet:train_run",
}

# model kind -> "module:function"; the function is `load(run: RunFolder, device: str) -> Predictor`
PREDICTORS: dict[str, str] = {
    "stnet": "training.stnet.predict:load_predictor",
    "ff": "training.stnet.predict:load_predictor",
    "sfe": "training.stnet.predict:load_predictor",
    "tfe": "training.stnet.predict:load_predictor",
    "esn": "training.baselines.esn:load_predictor",
    "mossnet": "training.baselines.mossnet:load_predictor",
}


class RunError(Exception):
    """A run folder that is missing, incomplete or of another format; the message names the file."""


class Predictor(Protocol):
    """A trained model as the rest of the toolkit sees it.

    Inputs are in the dataset's own units: `history` float32 [B, T, 4] tendon displacement in
    metres (not normalised), `image` uint8 [B, H, W, 3] (the dataset's crop), `session` int [B]
    (stateful models restart their state when it changes). Output: points [B, K, 3] in metres,
    robot_base, for `markers`.

    Optional: `attention(history, image) -> [B, h, w]` (ST-Net: the FF module's spatial attention
    map M for these inputs); `tdcr evaluate` draws it over the image when a predictor has it.
    """

    markers: list[int]

    def predict(self, history: np.ndarray, image: np.ndarray) -> np.ndarray: ...

    def reset(self) -> None: ...


def _resolve(spec: str) -> Callable[..., Any]:
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


def trainer(model: str) -> Callable[..., Any]:
    if model not in TRAINERS:
        raise RunError(f"unknown model {model!r} (known: {', '.join(TRAINERS)})")
    return _resolve(TRAINERS[model])


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    import io
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@dataclass(frozen=True)
class RunFolder:
    """A run folder on disk; every file in it is written atomically."""

    path: Path

    @classmethod
    def create(cls, path: str | Path, *, overwrite: bool = False, resume: bool = False) -> "RunFolder":
        """Make the folder; an existing one is refused unless `overwrite` (removed) or `resume` (kept)."""
        p = Path(path)
        if p.exists() and not resume:
            if not overwrite:
                raise RunError(f"{p}: run folder exists (use --overwrite to replace it, --resume to continue it)")
            shutil.rmtree(p)
        if resume and not (p / "run.json").is_file():
            raise RunError(f"{p / 'run.json'}: nothing to resume (no run.json)")
        (p / "checkpoints").mkdir(parents=True, exist_ok=True)
        return cls(p)

    @classmethod
    def open(cls, path: str | Path) -> "RunFolder":
        p = Path(path)
        if not (p / "run.json").is_file():
            raise RunError(f"{p}: not a run folder (no run.json)")
        run = cls(p)
        info = run.info()
        if info.get("format") != RUN_FORMAT:
            raise RunError(f"{p / 'run.json'}: field 'format' is {info.get('format')!r}, expected {RUN_FORMAT!r}")
        if int(info.get("format_version", -1)) > RUN_FORMAT_VERSION:
            raise RunError(f"{p / 'run.json'}: format_version {info.get('format_version')} is newer than "
                           f"this software reads ({RUN_FORMAT_VERSION})")
        return run

    # -- run.json -----------------------------------------------------------------------------

    def info(self) -> dict:
        f = self.path / "run.json"
        try:
            return json.loads(f.read_text())
        except FileNotFoundError:
            raise RunError(f"{f}: missing") from None
        except json.JSONDecodeError as exc:
            raise RunError(f"{f}: not JSON ({exc})") from None

    def write_info(self, info: dict) -> None:
        full = {"format": RUN_FORMAT, "format_version": RUN_FORMAT_VERSION, **info}
        write_bytes_atomic(self.path / "run.json", (json.dumps(full, indent=2, sort_keys=True) + "\n").encode())

    def update_info(self, **fields: Any) -> dict:
        info = self.info()
        info.update(fields)
        self.write_info(info)
        return info

    # -- metrics ------------------------------------------------------------------------------

    def append_metrics(self, row: dict) -> None:
        """One line per epoch/fit; appended and fsynced so a killed run keeps what it logged."""
        line = json.dumps(row, sort_keys=True) + "\n"
        with open(self.path / "metrics.jsonl", "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def metrics(self) -> list[dict]:
        f = self.path / "metrics.jsonl"
        if not f.exists():
            return []
        rows = []
        for n, line in enumerate(f.read_text().splitlines(), 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise RunError(f"{f}:{n}: not JSON ({exc})") from None
        return rows

    def truncate_metrics(self, keep: Callable[[dict], bool]) -> None:
        """Drop rows a resumed run will write again (those after its checkpoint)."""
        rows = [r for r in self.metrics() if keep(r)]
        write_bytes_atomic(self.path / "metrics.jsonl", "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode())

    # -- checkpoints --------------------------------------------------------------------------

    def checkpoint(self, name: str) -> Path:
        return self.path / "checkpoints" / f"{name}.pt"

    def save_checkpoint(self, name: str, state: dict) -> Path:
        import io

        import torch
        buf = io.BytesIO()
        torch.save(state, buf)
        out = self.checkpoint(name)
        write_bytes_atomic(out, buf.getvalue())
        return out

    def load_checkpoint(self, name: str, map_location: str = "cpu") -> dict:
        import torch
        f = self.checkpoint(name)
        if not f.is_file():
            raise RunError(f"{f}: missing")
        try:
            return torch.load(f, map_location=map_location, weights_only=False)
        except Exception as exc:  # a torn or foreign file
            raise RunError(f"{f}: cannot be read as a checkpoint ({exc})") from None

    # -- predictions --------------------------------------------------------------------------

    def predictions_path(self, split: str) -> Path:
        return self.path / f"predictions_{split}.npz"

    def save_predictions(self, split: str, index: np.ndarray, points: np.ndarray, markers: list[int],
                         **extra: np.ndarray) -> Path:
        index = np.asarray(index, np.int64)
        points = np.asarray(points, np.float32)
        if points.ndim != 3 or points.shape[0] != index.shape[0] or points.shape[1:] != (len(markers), 3):
            raise ValueError(f"predictions for {split}: points {points.shape} do not match index "
                             f"{index.shape} and {len(markers)} markers")
        arrays = {"index": index, "points": points, "markers": np.asarray(markers, np.int64),
                  "split": np.asarray(split), **extra}
        out = self.predictions_path(split)
        write_bytes_atomic(out, _npz_bytes(arrays))
        return out

    def load_predictions(self, split: str = "test") -> dict[str, np.ndarray]:
        f = self.predictions_path(split)
        if not f.is_file():
            have = sorted(p.name for p in self.path.glob("predictions_*.npz"))
            raise RunError(f"{f}: missing (have {have or 'none'})")
        with np.load(f, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
        for key in ("index", "points", "markers"):
            if key not in out:
                raise RunError(f"{f}: no array {key!r}")
        return out

    def prediction_splits(self) -> list[str]:
        return sorted(p.name[len("predictions_"):-len(".npz")] for p in self.path.glob("predictions_*.npz"))


def load_predictor(run_dir: str | Path, device: str = "cpu") -> Predictor:
    """The trained model of a run folder, ready for `predict`."""
    run = RunFolder.open(run_dir)
    model = run.info().get("model")
    if model not in PREDICTORS:
        raise RunError(f"{run.path / 'run.json'}: field 'model' is {model!r} (known: {', '.join(PREDICTORS)})")
    return _resolve(PREDICTORS[model])(run, device)


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
