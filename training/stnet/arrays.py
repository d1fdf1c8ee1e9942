"""A dataset's splits in memory for training: normalised histories and targets, resized images.

The datasets ST-Net trains on fit in memory at the model's input size (uint8 images), so an
epoch indexes tensors instead of re-reading and re-resizing the mapped files. Validation comes
from the dataset's `val` split, or is carved from the training split by whole blocks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from training.data import ShapeDataset
from training.dataset_format import DatasetError, open_split

from .model import prepare_images


@dataclass
class SplitData:
    name: str
    index: np.ndarray                 # int64 [N], sample index in the dataset split
    history: torch.Tensor             # float32 [N, T, 4], normalised
    targets: torch.Tensor             # float32 [N, K, 3], normalised
    targets_m: np.ndarray             # float32 [N, K, 3], metres, robot_base
    images: torch.Tensor | None       # uint8 [N, 3, S, S] at the model's input size

    def __len__(self) -> int:
        return len(self.index)

    def subset(self, rows: np.ndarray, name: str | None = None) -> "SplitData":
        rows = np.asarray(rows, np.int64)
        t = torch.from_numpy(rows)
        return SplitData(name or self.name, self.index[rows], self.history[t], self.targets[t],
                         self.targets_m[rows], None if self.images is None else self.images[t])


def load_split(root: str | Path, split: str, markers: list[int], image_size: int | None,
               chunk: int = 256) -> SplitData:
    """All samples of `split`; images resized to `image_size` (None: no images)."""
    ds = ShapeDataset(root, split, normalize=True, markers=markers, fields=("history", "target"))
    n = len(ds)
    if n == 0:
        raise DatasetError(f"{root}: split {split!r} has no samples")
    batch = ds[np.arange(n)]
    raw = ShapeDataset(root, split, markers=markers, fields=("target",))[np.arange(n)]["target"]
    history, targets = batch["history"].float().clone(), batch["target"].float().clone()
    for name, t in (("tendon_history", history), ("targets", targets)):
        if not torch.isfinite(t).all():
            raise DatasetError(f"{Path(root) / split / (name + '.npy')}: non-finite values")
    images = None
    if image_size is not None:
        mapped = open_split(root, split, ds.manifest, ("images",))["images"]
        images = torch.from_numpy(np.concatenate(
            [prepare_images(np.asarray(mapped[i:i + chunk]), image_size) for i in range(0, n, chunk)]))
    return SplitData(split, np.arange(n, dtype=np.int64), history, targets,
                     raw.numpy().astype(np.float32), images)


def carve_validation(root: str | Path, fraction: float, seed: int, split: str = "train") -> tuple[np.ndarray, np.ndarray]:
    """(train rows, val rows) of `split`: whole blocks drawn by `seed` go to validation.

    Training samples whose history window overlaps a validation block's time span (same session)
    are dropped, so no frame is seen by both.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"--val-fraction must be in (0, 1), got {fraction}")
    a = open_split(root, split, None, ("block", "session", "history_time_ns", "frame_time_ns"))
    block = np.asarray(a["block"]).astype(np.int64)
    session = np.asarray(a["session"]).astype(np.int64)
    t0 = np.asarray(a["history_time_ns"])[:, 0].astype(np.int64)
    t1 = np.asarray(a["frame_time_ns"]).astype(np.int64)
    keys = np.unique(np.stack([session, block], 1), axis=0)
    if len(keys) < 2:
        raise DatasetError(f"{root}: split {split!r} has {len(keys)} block(s); cannot carve a validation "
                           f"set from whole blocks (export with --val-fraction, or more cycles)")
    rng = np.random.default_rng(seed)
    n_val = int(np.clip(round(fraction * len(keys)), 1, len(keys) - 1))
    chosen = keys[np.sort(rng.choice(len(keys), n_val, replace=False))]
    is_val = np.zeros(len(block), bool)
    for s, b in chosen:
        is_val |= (session == s) & (block == b)
    drop = np.zeros(len(block), bool)
    for s, b in chosen:
        sel = (session == s) & (block == b)
        lo, hi = t0[sel].min(), t1[sel].max()
        drop |= (~is_val) & (session == s) & (t1 >= lo) & (t0 <= hi)
    train_rows = np.flatnonzero(~is_val & ~drop)
    val_rows = np.flatnonzero(is_val)
    if len(train_rows) == 0:
        raise DatasetError(f"{root}: no training samples left after carving validation blocks")
    return train_rows, val_rows
