"""PyTorch access to an exported dataset (`tdcr export`), straight from the memory-mapped arrays.

`ShapeDataset(root, "train")[i]` is a dict of tensors that share memory with the mapped files
(no copy until the batch is stacked); `make_loader` reads a whole batch with one fancy-indexed
read per array instead of stacking samples one by one. Arrays are opened lazily in each process,
so DataLoader workers map the files themselves rather than receiving pickled copies.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, Dataset, RandomSampler, SequentialSampler

from .dataset_format import DatasetError, open_split, read_manifest

# sample key -> array name in the dataset
FIELDS = {
    "history": "tendon_history",     # float32 [T, 4], m (normalised if asked)
    "image": "images",               # uint8 [3, H, W] (float32 in [0, 1] with image_float)
    "target": "targets",             # float32 [K, 3], m, robot_base (normalised if asked)
    "load": "load",                  # int, index into dataset.loads
    "session": "session",            # int, index into dataset.sources
    "frame_time_ns": "frame_time_ns",
}


def _tensor(a: np.ndarray) -> torch.Tensor:
    """A tensor over a (read-only, memory-mapped) numpy array without copying it.

    Tensors over read-only maps must not be written in place; every transform here makes a new one.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return torch.from_numpy(a)


class ShapeDataset(Dataset):
    """One or more splits of a dataset directory.

    normalize: tendon history and targets as (x - mean) / std with the manifest's training
    statistics (undo with `denormalize_target`). image_float: images as float32 CHW in [0, 1]
    (normalised per channel too when `normalize`). markers: a subset of the dataset's markers
    (1-based numbers as in the manifest). fields: which sample keys to return.
    """

    def __init__(self, root: str | Path, split: str | Sequence[str] = "train", *, normalize: bool = False,
                 image_float: bool = False, markers: Sequence[int] | None = None,
                 fields: Sequence[str] = tuple(FIELDS)) -> None:
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        self.splits = [split] if isinstance(split, str) else list(split)
        for s in self.splits:
            if s not in self.manifest["splits"]:
                raise DatasetError(f"{self.root}: no split {s!r} (have {self.manifest['splits']})")
        unknown = set(fields) - set(FIELDS)
        if unknown:
            raise ValueError(f"unknown fields {sorted(unknown)} (known: {list(FIELDS)})")
        self.fields = tuple(fields)
        self.normalize = normalize
        self.image_float = image_float
        all_markers = list(self.manifest["markers"])
        self.markers = list(markers) if markers is not None else all_markers
        missing = [m for m in self.markers if m not in all_markers]
        if missing:
            raise DatasetError(f"{self.root}: markers {missing} are not in the dataset (has {all_markers})")
        self._mk = np.array([all_markers.index(m) for m in self.markers], dtype=np.int64)
        self._all_markers = self.markers == all_markers
        sizes = [int(self.manifest["counts"][s]["total"]) for s in self.splits]
        self._offsets = np.cumsum([0] + sizes)
        stats = self.manifest.get("normalisation", {})
        self.history_mean, self.history_std = self._stat(stats.get("tendon_history"), (4,))
        tm, ts = self._stat(stats.get("targets"), (len(all_markers), 3))
        self.target_mean, self.target_std = tm[self._mk], ts[self._mk]
        self.image_mean, self.image_std = self._stat(stats.get("images"), (3,))
        self._maps: list[dict[str, np.ndarray]] | None = None

    @staticmethod
    def _stat(entry: dict | None, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        if not entry or entry.get("mean") is None:
            return np.zeros(shape, np.float32), np.ones(shape, np.float32)
        mean = np.asarray(entry["mean"], np.float32).reshape(shape)
        std = np.asarray(entry["std"], np.float32).reshape(shape)
        return mean, np.where(std > 1e-12, std, 1.0).astype(np.float32)

    # -- arrays, opened per process -----------------------------------------------------------

    def _arrays(self) -> list[dict[str, np.ndarray]]:
        if self._maps is None:
            names = tuple(FIELDS[f] for f in self.fields)
            self._maps = [open_split(self.root, s, self.manifest, names) for s in self.splits]
        return self._maps

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_maps"] = None
        return state

    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def loads(self) -> list[str]:
        return list(self.manifest["loads"])

    @property
    def sources(self) -> list[dict]:
        return list(self.manifest["sources"])

    @property
    def dims(self) -> dict:
        return dict(self.manifest["dims"])

    # -- samples -----------------------------------------------------------------------------

    def _locate(self, i: int) -> tuple[int, int]:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"index {i} out of range for {n} samples")
        part = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return part, i - int(self._offsets[part])

    def _convert(self, key: str, a: np.ndarray, batched: bool) -> torch.Tensor:
        if key == "target" and not self._all_markers:
            a = a[..., self._mk, :]
        if key == "image":
            t = _tensor(a).movedim(-1, -3)                 # HWC -> CHW, a view
            if self.image_float:
                t = t.to(torch.float32) / 255.0
                if self.normalize:
                    shape = (3, 1, 1)
                    t = (t - torch.from_numpy(self.image_mean).view(shape)) / torch.from_numpy(self.image_std).view(shape)
            return t
        if key == "history" and self.normalize:
            return (_tensor(a) - torch.from_numpy(self.history_mean)) / torch.from_numpy(self.history_std)
        if key == "target" and self.normalize:
            return (_tensor(a) - torch.from_numpy(self.target_mean)) / torch.from_numpy(self.target_std)
        if key in ("load", "session", "frame_time_ns"):
            return torch.as_tensor(np.asarray(a, dtype=np.int64))
        return _tensor(a)

    def __getitem__(self, index):
        """An int gives one sample; a list/array of ints gives a batch (one read per array)."""
        if isinstance(index, (int, np.integer)):
            part, row = self._locate(int(index))
            maps = self._arrays()[part]
            return {k: self._convert(k, maps[FIELDS[k]][row], False) for k in self.fields}
        return self._batch(np.asarray(index, dtype=np.int64))

    def _batch(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        n = len(self)
        idx = np.where(idx < 0, idx + n, idx)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"batch index out of range for {n} samples")
        maps = self._arrays()
        part = np.searchsorted(self._offsets, idx, side="right") - 1
        out: dict[str, list[np.ndarray]] = {k: [] for k in self.fields}
        order = np.argsort(idx, kind="stable")     # read in file order, then restore batch order
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(order))
        sidx, spart = idx[order], part[order]
        for p in np.unique(spart):
            rows = sidx[spart == p] - self._offsets[p]
            for k in self.fields:
                out[k].append(np.asarray(maps[p][FIELDS[k]][rows]))
        return {k: self._convert(k, np.concatenate(v)[inverse], True) for k, v in out.items()}

    def trace(self, index: int) -> dict:
        """Where sample `index` came from: split and row, source recording, frame time and number."""
        part, row = self._locate(int(index))
        split = self.splits[part]
        arrays = open_split(self.root, split, self.manifest, ("session", "frame_time_ns", "frame_number"))
        src = self.manifest["sources"][int(arrays["session"][row])]
        return {"split": split, "row": row, "recording": src["path"], "sha256": src["sha256"],
                "labels": src["labels_path"], "frame_time_ns": int(arrays["frame_time_ns"][row]),
                "frame_number": int(arrays["frame_number"][row]), "load": src["load"]}

    def denormalize_target(self, t: torch.Tensor) -> torch.Tensor:
        """Normalised targets (or predictions) back to metres."""
        return t * torch.from_numpy(self.target_std).to(t) + torch.from_numpy(self.target_mean).to(t)

    def denormalize_history(self, h: torch.Tensor) -> torch.Tensor:
        return h * torch.from_numpy(self.history_std).to(h) + torch.from_numpy(self.history_mean).to(h)


def frame_preprocessor(root: str | Path, calibration_id: str | None = None, camera=None,
                       robot: dict | None = None):
    """rgb (HxWx3 uint8) -> the dataset's image (H'xW'x3 uint8): the same crop and resize.

    For live estimation: frames of a calibration the dataset was made with get that session's
    crop; for another calibration pass `camera` (training.export_crop.CameraModel) and the robot
    description (robot.json), and the crop is computed with the dataset's options.
    """
    from .export_crop import Workspace, crop_resize, workspace_crop

    manifest = read_manifest(root)
    opts = manifest["options"]
    size = (int(manifest["dims"]["W"]), int(manifest["dims"]["H"]))
    if camera is not None:
        if opts.get("crop"):
            box = tuple(int(v) for v in opts["crop"])
        else:
            radius = opts.get("workspace_radius_m")
            if radius:
                ws = Workspace(float(radius), 0.0, float(opts.get("max_bend_deg", 180.0)))
            else:
                if not robot or not robot.get("length"):
                    raise DatasetError("frame_preprocessor: a new camera needs the robot description "
                                       "(robot.json with 'length')")
                extra = max(float(robot.get("disk_radius", 0.0)), float(robot.get("marker_radius", 0.0)))
                ws = Workspace(float(robot["length"]), extra, float(opts.get("max_bend_deg", 180.0)))
            box = workspace_crop(camera, ws, size, float(opts.get("crop_margin", 0.05)))
    else:
        crops = {tuple(s["crop"]) for s in manifest["sources"]
                 if calibration_id is None or s["calibration_id"] == calibration_id}
        if not crops:
            raise DatasetError(f"{root}: no source with calibration {calibration_id!r} "
                               f"(have {sorted({s['calibration_id'] for s in manifest['sources']})}); "
                               f"pass camera= to compute a crop")
        if len(crops) > 1:
            raise DatasetError(f"{root}: sources use {len(crops)} different crops; name the calibration_id")
        box = crops.pop()

    def preprocess(rgb: np.ndarray) -> np.ndarray:
        return crop_resize(rgb, box, size)

    preprocess.box = box  # type: ignore[attr-defined]
    return preprocess


def make_loader(dataset: ShapeDataset, batch_size: int = 64, shuffle: bool = True, num_workers: int = 0,
                seed: int = 0, drop_last: bool = False, **kwargs) -> DataLoader:
    """A DataLoader that fetches each batch with one read per array (seeded shuffling)."""
    generator = torch.Generator().manual_seed(int(seed))
    base = RandomSampler(dataset, generator=generator) if shuffle else SequentialSampler(dataset)
    sampler = BatchSampler(base, batch_size=batch_size, drop_last=drop_last)
    return DataLoader(dataset, sampler=sampler, batch_size=None, num_workers=num_workers,
                      persistent_workers=num_workers > 0, **kwargs)
