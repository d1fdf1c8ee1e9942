"""Each session's continuous tendon stream, exported beside the samples.

Stateful models (the echo state network) need the whole causal input stream of a session, not
T-row windows: `streams/<session>/` holds every `/rig/frame_sync` state of the session in time
order (frames that are not samples too), and optionally the encoder-rate `/tendons/state` stream.
A sample is found in its session's stream by its `frame_time_ns`. The manifest lists the files
under `streams` (dtype, shape, sha256, bytes), and `check_streams` validates them. See
docs/datasets.md.

The robot description's lengths (`robot_entry`) go into each source of the manifest, so models
that need marker arc lengths read them from the dataset, not from the recording.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

STREAM_DIR = "streams"

# array name -> (dtype, trailing shape); "F" rows = frames of the session, "E" = encoder reports
FRAME_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "frame_time_ns": ("int64", ()),        # mid-exposure, host clock, strictly increasing
    "frame_q": ("float32", (4,)),          # synchronised tendon state at the frame, m
    "frame_number": ("int64", ()),         # camera frame counter
    "frame_flags": ("uint32", ()),         # SYNC_FLAGS of the frame
    "frame_cycle": ("int32", ()),          # motion cycle (1-based, 0 = none)
}
ENCODER_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "encoder_time_ns": ("int64", ()),      # host time of the report, increasing
    "encoder_q": ("float32", (4,)),        # tendon displacement, m
}


def stream_path(root: str | Path, session: int, name: str) -> Path:
    return Path(root) / STREAM_DIR / str(int(session)) / f"{name}.npy"


def session_stream(s, encoder: bool) -> dict[str, np.ndarray]:
    """The stream arrays of one session (export_session.SessionData)."""
    out = {
        "frame_time_ns": np.asarray(s.frame_t, np.int64),
        "frame_q": np.asarray(s.frame_q, np.float32).reshape(-1, 4),
        "frame_number": np.asarray(s.frame_number, np.int64),
        "frame_flags": np.asarray(s.frame_flags, np.uint32),
        "frame_cycle": np.asarray(s.frame_cycle, np.int32),
    }
    if encoder:
        out["encoder_time_ns"] = np.asarray(s.enc_t, np.int64)
        out["encoder_q"] = np.asarray(s.enc_q, np.float32).reshape(-1, 4)
    return out


def write_streams(root: Path, data: list, encoder: bool, save, sha256) -> dict:
    """Write every session's stream under `root/streams/`; returns the manifest's `streams` entry.

    `save(path, array)` and `sha256(path)` are the export's own writer and hasher, so these files
    are written and hashed exactly like the split arrays.
    """
    entry: dict = {"dir": STREAM_DIR, "encoder": bool(encoder), "sessions": {}}
    for i, s in enumerate(data):
        (root / STREAM_DIR / str(i)).mkdir(parents=True, exist_ok=True)
        files = {}
        for name, arr in session_stream(s, encoder).items():
            path = stream_path(root, i, name)
            save(path, arr)
            files[name] = {"dtype": str(arr.dtype), "shape": list(arr.shape), "sha256": sha256(path),
                           "bytes": path.stat().st_size}
        entry["sessions"][str(i)] = files
    return entry


def robot_entry(s) -> dict | None:
    """The robot description's lengths (m) of a session, or None without a usable robot.json."""
    try:
        doc = s.robot()
    except ValueError:          # SessionError: no or unreadable robot.json
        return None
    out: dict = {}
    length = doc.get("length")
    if isinstance(length, (int, float)) and length > 0:
        out["length"] = float(length)
    ms = doc.get("marker_s")
    if isinstance(ms, (list, tuple)) and all(isinstance(v, (int, float)) for v in ms):
        out["marker_s"] = [float(v) for v in ms]
    return out or None


def load_stream(root: str | Path, manifest: dict, session: int, encoder: bool = False) -> dict[str, np.ndarray]:
    """The stream arrays of one session (memory-mapped); DatasetError when the dataset has none."""
    from .dataset_format import MANIFEST, DatasetError, map_array

    entry = manifest.get("streams")
    if not entry:
        raise DatasetError(f"{Path(root) / MANIFEST}: no field 'streams' (export the dataset again: "
                           f"this build of `tdcr export` writes each session's tendon stream)")
    files = entry["sessions"].get(str(int(session)))
    if files is None:
        raise DatasetError(f"{Path(root) / MANIFEST}: field 'streams' has no session {session}")
    names = list(FRAME_ARRAYS) + (list(ENCODER_ARRAYS) if encoder else [])
    if encoder and not entry.get("encoder"):
        raise DatasetError(f"{Path(root) / MANIFEST}: the dataset has no encoder-rate stream "
                           f"(export with --encoder-stream)")
    return {name: map_array(stream_path(root, session, name)) for name in names}


def sample_rows(stream_t: np.ndarray, frame_t: np.ndarray, where: str) -> np.ndarray:
    """Indices of the samples' frame times in a session's frame stream (every one must be there)."""
    pos = np.clip(np.searchsorted(stream_t, frame_t), 0, max(len(stream_t) - 1, 0))
    if len(stream_t) == 0 or np.any(stream_t[pos] != frame_t):
        from .dataset_format import DatasetError
        bad = frame_t[stream_t[pos] != frame_t] if len(stream_t) else frame_t
        raise DatasetError(f"{where}: sample frame time {int(bad[0])} ns is not in the session's stream")
    return pos


def check_streams(root: str | Path, manifest: dict, verify_hashes: bool = True) -> list[str]:
    """Everything wrong with the streams of a dataset ([] = valid, or no streams listed)."""
    from .dataset_format import array_path, check_listed_hash, load_listed_array

    entry = manifest.get("streams")
    if not entry:
        return []
    root = Path(root)
    problems: list[str] = []
    specs = dict(FRAME_ARRAYS, **(ENCODER_ARRAYS if entry.get("encoder") else {}))
    sessions = entry.get("sessions", {})
    for i in range(len(manifest["sources"])):
        files = sessions.get(str(i))
        if files is None:
            problems.append(f"{root / 'manifest.json'}: field 'streams' has no session {i}")
            continue
        arrays: dict[str, np.ndarray] = {}
        for name, (dtype, tail) in specs.items():
            path = stream_path(root, i, name)
            spec = files.get(name)
            if spec is None:
                problems.append(f"{root / 'manifest.json'}: streams of session {i} list no {name!r}")
                continue
            arr = load_listed_array(path, problems)
            if arr is None:
                continue
            if str(arr.dtype) != dtype or tuple(arr.shape[1:]) != tail or list(arr.shape) != list(spec["shape"]) \
                    or spec["dtype"] != dtype:
                problems.append(f"{path}: is {arr.dtype}{list(arr.shape)}, expected {dtype} [n{''.join(f', {d}' for d in tail)}] "
                                f"as the manifest lists ({spec['dtype']}{spec['shape']})")
                continue
            if verify_hashes:
                check_listed_hash(path, spec, problems)
            arrays[name] = arr
        for prefix, tname in (("frame", "frame_time_ns"), ("encoder", "encoder_time_ns")):
            group = [n for n in specs if n.startswith(prefix)]
            if not group or not all(n in arrays for n in group):
                continue
            lens = {n: len(arrays[n]) for n in group}
            if len(set(lens.values())) != 1:
                problems.append(f"{root / STREAM_DIR / str(i)}: {prefix} stream arrays differ in length {lens}")
                continue
            t = np.asarray(arrays[tname])
            if t.size and not np.all(np.diff(t) > 0 if prefix == "frame" else np.diff(t) >= 0):
                problems.append(f"{stream_path(root, i, tname)}: times not increasing")
            q = np.asarray(arrays[f"{prefix}_q"])
            if not np.all(np.isfinite(q)):
                problems.append(f"{stream_path(root, i, f'{prefix}_q')}: non-finite values")
        if "frame_time_ns" not in arrays or "frame_q" not in arrays:
            continue
        # every sample of the session is a frame of its stream, with the window's last state
        t = np.asarray(arrays["frame_time_ns"])
        for split in manifest["splits"]:
            try:
                st = np.load(array_path(root, split, "session"), mmap_mode="r")
                ft = np.load(array_path(root, split, "frame_time_ns"), mmap_mode="r")
                th = np.load(array_path(root, split, "tendon_history"), mmap_mode="r")
            except (OSError, ValueError):
                continue          # reported by the split checks
            if len(st) != len(ft):
                continue
            sel = np.flatnonzero(np.asarray(st) == i)
            if not sel.size:
                continue
            ft_s = np.asarray(ft)[sel]
            pos = np.clip(np.searchsorted(t, ft_s), 0, max(len(t) - 1, 0))
            if not len(t) or np.any(t[pos] != ft_s):
                problems.append(f"{stream_path(root, i, 'frame_time_ns')}: a {split!r} sample's frame time is "
                                f"not in the session's stream")
                continue
            if manifest.get("options", {}).get("spacing") == "frame":
                last = np.asarray(th[sel, -1])
                if not np.array_equal(np.asarray(arrays["frame_q"])[pos], last):
                    problems.append(f"{stream_path(root, i, 'frame_q')}: differs from the {split!r} samples' "
                                    f"tendon_history at their frame times")
    return problems
