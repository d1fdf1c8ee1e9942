"""Tiny datasets in `tdcr export` format written straight with numpy, and run folders with
predictions of known errors, for the evaluation tests.

The true backbone of every sample is a 4th-order Bezier curve from the base with known controls,
sampled at s / L (so a Bezier fit through exact points on it has no backbone error); the labels
are the true backbone points at the markers plus a known constant offset.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from training import bezier
from training import dataset_format as F
from training.runs import RunFolder, sha256_file

LENGTH = 0.1
MARKER_S = [0.02, 0.04, 0.06, 0.08, 0.1]
M_DENSE = 21
LABEL_OFFSET = np.array([0.0001, 0.0, 0.0])        # labels sit 0.1 mm off the truth in x


def true_controls(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c = np.zeros((n, 5, 3))
    c[:, 1:, 2] = [0.025, 0.05, 0.075, 0.1]
    c[:, 2:, :2] = rng.normal(0, 0.01, (n, 3, 2)).cumsum(1)
    return c


def write_tiny_dataset(root: Path, *, loads=("free", "fe1"), per_split=None, markers=(1, 2, 3, 4, 5),
                       split_kind="blocked", test_load=None, truth=True, T=3, HW=(16, 16), seed=0) -> Path:
    """A dataset directory with manifest, splits 'train' and 'test' (or `per_split` {name: n per load})."""
    root = Path(root)
    per_split = per_split or {"train": 6, "test": 8}
    rng = np.random.default_rng(seed)
    H, W = HW
    mk = np.asarray(markers) - 1
    manifest_arrays, counts = {}, {}
    s_dense = np.linspace(0, LENGTH, M_DENSE)
    t0 = 1_750_000_000_000_000_000
    for si, (name, n_per_load) in enumerate(per_split.items()):
        (root / name).mkdir(parents=True)
        split_loads = [test_load] if (split_kind == "leave-one-load-out" and name.startswith("test")) else \
            [name.split("_", 1)[1]] if split_kind == "per-load" else \
            [l for l in loads if not (split_kind == "leave-one-load-out" and l == test_load)]
        load_idx = np.repeat([loads.index(l) for l in split_loads], n_per_load)
        n = len(load_idx)
        ctrl = true_controls(n, seed + 17 * si)
        at = bezier.evaluate(ctrl, np.asarray(MARKER_S) / LENGTH)[:, mk]
        dense = bezier.evaluate(ctrl, s_dense / LENGTH)
        session = load_idx.astype(np.int32)
        ft = t0 + si * 10**11 + np.arange(n, dtype=np.int64) * 33_000_000
        arrays = {
            "tendon_history": rng.normal(0, 1e-3, (n, T, 4)).astype(np.float32),
            "history_time_ns": (ft[:, None] - np.arange(T - 1, -1, -1)[None] * 33_000_000).astype(np.int64),
            "images": rng.integers(0, 255, (n, H, W, 3), dtype=np.uint8),
            "targets": (at + LABEL_OFFSET).astype(np.float32),
            "confidence": np.ones((n, len(mk)), np.float32),
            "label_flags": np.zeros((n, len(mk)), np.uint32),
            "sync_flags": np.zeros(n, np.uint32),
            "load": load_idx.astype(np.int16),
            "session": session,
            "frame_time_ns": ft,
            "frame_number": np.arange(n, dtype=np.int64),
            "cycle": np.ones(n, np.int32),
            "block": np.zeros(n, np.int32),
        }
        if truth:
            arrays.update({
                "truth_backbone_at_markers": at.astype(np.float32),
                "truth_markers": (at + np.array([0.003, 0, 0])).astype(np.float32),
                "truth_backbone": dense.astype(np.float32),
                "truth_backbone_s": np.broadcast_to(s_dense, (n, M_DENSE)).astype(np.float32),
            })
        manifest_arrays[name] = {}
        for k, a in arrays.items():
            np.save(F.array_path(root, name, k), a)
            manifest_arrays[name][k] = {"dtype": str(a.dtype), "shape": list(a.shape),
                                        "sha256": F.sha256_file(F.array_path(root, name, k))}
        counts[name] = {"total": n, "by_load": {l: int((load_idx == i).sum()) for i, l in enumerate(loads)}}
    manifest = {
        "format": F.FORMAT, "format_version": F.FORMAT_VERSION,
        "sources": [{"index": i, "path": f"recordings/{l}.mcap", "name": f"{l}.mcap", "load": l, "sha256": "0" * 64,
                     "labels_path": f"recordings/{l}.labels.mcap", "labels_sha256": "0" * 64}
                    for i, l in enumerate(loads)],
        "loads": list(loads), "markers": list(markers), "splits": list(per_split),
        "arrays": manifest_arrays, "counts": counts,
        "dims": {"T": T, "H": H, "W": W, "K": len(mk), **({"M": M_DENSE} if truth else {})},
        "split": {"kind": split_kind, **({"test_load": test_load} if test_load else {})},
        "robot": {"length": LENGTH, "marker_s": MARKER_S, "target_marker_s": [MARKER_S[i] for i in mk]},
        "normalisation": {},
    }
    if truth:
        manifest["truth"] = {"source": "/sim/truth", "samples": {k: c["total"] for k, c in counts.items()}}
    (root / F.MANIFEST).write_text(json.dumps(manifest))
    return root


def write_run(path: Path, dataset: Path, model: str, errors, split: str = "test",
              markers=None, base: str = "targets") -> Path:
    """A run folder whose predictions are the split's `base` points + errors(n, K) [N, K, 3]."""
    manifest = F.read_manifest(dataset)
    markers = list(markers or manifest["markers"])
    run = RunFolder.create(path, overwrite=True)
    run.write_info({"model": model, "profile": "test", "markers": markers,
                    "dataset": {"path": str(dataset), "manifest_sha256": sha256_file(dataset / F.MANIFEST)}})
    arr = F.open_split(dataset, split, manifest)
    mk = [manifest["markers"].index(m) for m in markers]
    ref = np.asarray(arr[base], np.float64)[:, mk]
    n = len(ref)
    err = errors(n, len(mk)) if callable(errors) else np.asarray(errors, np.float64)
    run.save_predictions(split, np.arange(n), ref + err, markers)
    return run.path


def alternating(amplitudes) -> callable:
    """Errors +a, -a, +a, ... per frame with per-coordinate amplitudes a [K, 3] (an even frame count
    gives RMSE = max = a per coordinate and a zero mean)."""
    a = np.asarray(amplitudes, np.float64)

    def make(n: int, k: int) -> np.ndarray:
        sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
        return sign[:, None, None] * np.broadcast_to(a, (k, 3))[None]
    return make


class FakeAttentionPredictor:
    """A predictor exposing attention(): the image brightness pooled 4x (for the plot plumbing)."""

    markers = [1, 2, 3, 4, 5]

    def predict(self, history, image):
        return np.zeros((len(image), len(self.markers), 3), np.float32)

    def reset(self):
        pass

    def attention(self, history, image):
        img = np.asarray(image, np.float32).mean(-1)
        B, H, W = img.shape
        return img.reshape(B, H // 4, 4, W // 4, 4).mean((2, 4)) / 255.0


def load_fake_predictor(run, device):
    return FakeAttentionPredictor()
