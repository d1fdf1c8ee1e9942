"""A tiny export-format dataset written straight with numpy, for tests of the model stages.

A constant-curvature robot moves through motion cycles; its tendon displacements follow the bend,
its image is the projected backbone drawn with OpenCV, and its targets are the marker points.
The same generator gives the truth, so a trained model can be scored against it. The files
pass `training.dataset_format.check_dataset` (hashes, counts, windows that never cross splits).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from training import dataset_format as F

MARKER_S = {1: 0.0, 2: 0.025, 3: 0.05, 4: 0.075, 5: 0.1}
LENGTH_M = 0.1
TENDON_R_M = 0.006
FRAME_NS = 33_333_333


def _points(theta: np.ndarray, phi: np.ndarray, s: np.ndarray) -> np.ndarray:
    """[N] bends -> [N, len(s), 3] constant-curvature points (robot_base, metres)."""
    k = theta[:, None] / LENGTH_M
    ks = k * s[None, :]
    safe = np.where(np.abs(k) < 1e-9, 1.0, k)
    xp = np.where(np.abs(k) < 1e-9, 0.0, (1 - np.cos(ks)) / safe)
    z = np.where(np.abs(k) < 1e-9, s[None, :], np.sin(ks) / safe)
    return np.stack([xp * np.cos(phi)[:, None], xp * np.sin(phi)[:, None], z], axis=-1)


def _render(theta: float, phi: float, size: int) -> np.ndarray:
    """The backbone seen from the side (x right, y into the image, z up), as a thick bright line."""
    pts = _points(np.array([theta]), np.array([phi]), np.linspace(0, LENGTH_M, 24))[0]
    img = np.zeros((size, size, 3), np.uint8)
    u = size / 2 + pts[:, 0] / LENGTH_M * size * 0.45 + pts[:, 1] / LENGTH_M * size * 0.15
    v = size * 0.95 - pts[:, 2] / LENGTH_M * size * 0.8 + pts[:, 1] / LENGTH_M * size * 0.15
    poly = np.stack([u, v], 1).round().astype(np.int32)
    cv2.polylines(img, [poly], False, (230, 200, 60), max(1, size // 12), cv2.LINE_AA)
    cv2.circle(img, tuple(int(c) for c in poly[-1]), max(1, size // 10), (60, 120, 240), -1, cv2.LINE_AA)
    return img


def write_tiny_dataset(root: str | Path, *, sessions: int = 1, cycles: int = 6, frames_per_cycle: int = 40,
                       T: int = 6, size: int = 32, markers: tuple[int, ...] = (3, 4, 5), val: bool = False,
                       test_every: int = 4, seed: int = 0) -> Path:
    """Write the dataset; blocks are motion cycles, every `test_every`-th one is test (and the
    one after it val when `val`). The first T frames of a block are left out, so no history window
    spans two blocks."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    s_m = np.array([MARKER_S[m] for m in markers])
    rows: dict[str, dict[str, list]] = {}
    sources = []
    for sess in range(sessions):
        n = cycles * frames_per_cycle
        u = (np.arange(n) % frames_per_cycle) / frames_per_cycle
        cyc = np.arange(n) // frames_per_cycle
        theta = math.radians(60) * np.sin(2 * math.pi * u) * (0.6 + 0.4 * rng.random(cycles))[cyc]
        phi = (2 * math.pi * cyc / cycles + 0.3 * sess)
        q = TENDON_R_M * theta[:, None] * np.stack([np.cos(phi), np.sin(phi), -np.cos(phi), -np.sin(phi)], 1)
        t_ns = 1_750_000_000_000_000_000 + sess * 10 ** 12 + np.arange(n, dtype=np.int64) * FRAME_NS
        targets = _points(theta, phi, s_m).astype(np.float32)
        for i in range(n):
            c = int(cyc[i])
            if i - c * frames_per_cycle < T:
                continue
            split = "test" if c % test_every == test_every - 1 else (
                "val" if val and c % test_every == 0 else "train")
            r = rows.setdefault(split, {k: [] for k in F.ARRAYS})
            r["tendon_history"].append(q[i - T + 1:i + 1].astype(np.float32))
            r["history_time_ns"].append(t_ns[i - T + 1:i + 1])
            r["images"].append(_render(float(theta[i]), float(phi[i]), size))
            r["targets"].append(targets[i])
            r["confidence"].append(np.ones(len(markers), np.float32))
            r["label_flags"].append(np.zeros(len(markers), np.uint32))
            r["sync_flags"].append(np.uint32(0))
            r["load"].append(np.int16(0))
            r["session"].append(np.int32(sess))
            r["frame_time_ns"].append(t_ns[i])
            r["frame_number"].append(np.int64(i))
            r["cycle"].append(np.int32(c + 1))
            r["block"].append(np.int32(sess * 1000 + c))
        sources.append({"index": sess, "path": f"recordings/tiny-{sess}.mcap", "name": f"tiny-{sess}.mcap",
                        "sha256": "0" * 64, "labels_path": f"recordings/tiny-{sess}.labels.mcap",
                        "labels_sha256": "0" * 64, "rig_id": "tiny-rig", "calibration_id": "tiny-cal",
                        "load": "free", "crop": [0, 0, 640, 480]})
    splits = [s for s in ("train", "val", "test") if s in rows]
    dims = {"T": T, "H": size, "W": size, "K": len(markers)}
    arrays_meta, counts = {}, {}
    for split in splits:
        (root / split).mkdir(parents=True, exist_ok=True)
        arrays_meta[split] = {}
        nn_ = len(rows[split]["targets"])
        for name, (dtype, _) in F.ARRAYS.items():
            arr = np.asarray(rows[split][name], dtype=dtype).reshape(F.array_shape(name, nn_, dims))
            path = F.array_path(root, split, name)
            np.save(path, arr, allow_pickle=False)
            arrays_meta[split][name] = {"dtype": dtype, "shape": list(arr.shape), "sha256": F.sha256_file(path),
                                        "bytes": path.stat().st_size}
        counts[split] = {"total": nn_, "by_load": {"free": nn_}}
    tr = rows["train"]
    hist = np.asarray(tr["tendon_history"], np.float32)
    tg = np.asarray(tr["targets"], np.float32)
    im = np.asarray(tr["images"], np.float32) / 255.0
    normalisation = {
        "computed_on": ["train"],
        "tendon_history": {"mean": hist.reshape(-1, 4).mean(0).tolist(), "std": hist.reshape(-1, 4).std(0).tolist()},
        "targets": {"mean": tg.mean(0).ravel().tolist(), "std": tg.std(0).ravel().tolist()},
        "images": {"mean": im.reshape(-1, 3).mean(0).tolist(), "std": im.reshape(-1, 3).std(0).tolist()},
    }
    manifest = {"format": F.FORMAT, "format_version": F.FORMAT_VERSION, "sources": sources,
                "calibration_ids": ["tiny-cal"], "rig_ids": ["tiny-rig"], "loads": ["free"],
                "markers": list(markers), "frame": "robot_base", "dims": dims,
                "options": {"history": T, "image_size": [size, size]},
                "split": {"kind": "blocked", "names": splits}, "splits": splits, "counts": counts,
                "arrays": arrays_meta, "normalisation": normalisation}
    (root / F.MANIFEST).write_text(json.dumps(manifest, indent=1))
    return root
