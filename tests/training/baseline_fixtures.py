"""A tiny export-format dataset written with numpy, for the baseline tests.

The "robot" is a planar constant-curvature arc in robot_base whose bending angle follows the
tendon stream through a hysteretic play operator and a delay, so its shape at a frame depends on
the past inputs, not only the current one (what the echo state network must learn and a
memoryless map cannot). Images draw the arc's markers in the crop, so a vision model can see them.
The dataset has every file `tdcr export` writes (splits, streams, manifest) and passes
`training.dataset_format.check_dataset`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from training import dataset_format as F
from training.export_stream import FRAME_ARRAYS, stream_path

LENGTH_M = 0.1
MARKER_S = (0.02, 0.04, 0.06, 0.08, 0.1)
FULL_WH = (640, 480)
FPS = 30.0
T0_NS = 1_700_000_000_000_000_000


def play(x: np.ndarray, r: float) -> np.ndarray:
    """Backlash (play) operator of half-width r: the output follows x only once pushed past r."""
    y = np.zeros_like(x)
    y[0] = x[0]
    for k in range(1, len(x)):
        y[k] = min(max(y[k - 1], x[k] - r), x[k] + r)
    return y


def tendon_stream(n: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth random tendon displacements [n, 4], m (antagonistic pairs)."""
    t = np.arange(n) / FPS
    a = np.zeros(n)
    b = np.zeros(n)
    for _ in range(4):
        f = rng.uniform(0.1, 0.8)
        a += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
        f = rng.uniform(0.1, 0.8)
        b += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    a *= 0.004 / np.abs(a).max()
    b *= 0.004 / np.abs(b).max()
    return np.stack([a, b, -a, -b], axis=1)


def shape_of(q: np.ndarray, delay: int = 4, backlash: float = 0.0015) -> tuple[np.ndarray, np.ndarray]:
    """(theta, phi) [n] of the arc: bending from the played, delayed tendon pair difference."""
    pa = play(q[:, 0] - q[:, 2], backlash)
    pb = play(q[:, 1] - q[:, 3], backlash)
    pa = np.concatenate([np.full(delay, pa[0]), pa[:-delay]]) if delay else pa
    pb = np.concatenate([np.full(delay, pb[0]), pb[:-delay]]) if delay else pb
    theta = 60.0 * np.hypot(pa, pb) + 1e-6
    phi = np.arctan2(pb, pa)
    return theta, phi


def arc_points(theta: np.ndarray, phi: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points [n, len(s), 3] of constant-curvature arcs of length LENGTH_M."""
    k = theta[:, None] / LENGTH_M
    r = np.sin(k * s) / k
    z = (1 - np.cos(k * s)) / k
    return np.stack([z * np.cos(phi)[:, None], z * np.sin(phi)[:, None], r], axis=-1)


def render(points: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Images [n, H, W, 3]: a dark background with one coloured disc per marker (x-z view)."""
    n, K, _ = points.shape
    H, W = hw
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.full((n, H, W, 3), 30, np.uint8)
    colours = np.array([[230, 40, 40], [40, 230, 40], [40, 40, 230], [230, 230, 40], [40, 230, 230]], np.uint8)
    px = (points[..., 0] / (1.2 * LENGTH_M) * 0.5 + 0.5) * (W - 1)
    py = (1 - points[..., 2] / (1.1 * LENGTH_M)) * (H - 1)
    for i in range(n):
        for k in range(K):
            disc = (xx - px[i, k]) ** 2 + (yy - py[i, k]) ** 2 <= max(1.5, W / 16) ** 2
            img[i][disc] = colours[k % len(colours)]
    return img


def _save(path: Path, arr: np.ndarray) -> dict:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.ascontiguousarray(arr), allow_pickle=False)
    return {"dtype": str(arr.dtype), "shape": list(arr.shape), "sha256": F.sha256_file(path),
            "bytes": path.stat().st_size}


def write_dataset(root: str | Path, *, sessions: int = 2, frames: int = 300, T: int = 3,
                  hw: tuple[int, int] = (32, 32), markers: tuple[int, ...] = (3, 4, 5), seed: int = 0,
                  test_fraction: float = 0.25, val_fraction: float = 0.0, images: bool = True,
                  crop: tuple[int, int, int, int] = (160, 60, 320, 320), delay: int = 4,
                  backlash: float = 0.0015, test_names: tuple[str, ...] | None = None) -> Path:
    """Write the dataset; each session's last `test_fraction` of frames is its test block.

    `test_names`: the test split of each session (default all "test").
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    H, W = hw
    K = len(markers)
    s_m = np.asarray([MARKER_S[m - 1] for m in markers])
    test_names = tuple(test_names or ("test",) * sessions)
    names = ["train"] + sorted(set(test_names)) + (["val"] if val_fraction > 0 else [])
    cols: dict[str, dict[str, list]] = {n: {k: [] for k in F.ARRAYS} for n in names}
    streams = {}
    sources = []
    loads = ["fe1", "free"][:max(1, min(2, sessions))]
    for i in range(sessions):
        q = tendon_stream(frames, rng)
        theta, phi = shape_of(q, delay, backlash)
        pts = arc_points(theta, phi, s_m).astype(np.float32)
        t = T0_NS + i * 10**12 + np.rint((np.arange(frames) + 0.5) * 1e9 / FPS).astype(np.int64)
        streams[i] = {"frame_time_ns": t, "frame_q": q.astype(np.float32), "frame_number": np.arange(frames, dtype=np.int64),
                      "frame_flags": np.zeros(frames, np.uint32), "frame_cycle": np.zeros(frames, np.int32)}
        n_test = int(round(test_fraction * frames))
        n_val = int(round(val_fraction * frames))
        bounds = {"train": (T - 1, frames - n_test - n_val - (T - 1) * (2 if n_val else 1)),
                  "val": (frames - n_test - n_val, frames - n_test - (T - 1)),
                  "test": (frames - n_test, frames)}
        img = render(pts, hw) if images else np.zeros((frames, H, W, 3), np.uint8)
        for name in names:
            if name.startswith("test") and name != test_names[i]:
                continue
            a, b = bounds["test" if name.startswith("test") else name]
            rows = np.arange(a, b)
            win = rows[:, None] - np.arange(T - 1, -1, -1)[None, :]
            c = cols[name]
            c["tendon_history"].append(q[win].astype(np.float32))
            c["history_time_ns"].append(t[win])
            c["images"].append(img[rows])
            c["targets"].append(pts[rows])
            c["confidence"].append(np.full((len(rows), K), 0.9, np.float32))
            c["label_flags"].append(np.zeros((len(rows), K), np.uint32))
            c["sync_flags"].append(np.zeros(len(rows), np.uint32))
            c["load"].append(np.full(len(rows), loads.index(loads[i % len(loads)]), np.int16))
            c["session"].append(np.full(len(rows), i, np.int32))
            c["frame_time_ns"].append(t[rows])
            c["frame_number"].append(rows.astype(np.int64))
            c["cycle"].append(np.zeros(len(rows), np.int32))
            c["block"].append(np.full(len(rows), 10 * i + (1 if name.startswith("test") else 2), np.int32)
                              if name != "train" else (10 * i + 3 + rows * 4 // max(1, b)).astype(np.int32))
        sources.append({"index": i, "path": f"recordings/s{i}.mcap", "name": f"s{i}.mcap", "sha256": "0" * 64,
                        "labels_path": f"recordings/s{i}.labels.mcap", "labels_sha256": "0" * 64,
                        "rig_id": "sim", "calibration_id": "cal", "load": loads[i % len(loads)],
                        "frames": frames, "crop": list(crop), "image_size_source": list(FULL_WH),
                        "metadata": {"rig_kind": "fake"},
                        "robot": {"length": LENGTH_M, "marker_s": list(MARKER_S)}})
    dims = {"T": T, "H": H, "W": W, "K": K}
    arrays_meta, counts = {}, {}
    for name in names:
        arrays_meta[name] = {}
        n = 0
        for key, parts in cols[name].items():
            dtype, _ = F.ARRAYS[key]
            arr = np.concatenate(parts).astype(dtype)
            n = len(arr)
            arrays_meta[name][key] = _save(F.array_path(root, name, key), arr.reshape(F.array_shape(key, n, dims)))
        load = np.concatenate(cols[name]["load"])
        sess = np.concatenate(cols[name]["session"])
        counts[name] = {"total": n, "by_load": {l: int((load == li).sum()) for li, l in enumerate(loads)},
                        "by_session": [int((sess == i).sum()) for i in range(sessions)]}
    stream_meta = {"dir": "streams", "encoder": False, "sessions": {}}
    for i, st in streams.items():
        stream_meta["sessions"][str(i)] = {k: _save(stream_path(root, i, k), st[k]) for k in FRAME_ARRAYS}
    th = np.concatenate(cols["train"]["tendon_history"]).astype(np.float64)
    tg = np.concatenate(cols["train"]["targets"]).astype(np.float64)
    im = np.concatenate(cols["train"]["images"]).astype(np.float64) / 255.0
    manifest = {
        "format": F.FORMAT, "format_version": F.FORMAT_VERSION, "sources": sources,
        "calibration_ids": ["cal"], "rig_ids": ["sim"], "loads": loads, "markers": list(markers),
        "dims": dims, "options": {"history": T, "spacing": "frame", "image_size": [W, H]},
        "split": {"kind": "blocked", "names": names}, "splits": names, "counts": counts,
        "arrays": arrays_meta, "streams": stream_meta,
        "normalisation": {"computed_on": ["train"],
                          "tendon_history": {"mean": th.reshape(-1, 4).mean(0).tolist(),
                                             "std": th.reshape(-1, 4).std(0).tolist()},
                          "targets": {"mean": tg.mean(0).tolist(), "std": tg.std(0).tolist()},
                          "images": {"mean": im.reshape(-1, 3).mean(0).tolist(),
                                     "std": im.reshape(-1, 3).std(0).tolist()}},
    }
    (root / F.MANIFEST).write_text(json.dumps(manifest, indent=2))
    return root
