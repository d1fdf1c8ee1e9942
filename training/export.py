"""`tdcr export`: labelled sessions -> an ST-Net dataset in `datasets/<name>/`.

One pass over each recording reads the small topics (frame sync, encoder states, calibration)
and copies the colour messages of labelled frames into a spill file; the tables decide which
frames become samples and which split each goes to; then only those frames' images are decoded
from the spill file, cropped around the robot's workspace and written into memory-mapped arrays. Everything is written into a
hidden temporary directory beside the destination and renamed into place at the end, so an
interrupted export leaves no dataset behind. Same inputs and options give byte-identical files.
Layout: training/dataset_format.py and docs/datasets.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from tdcr.progress import bar as progress_bar

from tdcr import messages as M
from tdcr.recording import Recording, RecordingError, codecs, iter_messages
from tdcr.atomic import fsync_dir, publish_dir, sync_close

from . import dataset_format as F
from . import export_truth
from .export_crop import CropError, Workspace, crop_resize, workspace_crop
from .export_stream import robot_entry, write_streams
from .export_session import (SPILL_COMPRESSED, History, SessionData, SessionError, encoder_history,
                             encoder_period_ns, frame_history, read_session, resolve_inputs, stamp_ns)
from .splits import POLICIES, SampleTable, SplitError, SplitPolicy, assign_splits

log = logging.getLogger(__name__)


def _software_version() -> str:
    """The installed toolkit's version (importlib.metadata: works however the package is mapped)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tdcr-shape")
    except PackageNotFoundError:
        return "unknown"


# OCCLUDED (partly hidden, e.g. by a spacer disk; the point is still measured, at a lower
# confidence) is kept: on the simulated rig nearly every frame has one such marker
DEFAULT_LABEL_EXCLUDE = ("MISSING", "DEPTH_INVALID", "JUMP", "IDENTITY_UNCERTAIN", "OUT_OF_WORKSPACE")
# GAP (a frame interpolated across a late encoder report) is kept: the state is still bracketed
DEFAULT_SYNC_EXCLUDE = ("EXTRAPOLATED", "NO_ENCODER", "CLOCK_UNFIT")
# exclusion reasons, in the order they are tested (a frame is counted under its first reason)
REASONS = ("no_label", "no_image", "history_short", "label_invalid", "label_flags", "low_confidence",
           "qc_frame_flags", "sync_flags", "history_gap")


class ExportError(Exception):
    """An export that cannot be made; the message names the file and field."""


@dataclass(frozen=True)
class QCPolicy:
    """Which frames the labels or the sync disqualify (evaluated on the target markers)."""

    exclude_label_flags: tuple[str, ...] = DEFAULT_LABEL_EXCLUDE
    exclude_sync_flags: tuple[str, ...] = DEFAULT_SYNC_EXCLUDE
    require_valid: bool = True           # every target marker must be valid
    min_confidence: float = 0.0          # every target marker's confidence must reach this
    use_frame_flags: bool = False        # also test /labels/qc frame flags (all markers)
    exclude_history_gaps: bool = True    # windows crossing a dropped frame or an encoder gap
    max_encoder_gap_s: float = 0.010     # encoder spacing: a longer interpolation bracket is a gap

    def label_mask(self) -> int:
        return _mask(self.exclude_label_flags, M.LABEL_FLAGS, "label flag")

    def sync_mask(self) -> int:
        return _mask(self.exclude_sync_flags, M.SYNC_FLAGS, "sync flag")


def _mask(names: Iterable[str], table: dict[str, int], what: str) -> int:
    mask = 0
    for n in names:
        if n not in table:
            raise ExportError(f"unknown {what} {n!r} (known: {', '.join(table)})")
        mask |= table[n]
    return mask


@dataclass(frozen=True)
class ExportOptions:
    history: int = 10                         # tendon samples per window (T)
    spacing: str = "frame"                    # "frame", "encoder", or seconds between rows ("0.01")
    image_size: tuple[int, int] = (256, 256)  # output (width, height), px
    crop: tuple[int, int, int, int] | None = None   # (x0, y0, w, h) source px; None: from calibration
    crop_margin: float = 0.05                 # fraction of the projected workspace added each side
    workspace_radius_m: float | None = None   # None: robot.json length (+ disk radius clearance)
    max_bend_deg: float = 180.0               # bending bound of the workspace crop
    markers: tuple[int, ...] | None = None    # 1-based marker numbers (base = 1); None: all
    split: SplitPolicy = field(default_factory=SplitPolicy)
    qc: QCPolicy = field(default_factory=QCPolicy)
    allow_mixed_calibrations: bool = False
    allow_mixed_rigs: bool = False
    skip_unlabelled: bool = False
    overwrite: bool = False
    progress: bool = True
    jobs: int = 0                             # processes (one session each); 0: one per core
    with_truth: bool = True                   # /sim/truth of simulated sessions into truth_* arrays
    encoder_stream: bool = False              # also export each session's encoder-rate stream

    def validate(self) -> None:
        if self.history < 1:
            raise ExportError(f"history must be >= 1 sample, got {self.history}")
        if self.spacing not in ("frame", "encoder"):
            try:
                if not float(self.spacing) > 0:
                    raise ValueError
            except ValueError:
                raise ExportError(f"spacing must be 'frame', 'encoder' or seconds > 0, got {self.spacing!r}") from None
        w, h = self.image_size
        if w < 1 or h < 1:
            raise ExportError(f"image_size must be positive, got {self.image_size}")
        if self.crop is not None and (len(self.crop) != 4 or self.crop[2] < 1 or self.crop[3] < 1):
            raise ExportError(f"crop must be (x0, y0, w, h) with w, h >= 1, got {self.crop}")
        if not self.qc.max_encoder_gap_s > 0:
            raise ExportError(f"max_encoder_gap_s must be > 0, got {self.qc.max_encoder_gap_s}")
        if not 0 < self.max_bend_deg <= 180:
            raise ExportError(f"max_bend_deg must be in (0, 180], got {self.max_bend_deg}")
        if not 0 <= self.crop_margin < 1:
            raise ExportError(f"crop_margin must be in [0, 1), got {self.crop_margin}")
        if self.markers is not None and (not self.markers or min(self.markers) < 1
                                         or len(set(self.markers)) != len(self.markers)):
            raise ExportError(f"markers must be distinct 1-based numbers, got {self.markers}")
        self.qc.label_mask(), self.qc.sync_mask()
        try:
            self.split.validate()
        except SplitError as exc:
            raise ExportError(str(exc)) from exc

    def record(self) -> dict:
        """The options as written into the manifest (not the run-time switches)."""
        d = asdict(self)
        for k in ("overwrite", "progress", "jobs", "with_truth"):
            d.pop(k)
        return json.loads(json.dumps(d))


# ---------------------------------------------------------------------------------------------
# pass 1: choose the samples


@dataclass
class _Picked:
    """The samples of one session: indices into its frames and labels, and their windows."""

    session: int
    frames: np.ndarray       # int [n] into SessionData.frame_*
    labels: np.ndarray       # int [n] into SessionData.lab_*
    hist: History
    excluded: dict[str, int]
    crop: tuple[int, int, int, int] | None = None


def _history(s: SessionData, opts: ExportOptions) -> History:
    if opts.spacing == "frame":
        return frame_history(s, opts.history)
    spacing = encoder_period_ns(s) if opts.spacing == "encoder" else float(opts.spacing) * 1e9
    return encoder_history(s, opts.history, spacing, opts.qc.max_encoder_gap_s * 1e9)


def _pick(i: int, s: SessionData, opts: ExportOptions, mk: np.ndarray) -> _Picked:
    hist = _history(s, opts)
    if not hist.ok.any():
        span = (opts.history - 1) * hist.spacing_ns * 1e-9
        raise ExportError(f"{s.raw}: a history of {opts.history} samples ({opts.spacing} spacing, "
                          f"{span:.3f} s) is longer than the session ({len(s.frame_t)} frames, "
                          f"{s.duration_s:.3f} s of frame sync, encoder data "
                          f"{(s.enc_t[-1] - s.enc_t[0]) * 1e-9:.3f} s)")
    F_ = len(s.frame_t)
    pos = np.clip(np.searchsorted(s.lab_t, s.frame_t), 0, len(s.lab_t) - 1)
    labelled = s.lab_t[pos] == s.frame_t
    if not labelled.any():
        raise ExportError(f"{s.labels}: no label matches a frame time of {s.raw} "
                          f"(is the sidecar from another recording?)")
    fn_f, fn_l = s.frame_number[labelled], s.lab_frame_number[pos[labelled]]
    bad = (fn_f != 0) & (fn_l != 0) & (fn_f != fn_l)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ExportError(f"{s.labels}: /labels/markers_3d frame_number {int(fn_l[k])} differs from "
                          f"/rig/frame_sync frame_number {int(fn_f[k])} of {s.raw} at the same time")
    has_image = np.isin(s.frame_t, s.image_t)
    valid = s.lab_valid[pos][:, mk]
    pts = s.lab_points[pos][:, mk]
    lflags = s.lab_flags[pos][:, mk]
    conf = s.lab_conf[pos][:, mk]
    qc = opts.qc
    tests = {
        "no_label": ~labelled,
        "no_image": ~has_image,
        "history_short": ~hist.ok,
        "label_invalid": (~valid.all(1) if qc.require_valid else np.zeros(F_, bool))
        | ~np.isfinite(pts).all((1, 2)),
        "label_flags": (lflags & np.uint32(qc.label_mask())).any(1),
        "low_confidence": (conf < qc.min_confidence).any(1),
        "qc_frame_flags": np.zeros(F_, bool),
        "sync_flags": (hist.sync_flags & np.uint32(qc.sync_mask())) != 0,
        "history_gap": hist.gap if qc.exclude_history_gaps else np.zeros(F_, bool),
    }
    if qc.use_frame_flags and len(s.qc_t):
        qpos = np.clip(np.searchsorted(s.qc_t, s.frame_t), 0, len(s.qc_t) - 1)
        hit = s.qc_t[qpos] == s.frame_t
        tests["qc_frame_flags"] = hit & ((s.qc_flags[qpos] & np.uint32(qc.label_mask())) != 0)
    keep = np.ones(F_, bool)
    excluded = {}
    for reason in REASONS:
        hit = tests[reason] & keep
        excluded[reason] = int(hit.sum())
        keep &= ~hit
    frames = np.flatnonzero(keep)
    return _Picked(i, frames, pos[frames], hist, excluded)


def _check_mixed(data: list[SessionData], opts: ExportOptions) -> None:
    for what, key, allowed, flag in (("calibrations", "calibration_id", opts.allow_mixed_calibrations,
                                      "--allow-mixed-calibrations"),
                                     ("rigs", "rig_id", opts.allow_mixed_rigs, "--allow-mixed-rigs")):
        ids: dict[str, list[str]] = {}
        for s in data:
            ids.setdefault(getattr(s, key), []).append(str(s.raw))
        if len(ids) > 1 and not allowed:
            detail = "; ".join(f"{k}: {', '.join(v)}" for k, v in sorted(ids.items()))
            raise ExportError(f"sessions from different {what} mixed (metadata field {key!r}: {detail}); "
                              f"pass {flag} if that is intended")


def _session_crop(s: SessionData, opts: ExportOptions) -> tuple[int, int, int, int]:
    if opts.crop is not None:
        return tuple(int(v) for v in opts.crop)  # type: ignore[return-value]
    if s.camera is None:
        raise ExportError(f"{s.raw}: no camera model (/camera/calibration and /tf, or calibration.json "
                          f"intrinsics and extrinsics) for the workspace crop; give --crop X,Y,W,H")
    try:
        ws = (Workspace(opts.workspace_radius_m, 0.0, opts.max_bend_deg) if opts.workspace_radius_m
              else s.workspace(opts.max_bend_deg))
        return workspace_crop(s.camera, ws, opts.image_size, opts.crop_margin)
    except (SessionError, CropError) as exc:
        raise ExportError(f"{s.raw}: {exc}") from exc


# ---------------------------------------------------------------------------------------------
# pass 2: images


def decode_image(proto, where: str) -> np.ndarray:
    """foxglove CompressedImage (jpeg/png) or RawImage (rgb8/bgr8) -> HxWx3 uint8 RGB."""
    try:
        return codecs.decode_color(proto, where, "rgb")
    except RecordingError as exc:
        raise ExportError(str(exc)) from None


@dataclass(frozen=True)
class _ImageJob:
    """Everything one process needs to fill the image rows of one session (picklable)."""

    raw: str
    rows: dict[int, tuple[str, int]]      # frame time -> (split, row)
    crop: tuple[int, int, int, int]
    size: tuple[int, int]
    camera_wh: tuple[int, int] | None
    root: str                             # the temp dataset directory
    spill: tuple[str, dict[int, tuple[int, int, int]]] | None = None   # colour messages copied in pass 1


def _colour_messages(job: _ImageJob, wanted: dict[int, tuple[str, int]]):
    """(frame time, colour message) of the wanted frames: from the spill file, else the recording."""
    if job.spill is not None:
        path, index = job.spill
        with open(path, "rb") as fh:
            for t, (offset, size, kind) in sorted(((t, index[t]) for t in wanted if t in index),
                                                  key=lambda item: item[1][0]):
                fh.seek(offset)
                cls = CompressedImage if kind == SPILL_COMPRESSED else RawImage
                yield t, cls.FromString(fh.read(size))
        return
    for m in iter_messages(Recording(Path(job.raw)), (M.TOPIC_COLOR,)):
        yield stamp_ns(m.proto, m.log_time), m.proto


def _write_images(job: _ImageJob, progress=None) -> int:
    """Decode, crop and resize the images of one session into the split image arrays."""
    maps = {name: np.load(F.array_path(job.root, name, "images"), mmap_mode="r+")
            for name in sorted({sp for sp, _ in job.rows.values()})}
    rows = dict(job.rows)
    try:
        for t, proto in _colour_messages(job, rows):
            target = rows.pop(t, None)
            if target is None:
                continue
            img = decode_image(proto, f"{job.raw}: /camera/color at {t} ns")
            if job.camera_wh is not None and (img.shape[1], img.shape[0]) != job.camera_wh:
                raise ExportError(f"{job.raw}: /camera/color at {t} ns is {img.shape[1]}x{img.shape[0]}, "
                                  f"the calibration is {job.camera_wh[0]}x{job.camera_wh[1]}")
            name, row = target
            maps[name][row] = crop_resize(img, job.crop, job.size)
            if progress is not None:
                progress(1)
    except RecordingError as exc:
        raise ExportError(str(exc)) from exc
    for mm in maps.values():
        mm.flush()
    if rows:
        raise ExportError(f"{job.raw}: {len(rows)} selected frames lost their image on re-reading "
                          f"(first at {min(rows)} ns); was the file modified during the export?")
    return len(job.rows)


def _jobs(opts: "ExportOptions", n_tasks: int) -> int:
    return max(1, min(opts.jobs or (os.cpu_count() or 1), n_tasks))


def _run_parallel(fn, tasks: list, jobs: int, desc: str, unit: str, total: int, progress: bool,
                  weight=lambda task, result: 1) -> list:
    """fn over tasks in `jobs` spawned processes (inline when 1), results in task order."""
    with progress_bar(total=total, desc=desc, unit=unit, enabled=progress) as bar:
        if jobs == 1:
            out = []
            for task in tasks:
                out.append(fn(task))
                bar.update(weight(task, out[-1]))
            return out
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
            futures = [ex.submit(fn, task) for task in tasks]
            try:
                for fut, task in zip(futures, tasks):
                    bar.update(weight(task, fut.result()))
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
            return [f.result() for f in futures]


def _read_task(paths: tuple[Path, Path, Path]) -> SessionData:
    return read_session(*paths)


# ---------------------------------------------------------------------------------------------
# statistics, writing


def _stats(chunks: Iterable[np.ndarray], axis_keep: int) -> dict:
    """Mean and std over all but the trailing `axis_keep` axes of the concatenated chunks."""
    n = 0
    s1 = s2 = None
    for c in chunks:
        c = np.asarray(c, dtype=np.float64)
        flat = c.reshape((-1,) + c.shape[c.ndim - axis_keep:]) if axis_keep else c.reshape(-1)
        if flat.shape[0] == 0:
            continue
        a, b = flat.sum(0), np.square(flat).sum(0)
        s1 = a if s1 is None else s1 + a
        s2 = b if s2 is None else s2 + b
        n += flat.shape[0]
    if n == 0:
        return {"mean": None, "std": None, "count": 0}
    mean = s1 / n
    std = np.sqrt(np.maximum(s2 / n - mean ** 2, 0.0))
    return {"mean": mean.tolist(), "std": std.tolist(), "count": int(n)}


def _image_stats(arrays: list[np.ndarray]) -> dict:
    """Per-channel mean and std of uint8 images in [0, 1] units, exactly, from histograms."""
    hist = np.zeros((3, 256), np.int64)
    for a in arrays:
        for img in a:
            for c in range(3):
                hist[c] += cv2.calcHist([np.ascontiguousarray(img)], [c], None, [256], [0, 256]).ravel().astype(np.int64)
    n = int(hist[0].sum())
    if n == 0:
        return {"mean": None, "std": None, "count": 0}
    v = np.arange(256, dtype=np.float64) / 255.0
    mean = (hist * v).sum(1) / n
    std = np.sqrt(np.maximum((hist * v ** 2).sum(1) / n - mean ** 2, 0.0))
    return {"mean": mean.tolist(), "std": std.tolist(), "count": n}


def _save(path: Path, arr: np.ndarray) -> None:
    fh = open(path, "wb")
    try:
        np.save(fh, np.ascontiguousarray(arr), allow_pickle=False)
    finally:
        sync_close(fh)


def _clean_stale(out: Path) -> None:
    """Remove temp dirs of earlier exports to `out` whose process is gone."""
    for p in out.parent.glob(f".{out.name}.tmp-*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
            os.kill(pid, 0)
            alive = pid != os.getpid()
        except (ValueError, ProcessLookupError):
            alive = False
        except PermissionError:
            alive = True
        if not alive:
            log.info("removing stale partial export %s", p)
            shutil.rmtree(p, ignore_errors=True)


def _export_into(tmp: Path, inputs: list[tuple[Path, Path]], out: Path, opts: ExportOptions):
    """Everything of an export inside the temp directory `tmp`, then the rename to `out`."""
    spill_dir = tmp / ".spill"
    spill_dir.mkdir()
    unlabelled: list[str] = []
    todo = []
    for raw, lab in inputs:
        if not lab.is_file() and opts.skip_unlabelled and raw.is_file():
            log.warning("%s: no labels sidecar %s; skipped", raw, lab)
            unlabelled.append(str(raw))
        else:
            todo.append((raw, lab, spill_dir / f"{len(todo)}.bin"))
    try:
        data: list[SessionData] = _run_parallel(_read_task, todo, _jobs(opts, len(todo)), "reading sessions",
                                                "session", len(todo), opts.progress)
    except SessionError as exc:
        raise ExportError(str(exc)) from exc
    if not data:
        raise ExportError(f"none of the {len(inputs)} sessions has a labels sidecar")
    data.sort(key=lambda s: (int(s.frame_t[0]), s.raw_sha256))
    shas = [s.raw_sha256 for s in data]
    if len(set(shas)) != len(shas):
        raise ExportError("the same recording was given twice (identical sha256): "
                          + ", ".join(str(s.raw) for s in data if shas.count(s.raw_sha256) > 1))
    _check_mixed(data, opts)
    ks = {s.n_markers for s in data}
    if len(ks) != 1:
        raise ExportError("labels with different marker counts mixed: "
                          + "; ".join(f"{s.labels}: {s.n_markers}" for s in data))
    k_all = ks.pop()
    markers = tuple(opts.markers) if opts.markers else tuple(range(1, k_all + 1))
    if max(markers) > k_all:
        raise ExportError(f"--markers {','.join(map(str, markers))}: the labels have markers 1..{k_all}")
    mk = np.asarray(markers, dtype=np.int64) - 1
    try:
        loads_of = [s.load for s in data]
    except SessionError as exc:
        raise ExportError(str(exc)) from exc
    loads = sorted(set(loads_of))

    truths = _read_truths(data, opts)
    picked = [_pick(i, s, opts, mk) for i, s in enumerate(data)]
    for p, s in zip(picked, data):
        if len(p.frames) == 0:
            raise ExportError(f"{s.raw}: no frame passes the label QC policy ({p.excluded})")
        p.crop = _session_crop(s, opts)

    table = SampleTable(
        session=np.concatenate([np.full(len(p.frames), p.session) for p in picked]),
        load=np.concatenate([np.full(len(p.frames), loads_of[p.session], dtype=object) for p in picked]),
        t_ns=np.concatenate([data[p.session].frame_t[p.frames] for p in picked]),
        t0_ns=np.concatenate([p.hist.t[p.frames, 0] for p in picked]),
        cycle=np.concatenate([data[p.session].frame_cycle[p.frames] for p in picked]),
    )
    try:
        split = assign_splits(table, opts.split)
    except SplitError as exc:
        raise ExportError(str(exc)) from exc

    manifest = _write(tmp, data, picked, table, split, loads, loads_of, markers, mk, opts, unlabelled, truths)
    shutil.rmtree(spill_dir, ignore_errors=True)
    _finalise(tmp, out, opts.overwrite)
    return manifest, data, markers, unlabelled


def export_dataset(sessions: Iterable[str | Path], out: str | Path,
                   options: ExportOptions | None = None) -> dict:
    """Export labelled sessions to `out`; returns the summary (counts, exclusions, timing)."""
    t_start = time.perf_counter()
    opts = options or ExportOptions()
    opts.validate()
    out = Path(out)
    if out.exists() and not opts.overwrite:
        raise ExportError(f"{out}: already exists (pass --overwrite to replace it)")
    inputs = resolve_inputs(list(sessions))
    if not inputs:
        raise ExportError("no session recordings given")

    _clean_stale(out)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        manifest, data, markers, unlabelled = _export_into(tmp, inputs, out, opts)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    seconds = time.perf_counter() - t_start
    total = sum(c["total"] for c in manifest["counts"].values())
    return {
        "out": str(out), "samples": total, "counts": manifest["counts"],
        "excluded": manifest["qc"]["excluded"], "purged_at_block_borders": manifest["split"]["purged"],
        "overlapping_windows": manifest["split"]["overlapping_windows"],
        "split": manifest["split"]["kind"], "sessions": len(data), "skipped_unlabelled": unlabelled,
        "markers": list(markers), "dims": manifest["dims"],
        "bytes": int(sum(a["bytes"] for sp in manifest["arrays"].values() for a in sp.values())),
        "seconds": round(seconds, 3), "samples_per_s": round(total / seconds, 2) if seconds > 0 else None,
    }


def _read_truths(data: list[SessionData], opts: ExportOptions) -> list:
    """Each session's /sim/truth (None where it has none), in a pass of its own over the recording."""
    if not opts.with_truth:
        return [None] * len(data)
    try:
        return _run_parallel(export_truth.read_truth, [s.raw for s in data], _jobs(opts, len(data)),
                             "reading truth", "session", len(data), opts.progress)
    except export_truth.TruthError as exc:
        raise ExportError(str(exc)) from exc


def _robot_doc(s: SessionData) -> dict:
    try:
        return s.robot()
    except SessionError:
        return {}


def _write(tmp: Path, data, picked, table, split, loads, loads_of, markers, mk, opts, unlabelled,
           truths=None) -> dict:
    W, H = opts.image_size
    T, K = opts.history, len(markers)
    dims = {"T": T, "H": H, "W": W, "K": K}
    m_truth = export_truth.dense_points(truths or [])
    truth_found: dict[str, int] = {}
    if m_truth is not None:
        dims["M"] = m_truth
    offsets = np.cumsum([0] + [len(p.frames) for p in picked])
    arrays_meta: dict[str, dict] = {}
    counts: dict[str, dict] = {}
    image_mm: dict[str, np.ndarray] = {}
    rows_of: list[dict[int, tuple[str, int]]] = [dict() for _ in data]
    for si, name in enumerate(split.names):
        sel = np.flatnonzero(split.assign == si)         # already in (session, time) order
        (tmp / name).mkdir()
        n = len(sel)
        cols = {k: [] for k in F.ARRAYS if k != "images"}
        for p in picked:
            lo, hi = offsets[p.session], offsets[p.session + 1]
            local = sel[(sel >= lo) & (sel < hi)] - lo
            s = data[p.session]
            fr, lb = p.frames[local], p.labels[local]
            cols["tendon_history"].append(p.hist.q[fr].astype(np.float32))
            cols["history_time_ns"].append(p.hist.t[fr])
            cols["targets"].append(s.lab_points[lb][:, mk].astype(np.float32))
            cols["confidence"].append(s.lab_conf[lb][:, mk].astype(np.float32))
            cols["label_flags"].append(s.lab_flags[lb][:, mk].astype(np.uint32))
            cols["sync_flags"].append(p.hist.sync_flags[fr].astype(np.uint32))
            cols["load"].append(np.full(len(fr), loads.index(loads_of[p.session]), np.int16))
            cols["session"].append(np.full(len(fr), p.session, np.int32))
            cols["frame_time_ns"].append(s.frame_t[fr])
            cols["frame_number"].append(s.frame_number[fr])
            cols["cycle"].append(s.frame_cycle[fr].astype(np.int32))
            cols["block"].append(split.block[local + lo].astype(np.int32))
        arrays = {}
        for key, parts in cols.items():
            dtype, _ = F.ARRAYS[key]
            arr = np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)
            arr = arr.reshape(F.array_shape(key, n, dims))
            _save(F.array_path(tmp, name, key), arr)
            arrays[key] = arr
        if m_truth is not None:
            try:
                tarr, truth_found[name] = export_truth.split_truth(
                    truths, arrays["session"], arrays["frame_time_ns"], arrays["frame_number"], mk, m_truth)
            except export_truth.TruthError as exc:
                raise ExportError(str(exc)) from exc
            for key, arr in tarr.items():
                _save(F.array_path(tmp, name, key), arr)
        img_path = F.array_path(tmp, name, "images")
        if n:
            mm = np.lib.format.open_memmap(img_path, mode="w+", dtype=np.uint8, shape=(n, H, W, 3))
            mm.flush()
            image_mm[name] = mm
            for row, (sess, t) in enumerate(zip(arrays["session"].tolist(), arrays["frame_time_ns"].tolist())):
                rows_of[sess][int(t)] = (name, row)
        else:
            _save(img_path, np.zeros((0, H, W, 3), np.uint8))
        counts[name] = {"total": n, "by_load": {l: int((arrays["load"] == li).sum()) for li, l in enumerate(loads)},
                        "by_session": [int((arrays["session"] == i).sum()) for i in range(len(data))]}

    image_mm.clear()                                  # files exist at full size; workers map them
    jobs = [_ImageJob(str(s.raw), rows_of[p.session], p.crop, (W, H),
                      (s.camera.width, s.camera.height) if s.camera is not None else None, str(tmp), s.spill)
            for p, s in zip(picked, data)]
    total = sum(len(j.rows) for j in jobs)
    n_jobs = _jobs(opts, len(jobs))
    if n_jobs == 1:
        with progress_bar(total=total, desc="images", unit="frame", enabled=opts.progress) as bar:
            for job in jobs:
                _write_images(job, bar.update)
    else:
        _run_parallel(_write_images, jobs, n_jobs, "images", "frame", total, opts.progress,
                      weight=lambda job, n: n)
    for name in split.names:
        path = F.array_path(tmp, name, "images")
        sync_close(open(path, "rb+"))          # the memory-mapped images, on disk

    train = [n for n in split.names if n.startswith("train")]
    mapped = {n: F.map_arrays(tmp, n) for n in split.names}
    normalisation = {
        "computed_on": train,
        "tendon_history": _stats([mapped[n]["tendon_history"] for n in train], 1),
        "targets": _stats([mapped[n]["targets"] for n in train], 2),
        "images": _image_stats([mapped[n]["images"] for n in train]),
    }
    for name in split.names:
        arrays_meta[name] = {}
        for key in (*F.ARRAYS, *(F.TRUTH_ARRAYS if m_truth is not None else ())):
            path = F.array_path(tmp, name, key)
            arr = mapped[name][key] if key in F.ARRAYS else np.load(path, mmap_mode="r")
            arrays_meta[name][key] = {"dtype": str(arr.dtype), "shape": list(arr.shape),
                                      "sha256": F.sha256_file(path), "bytes": path.stat().st_size}
    del mapped

    excluded = {r: int(sum(p.excluded[r] for p in picked)) for r in REASONS}
    sources = []
    for p, s in zip(picked, data):
        sources.append({
            "index": p.session, "path": str(s.raw), "name": s.raw.name, "sha256": s.raw_sha256,
            "bytes": s.raw.stat().st_size, "labels_path": str(s.labels), "labels_sha256": s.labels_sha256,
            "rig_id": s.rig_id, "calibration_id": s.calibration_id, "load": loads_of[p.session],
            "labeller_version": s.labeller_version, "labels_calibration_id": s.labels_calibration_id,
            "program": s.meta.get("program", ""),
            "program_sha256": s.meta.get("program_sha256", ""), "truncated": s.truncated,
            "frames": int(len(s.frame_t)), "labelled_frames": int(len(s.lab_t)), "candidates": int(len(p.frames)),
            "excluded": p.excluded, "crop": list(p.crop), "image_size_source":
                [s.camera.width, s.camera.height] if s.camera is not None else None,
            "block_kind": split.block_kind.get(p.session, ""),
            "metadata": dict(sorted(s.meta.items())),
        } | ({"damaged": s.damaged} if s.damaged else {}))
    manifest = {
        "format": F.FORMAT, "format_version": F.FORMAT_VERSION,
        "software": {"tdcr": _software_version(), "numpy": np.__version__, "opencv": cv2.__version__},
        "sources": sources,
        "calibration_ids": sorted({s.calibration_id for s in data}),
        "rig_ids": sorted({s.rig_id for s in data}),
        "labeller_versions": sorted({s.labeller_version for s in data}),
        "skipped_unlabelled": unlabelled,
        "loads": loads,
        "markers": list(markers),
        "frame": M.FRAME_BASE, "units": {"targets": "m", "tendon_history": "m", "time": "ns (host clock)"},
        "dims": dims,
        "options": opts.record(),
        "split": {**opts.split.to_dict(), "names": split.names, "purged": int(split.purged),
                  "overlapping_windows": int(split.overlapping),
                  **{k: v for k, v in split.info.items() if k != "test_load"}},
        "qc": {**asdict(opts.qc), "excluded": excluded},
        "splits": split.names,
        "counts": counts,
        "arrays": arrays_meta,
        "normalisation": normalisation,
    }
    robot = export_truth.robot_entry([_robot_doc(s) for s in data], tuple(markers), [str(s.raw) for s in data])
    if robot is not None:
        manifest["robot"] = robot
    if m_truth is not None:
        manifest["truth"] = {"source": M.TOPIC_SIM_TRUTH, "arrays": list(F.TRUTH_ARRAYS), "frame": M.FRAME_BASE,
                             "samples": truth_found, "samples_without": {
                                 n: int(counts[n]["total"]) - truth_found[n] for n in split.names}}
    manifest["streams"] = write_streams(tmp, data, opts.encoder_stream, _save, F.sha256_file)
    for src, s in zip(sources, data):
        src["robot"] = robot_entry(s)
    manifest = json.loads(json.dumps(manifest))
    F.write_json_atomic(tmp / F.MANIFEST, manifest)
    for name in split.names:
        fsync_dir(tmp / name)
    fsync_dir(tmp)
    return manifest


def _finalise(tmp: Path, out: Path, overwrite: bool) -> None:
    """Rename the finished temp dir into place (replacing `out` only when asked)."""
    if out.exists() and not overwrite:
        raise ExportError(f"{out}: appeared during the export; not replaced")
    publish_dir(tmp, out)


# ---------------------------------------------------------------------------------------------
# CLI


def format_summary(summary: dict) -> str:
    lines = [f"dataset {summary['out']}: {summary['samples']} samples from {summary['sessions']} sessions, "
             f"split {summary['split']}, markers {summary['markers']}, "
             f"T={summary['dims']['T']} image {summary['dims']['W']}x{summary['dims']['H']}"]
    loads = sorted({l for c in summary["counts"].values() for l in c["by_load"]})
    width = max([len(n) for n in summary["counts"]] + [5])
    lines.append(f"  {'split':<{width}} {'total':>7} " + " ".join(f"{l:>8}" for l in loads))
    for name, c in summary["counts"].items():
        lines.append(f"  {name:<{width}} {c['total']:>7} " + " ".join(f"{c['by_load'].get(l, 0):>8}" for l in loads))
    ex = {k: v for k, v in summary["excluded"].items() if v}
    lines.append(f"  excluded: {ex if ex else 'none'}; dropped at block borders: "
                 f"{summary['purged_at_block_borders']}; test windows overlapping training: "
                 f"{summary['overlapping_windows']}")
    lines.append(f"  {summary['bytes'] / 1e6:.1f} MB in {summary['seconds']:.1f} s "
                 f"({summary['samples_per_s']} samples/s)")
    return "\n".join(lines)


def _ints(text: str, what: str, n: int | None = None) -> tuple[int, ...]:
    try:
        vals = tuple(int(v) for v in text.replace("x", ",").split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected integers separated by commas, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} integers, got {text!r}")
    return vals


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip().upper() for v in text.split(",") if v.strip()) if text.lower() != "none" else ()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="tdcr export", description="Turn labelled sessions into an ST-Net dataset (manifest + "
        "memory-mappable arrays per split), or check an existing dataset. See docs/datasets.md.")
    ap.add_argument("sessions", nargs="*", help="session recordings (*.mcap; sidecars are found beside "
                    "them and skipped if globbed) or directories of them")
    ap.add_argument("--out", type=Path, help="dataset directory to create, e.g. datasets/<name>")
    ap.add_argument("--check", type=Path, metavar="DATASET", help="validate DATASET against its manifest and exit")
    ap.add_argument("--no-hashes", action="store_true", help="with --check: skip re-hashing the arrays")
    ap.add_argument("--sources", action="store_true",
                    help="with --check: also re-hash the source recordings and sidecars that are found")
    g = ap.add_argument_group("samples")
    g.add_argument("--history", type=int, default=10, help="tendon samples per window (T)")
    g.add_argument("--spacing", default="frame", help="window row spacing: frame (the synchronised frame "
                   "states), encoder (interpolated at the encoder period) or seconds")
    g.add_argument("--image-size", default="256x256", help="output image WxH (or one number for square)")
    g.add_argument("--crop", help="fixed crop X,Y,W,H in source pixels (default: the robot's workspace "
                   "projected through the calibration)")
    g.add_argument("--crop-margin", type=float, default=0.05, help="margin around the projected workspace")
    g.add_argument("--workspace-radius", type=float, help="workspace radius about the base, m "
                   "(default: robot.json length + disk radius)")
    g.add_argument("--max-bend", type=float, default=180.0, help="largest bending angle (deg) the crop "
                   "must hold; 180 holds every shape above the base plane")
    g.add_argument("--markers", help="1-based target markers, e.g. 3,4,5 (default: all)")
    g = ap.add_argument_group("split")
    g.add_argument("--split", default="blocked", choices=POLICIES, help="split policy")
    g.add_argument("--test-fraction", type=float, default=0.2, help="share of each load's samples for test")
    g.add_argument("--val-fraction", type=float, default=0.0,
                   help="also carve a validation split (blocks, same rules) of this fraction")
    g.add_argument("--seed", type=int, default=0, help="seed of the block (or sample) choice")
    g.add_argument("--block-by", default="auto", choices=("auto", "cycle", "time"),
                   help="blocks of the blocked split: motion cycles (if recorded) or time blocks")
    g.add_argument("--block-s", type=float, default=5.0, help="time-block length, s")
    g.add_argument("--test-load", help="leave-one-load-out: the held-out load condition")
    g = ap.add_argument_group("label QC")
    g.add_argument("--exclude-flags", default=",".join(DEFAULT_LABEL_EXCLUDE),
                   help="label flags of a target marker that exclude its frame ('none' for none)")
    g.add_argument("--exclude-sync-flags", default=",".join(DEFAULT_SYNC_EXCLUDE),
                   help="sync flags within the history window that exclude a frame ('none' for none)")
    g.add_argument("--keep-invalid", action="store_true", help="keep frames with invalid target markers")
    g.add_argument("--min-confidence", type=float, default=0.0, help="least labeller confidence of a target marker")
    g.add_argument("--use-frame-flags", action="store_true", help="also apply /labels/qc frame flags")
    g.add_argument("--keep-history-gaps", action="store_true",
                   help="keep windows that cross a dropped frame or an encoder gap")
    g.add_argument("--max-encoder-gap", type=float, default=0.010,
                   help="encoder spacing: interpolating across a longer gap between reports (s) "
                   "makes the window a gap")
    g = ap.add_argument_group("inputs and output")
    g.add_argument("--encoder-stream", action="store_true",
                   help="also write each session's encoder-rate tendon stream (streams/<session>/)")
    g.add_argument("--allow-mixed-calibrations", action="store_true")
    g.add_argument("--allow-mixed-rigs", action="store_true")
    g.add_argument("--skip-unlabelled", action="store_true", help="skip sessions without labels instead of failing")
    g.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    g.add_argument("--jobs", type=int, default=0, help="parallel processes, one session each (0: one per core)")
    g.add_argument("--no-progress", action="store_true")
    g.add_argument("--json", action="store_true", help="print the summary as JSON")
    for action in ap._actions:           # show defaults where there is one to show
        if action.default not in (None, False, argparse.SUPPRESS) and "%(default)" not in (action.help or ""):
            action.help = f"{action.help or ''} (default: %(default)s)".strip()
    return ap


def options_from_args(args: argparse.Namespace) -> ExportOptions:
    size = _ints(args.image_size, "--image-size")
    if len(size) == 1:
        size = (size[0], size[0])
    if len(size) != 2:
        raise argparse.ArgumentTypeError(f"--image-size: expected WxH, got {args.image_size!r}")
    return ExportOptions(
        history=args.history, spacing=args.spacing, image_size=size,  # type: ignore[arg-type]
        crop=_ints(args.crop, "--crop", 4) if args.crop else None,   # type: ignore[arg-type]
        crop_margin=args.crop_margin, workspace_radius_m=args.workspace_radius, max_bend_deg=args.max_bend,
        markers=_ints(args.markers, "--markers") if args.markers else None,
        split=SplitPolicy(kind=args.split, test_fraction=args.test_fraction, val_fraction=args.val_fraction,
                          seed=args.seed,
                          block_by=args.block_by, block_s=args.block_s, test_load=args.test_load),
        qc=QCPolicy(exclude_label_flags=_names(args.exclude_flags),
                    exclude_sync_flags=_names(args.exclude_sync_flags), require_valid=not args.keep_invalid,
                    min_confidence=args.min_confidence, use_frame_flags=args.use_frame_flags,
                    exclude_history_gaps=not args.keep_history_gaps,
                    max_encoder_gap_s=args.max_encoder_gap),
        allow_mixed_calibrations=args.allow_mixed_calibrations, allow_mixed_rigs=args.allow_mixed_rigs,
        skip_unlabelled=args.skip_unlabelled, overwrite=args.overwrite, progress=not args.no_progress,
        jobs=args.jobs, encoder_stream=args.encoder_stream,
    )


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.check is not None:
        problems = F.check_dataset(args.check, verify_hashes=not args.no_hashes)
        if args.sources and not problems:
            more, notes = F.check_sources(F.read_manifest(args.check))
            problems += more
            for n in notes:
                print(f"tdcr export --check: {n}", file=sys.stderr)
        if problems:
            for p in problems:
                print(f"tdcr export --check: {p}", file=sys.stderr)
            return 1
        manifest = F.read_manifest(args.check)
        counts = ", ".join(f"{k} {v['total']}" for k, v in manifest["counts"].items())
        print(f"{args.check}: ok ({counts}; split {manifest['split']['kind']})")
        return 0
    if not args.sessions or args.out is None:
        ap.error("give session recordings and --out (or --check DATASET)")
    try:
        opts = options_from_args(args)
        summary = export_dataset(args.sessions, args.out, opts)
    except argparse.ArgumentTypeError as exc:
        ap.error(str(exc))
    except (ExportError, F.DatasetError) as exc:
        print(f"tdcr export: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
