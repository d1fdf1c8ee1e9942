"""On-disk layout of an exported dataset, and its validation.

    datasets/<name>/manifest.json
    datasets/<name>/<split>/<array>.npy      one plain .npy per field, sample-major

Plain .npy files (no pickles, no zip) so `np.load(mmap_mode="r")` maps them without copying and
any tool can read them. The manifest is the dataset's identity card: where every sample came from
(source files with content hashes), how it was made (options, split and QC policy), what is in it
(counts, array shapes and hashes) and the normalisation statistics of the training split.
See docs/datasets.md.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from tdcr.atomic import publish, sync_close

FORMAT = "tdcr-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"

# array name -> (dtype, trailing shape in terms of T (history), H, W (image), K (markers))
ARRAYS: dict[str, tuple[str, tuple[str, ...]]] = {
    "tendon_history": ("float32", ("T", "4")),     # m, oldest first, last row at the frame time
    "history_time_ns": ("int64", ("T",)),          # host time of every history row
    "images": ("uint8", ("H", "W", "3")),          # RGB, cropped around the robot and resized
    "targets": ("float32", ("K", "3")),            # marker points, m, robot_base
    "confidence": ("float32", ("K",)),             # labeller confidence per target marker
    "label_flags": ("uint32", ("K",)),             # tdcr.messages.LABEL_FLAGS per target marker
    "sync_flags": ("uint32", ()),                  # OR of SYNC_FLAGS over the history window
    "load": ("int16", ()),                         # index into manifest["loads"]
    "session": ("int32", ()),                      # index into manifest["sources"]
    "frame_time_ns": ("int64", ()),                # mid-exposure, host clock
    "frame_number": ("int64", ()),                 # camera frame counter
    "cycle": ("int32", ()),                        # motion cycle (1-based, 0 = none)
    "block": ("int32", ()),                        # split block id (see manifest["split"])
}

# simulated rig only (training/export_truth.py): the truth the shapes are judged against, never
# trained on; M = dense backbone points. NaN rows: a sample whose frame had no /sim/truth.
TRUTH_ARRAYS: dict[str, tuple[str, tuple[str, ...]]] = {
    "truth_backbone_at_markers": ("float32", ("K", "3")),  # true backbone at the target markers, m
    "truth_markers": ("float32", ("K", "3")),              # true marker surface points, m
    "truth_backbone": ("float32", ("M", "3")),             # dense true backbone, m
    "truth_backbone_s": ("float32", ("M",)),               # its arc lengths, m
}


class DatasetError(Exception):
    """A dataset directory that does not match its manifest; the message names the file."""


def array_path(root: str | Path, split: str, name: str) -> Path:
    return Path(root) / split / f"{name}.npy"


def array_shape(name: str, n: int, dims: dict[str, int]) -> tuple[int, ...]:
    spec = ARRAYS[name] if name in ARRAYS else TRUTH_ARRAYS[name]
    return (n,) + tuple(int(d) if d.isdigit() else int(dims[d]) for d in spec[1])


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_json_atomic(path: str | Path, obj: Any) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fh = open(tmp, "w", encoding="utf-8")
    try:
        json.dump(obj, fh, indent=2, allow_nan=False)
        fh.write("\n")
    finally:
        sync_close(fh)
    publish(tmp, path)


def read_manifest(root: str | Path) -> dict:
    path = Path(root) / MANIFEST
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read the manifest: {exc}") from exc
    try:
        manifest = json.loads(text)
    except ValueError as exc:
        raise DatasetError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: field 'format' is not {FORMAT!r}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: field 'format_version' is {manifest.get('format_version')!r}, "
                           f"this build reads {FORMAT_VERSION}")
    for key in ("sources", "loads", "splits", "arrays", "counts", "dims"):
        if key not in manifest:
            raise DatasetError(f"{path}: missing field {key!r}")
    return manifest


def open_split(root: str | Path, split: str, manifest: dict | None = None,
               names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Memory-map the arrays of one split listed in the manifest (read-only, zero copy)."""
    manifest = read_manifest(root) if manifest is None else manifest
    if split not in manifest["splits"]:
        raise DatasetError(f"{Path(root) / MANIFEST}: no split {split!r} (have {manifest['splits']})")
    return map_arrays(root, split, tuple(names) if names else tuple(manifest["arrays"][split]))


def map_arrays(root: str | Path, split: str, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Memory-map the named arrays of a split directory (all of ARRAYS by default), no manifest needed."""
    return {name: map_array(array_path(root, split, name)) for name in names or ARRAYS}


def map_array(path: Path) -> np.ndarray:
    """Memory-map one .npy of a dataset; DatasetError naming the file when it cannot be read."""
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot map: {exc}") from exc


def check_sources(manifest: dict, base: str | Path = ".") -> tuple[list[str], list[str]]:
    """(problems, notes): source recordings and sidecars that changed, and those not found."""
    problems, notes = [], []
    for src in manifest["sources"]:
        for key, sha_key in (("path", "sha256"), ("labels_path", "labels_sha256")):
            p = Path(src[key])
            p = p if p.is_absolute() else Path(base) / p
            if not p.is_file():
                notes.append(f"{p}: not found (source {src['index']}), not verified")
            elif sha256_file(p) != src[sha_key]:
                problems.append(f"{p}: sha256 differs from the dataset's manifest (the source changed)")
    return problems, notes


def load_listed_array(path: Path, problems: list[str]) -> np.ndarray | None:
    """A manifest-listed .npy, memory-mapped; None (and why, in `problems`) if it cannot be read."""
    if not path.is_file():
        problems.append(f"{path}: missing")
        return None
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        problems.append(f"{path}: not a readable .npy: {exc}")
        return None


def check_listed_hash(path: Path, spec: dict, problems: list[str]) -> None:
    if sha256_file(path) != spec.get("sha256"):
        problems.append(f"{path}: sha256 differs from the manifest (file changed)")


def check_dataset(root: str | Path, verify_hashes: bool = True) -> list[str]:
    """Everything wrong with a dataset directory, compared with its manifest ([] = valid)."""
    root = Path(root)
    try:
        manifest = read_manifest(root)
    except DatasetError as exc:
        return [str(exc)]
    problems: list[str] = []
    dims = manifest["dims"]
    n_sources, n_loads = len(manifest["sources"]), len(manifest["loads"])
    windows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = []
    seen: dict[tuple[int, int], str] = {}
    for split in manifest["splits"]:
        specs = manifest["arrays"].get(split, {})
        n = manifest["counts"].get(split, {}).get("total")
        missing = sorted(set(ARRAYS) - set(specs))
        if missing:
            problems.append(f"{root / MANIFEST}: split {split!r} lists no arrays {missing}")
        arrays: dict[str, np.ndarray] = {}
        for name, spec in specs.items():
            path = array_path(root, split, name)
            arr = load_listed_array(path, problems)
            if arr is None:
                continue
            if str(arr.dtype) != spec["dtype"] or list(arr.shape) != list(spec["shape"]):
                problems.append(f"{path}: is {arr.dtype}{list(arr.shape)}, manifest says "
                                f"{spec['dtype']}{spec['shape']}")
                continue
            if (name in ARRAYS or (name in TRUTH_ARRAYS and "M" in dims)) and \
                    tuple(arr.shape) != array_shape(name, n if n is not None else -1, dims):
                problems.append(f"{path}: shape {list(arr.shape)} does not match dims {dims} and count {n}")
                continue
            if verify_hashes:
                check_listed_hash(path, spec, problems)
            arrays[name] = arr
        if set(ARRAYS) - set(arrays):
            continue
        by_load = manifest["counts"][split].get("by_load", {})
        load = np.asarray(arrays["load"])
        for li, lname in enumerate(manifest["loads"]):
            if int((load == li).sum()) != int(by_load.get(lname, 0)):
                problems.append(f"{array_path(root, split, 'load')}: {int((load == li).sum())} samples of "
                                f"load {lname!r}, manifest counts {by_load.get(lname, 0)}")
        if load.size and (load.min() < 0 or load.max() >= n_loads):
            problems.append(f"{array_path(root, split, 'load')}: index outside manifest loads")
        session = np.asarray(arrays["session"])
        if session.size and (session.min() < 0 or session.max() >= n_sources):
            problems.append(f"{array_path(root, split, 'session')}: index outside manifest sources")
        t = np.asarray(arrays["frame_time_ns"])
        ht = np.asarray(arrays["history_time_ns"])
        if ht.size and not (np.all(np.diff(ht, axis=1) > 0) and np.all(ht[:, -1] == t)):
            problems.append(f"{array_path(root, split, 'history_time_ns')}: history rows not increasing "
                            f"or not ending at the frame time")
        for name in ("tendon_history", "targets"):
            if not np.all(np.isfinite(arrays[name])):
                problems.append(f"{array_path(root, split, name)}: non-finite values")
        for s, ti in zip(session.tolist(), t.tolist()):
            other = seen.get((s, ti))
            if other is not None:
                problems.append(f"{root}: sample (session {s}, frame time {ti}) in both {other!r} and {split!r}")
                break
            seen[(s, ti)] = split
        windows.append((split, session, ht[:, 0] if ht.size else t, t))
        problems += _check_truth(root, manifest, split, specs)
    if manifest.get("split", {}).get("kind") != "random":
        problems += _window_overlaps(root, windows)
    from .export_stream import check_streams
    problems += check_streams(root, manifest, verify_hashes)
    return problems


def _check_truth(root: Path, manifest: dict, split: str, specs: dict) -> list[str]:
    """Truth arrays: all of them or none, in every split, dims M given, rows finite or all NaN."""
    have = sorted(set(specs) & set(TRUTH_ARRAYS))
    want = bool(manifest.get("truth"))
    if not have and not want:
        return []
    if set(have) != set(TRUTH_ARRAYS) or not want or "M" not in manifest["dims"]:
        return [f"{root / MANIFEST}: split {split!r} has truth arrays {have}, the manifest's 'truth' is "
                f"{manifest.get('truth')!r} and dims {manifest['dims']} (expected all of "
                f"{sorted(TRUTH_ARRAYS)}, a 'truth' entry and dims M)"]
    problems = []
    for name in have:
        path = array_path(root, split, name)
        try:
            a = np.asarray(np.load(path, mmap_mode="r", allow_pickle=False))
        except (OSError, ValueError):
            continue                                  # reported by the generic checks
        flat = a.reshape(len(a), -1)
        partly = np.isnan(flat).any(1) & ~np.isnan(flat).all(1)
        if partly.any() or np.isinf(flat).any():
            problems.append(f"{path}: rows neither finite nor all NaN (first row {int(np.flatnonzero(partly)[0]) if partly.any() else -1})")
        if name == "truth_backbone_s" and a.size:
            ok = ~np.isnan(a).any(1)
            if not np.all(np.diff(a[ok], axis=1) > 0):
                problems.append(f"{path}: arc lengths not increasing along the backbone")
    return problems


def _window_overlaps(root: Path, windows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]) -> list[str]:
    """History windows [t0, t] of different splits must not intersect (within a session)."""
    if len(windows) < 2:
        return []
    split = np.concatenate([np.full(len(w[1]), i) for i, w in enumerate(windows)])
    session = np.concatenate([w[1] for w in windows]).astype(np.int64)
    t0 = np.concatenate([w[2] for w in windows]).astype(np.int64)
    t = np.concatenate([w[3] for w in windows]).astype(np.int64)
    order = np.lexsort((t, session))
    split, session, t0, t = split[order], session[order], t0[order], t[order]
    problems = []
    for s in np.unique(session):
        sel = session == s
        sp, a, b = split[sel], t0[sel], t[sel]
        last: dict[int, int] = {}
        for k in range(len(sp)):
            hit = [j for j, tj in last.items() if j != sp[k] and tj >= a[k]]
            if hit:
                problems.append(f"{root}: session {int(s)}: window of a {windows[sp[k]][0]!r} sample at "
                                f"{int(b[k])} ns overlaps {windows[hit[0]][0]!r} samples")
                break
            last[int(sp[k])] = max(last.get(int(sp[k]), b[k]), int(b[k]))
    return problems
