"""Label whole sessions: raw recording in, `<session>.labels.mcap` out, plus a summary.

`label_session` runs one recording in this process; `label_sessions` fans several out over
worker processes (one session per process, frames in order within it, since identity tracking is
sequential). When the recording carries /sim/truth, the result includes the labeller's accuracy
against it (and the naive baseline's), which is what `tdcr bench label` and `make demo` print.
"""

from __future__ import annotations

import logging
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from labeling._version import __version__
from labeling.calib import (CALIBRATION_ATTACHMENT, ROBOT_ATTACHMENT, LabelCalibration,
                            RobotGeometry, calibration_from_bytes)
from labeling.errors import LabelError
from labeling.frame import FrameLabel, FrameLabeller, LabelParams
from labeling.qc import reasons
from labeling.smooth import smooth_points
from labeling.writer import SidecarWriter
from tdcr.recording import (Recording, RecordingError, check_rig_recording, iter_frames, open_recording,
                            sidecar_path)
from tdcr.messages import LABEL_FLAGS, TOPIC_COLOR, TOPIC_DEPTH
from tdcr.transforms import transform

log = logging.getLogger(__name__)


@dataclass
class Accuracy:
    """Errors against /sim/truth (backbone points at the markers), metres."""

    errors: list[float] = field(default_factory=list)          # valid, unflagged markers
    flagged_errors: list[float] = field(default_factory=list)  # valid but flagged
    naive_errors: list[float] = field(default_factory=list)    # baseline, every detected marker
    markers: int = 0                  # marker slots in frames with truth
    unflagged: int = 0
    identity_swaps: int = 0           # unflagged labels nearer another marker's truth
    flagged_swaps: int = 0
    frames: int = 0

    def add(self, lab: FrameLabel, truth_base: np.ndarray, naive_base: np.ndarray) -> None:
        K = len(lab.flags)
        if truth_base.shape != (K, 3):
            return
        self.frames += 1
        self.markers += K
        for k in range(K):
            if lab.valid[k]:
                e = float(np.linalg.norm(lab.points_base[k] - truth_base[k]))
                nearest = int(np.argmin(np.linalg.norm(truth_base - lab.points_base[k], axis=1)))
                if lab.flags[k] == 0:
                    self.errors.append(e)
                    self.unflagged += 1
                    self.identity_swaps += int(nearest != k)
                else:
                    self.flagged_errors.append(e)
                    self.flagged_swaps += int(nearest != k)
            if np.all(np.isfinite(naive_base[k])):
                self.naive_errors.append(float(np.linalg.norm(naive_base[k] - truth_base[k])))

    def merge(self, o: "Accuracy") -> None:
        for name in ("errors", "flagged_errors", "naive_errors"):
            getattr(self, name).extend(getattr(o, name))
        for name in ("markers", "unflagged", "identity_swaps", "flagged_swaps", "frames"):
            setattr(self, name, getattr(self, name) + getattr(o, name))

    def summary(self) -> dict[str, Any]:
        e = np.asarray(self.errors) * 1e3
        n = np.asarray(self.naive_errors) * 1e3
        f = np.asarray(self.flagged_errors) * 1e3

        def rms(a):
            return float(np.sqrt(np.mean(a ** 2))) if a.size else None
        return {
            "frames_with_truth": self.frames,
            "marker_error_rms_mm": rms(e),
            "marker_error_p95_mm": float(np.percentile(e, 95)) if e.size else None,
            "marker_error_max_mm": float(e.max()) if e.size else None,
            "flagged_marker_error_rms_mm": rms(f),
            "flagged_fraction": 1.0 - self.unflagged / self.markers if self.markers else None,
            "identity_swaps": self.identity_swaps,
            "identity_swaps_flagged": self.flagged_swaps,
            "naive_error_rms_mm": rms(n),
        }


@dataclass
class SessionResult:
    path: str
    output: str | None = None
    frames: int = 0
    fully_labelled: int = 0           # every marker valid and unflagged
    flagged: int = 0                  # frames with any flag
    by_reason: dict[str, int] = field(default_factory=dict)  # frames showing each flag
    truncated: bool = False
    stopped_at: int | None = None
    stop_reason: str = ""
    damaged: list[str] = field(default_factory=list)   # damaged ranges skipped, one line each
    error: str | None = None
    seconds: float = 0.0              # the whole label_session call, set-up included
    setup_seconds: float = 0.0        # opening, calibration and colour tables, kernel loading
    label_seconds: float = 0.0        # decode + label only (no file reading or writing)
    cpu_seconds: float = 0.0          # process CPU time of the whole session (fair on a busy host)
    accuracy: Accuracy | None = None

    @property
    def frames_per_s(self) -> float:
        """Frames a second of the session's work: reading, decoding, labelling, writing the
        sidecar; not the set-up (which in a fresh worker is mostly kernel loading)."""
        work = self.seconds - self.setup_seconds
        return self.frames / work if work > 0 else 0.0


@dataclass
class LabelSummary:
    sessions: list[SessionResult]

    @property
    def ok(self) -> bool:
        return all(s.error is None for s in self.sessions)

    def accuracy(self) -> Accuracy | None:
        accs = [s.accuracy for s in self.sessions if s.accuracy is not None and s.accuracy.frames]
        if not accs:
            return None
        total = Accuracy()
        for a in accs:
            total.merge(a)
        return total

    def to_dict(self) -> dict[str, Any]:
        acc = self.accuracy()
        return {"sessions": [{k: v for k, v in asdict(s).items() if k != "accuracy"}
                             | {"accuracy": s.accuracy.summary() if s.accuracy and s.accuracy.frames else None}
                             for s in self.sessions],
                "accuracy": acc.summary() if acc else None}


def _load_calibration(rec: Recording, override: str | Path | None) -> LabelCalibration:
    if override is not None:
        p = Path(override)
        try:
            data = p.read_bytes()
        except OSError as exc:
            raise LabelError(f"{p}: cannot read calibration: {exc.strerror}") from None
        return calibration_from_bytes(data, str(p))
    if CALIBRATION_ATTACHMENT not in rec.attachments:
        raise LabelError(f"{rec.path}: recording has no calibration (attachment "
                         f"{CALIBRATION_ATTACHMENT!r} missing; attachments: "
                         f"{sorted(rec.attachments) or 'none'}); pass --calibration FILE")
    return calibration_from_bytes(rec.attachments[CALIBRATION_ATTACHMENT],
                                  f"{rec.path}: attachment {CALIBRATION_ATTACHMENT}")


def _load_robot(rec: Recording, override: str | Path | None) -> RobotGeometry:
    if override is not None:
        p = Path(override)
        try:
            return RobotGeometry.from_bytes(p.read_bytes(), str(p))
        except OSError as exc:
            raise LabelError(f"{p}: cannot read robot description: {exc.strerror}") from None
    if ROBOT_ATTACHMENT not in rec.attachments:
        raise LabelError(f"{rec.path}: recording has no robot description (attachment "
                         f"{ROBOT_ATTACHMENT!r} missing); pass --robot FILE")
    return RobotGeometry.from_bytes(rec.attachments[ROBOT_ATTACHMENT],
                                    f"{rec.path}: attachment {ROBOT_ATTACHMENT}")


def _truth_base(truth: Any, K: int) -> np.ndarray | None:
    if truth is None:
        return None
    a = np.asarray(truth.backbone_at_markers_base or truth.markers_base, dtype=float)
    return a.reshape(-1, 3) if a.size == 3 * K else None


def _smooth(labels: list[FrameLabel], half_window: int, camera_T_base: np.ndarray) -> None:
    if half_window <= 0 or len(labels) < 3:
        return
    t = np.array([lab.timestamp for lab in labels])
    K = len(labels[0].flags)
    for k in range(K):
        pts = np.array([lab.points_base[k] for lab in labels])
        ok = np.array([bool(lab.valid[k] and lab.flags[k] == 0) for lab in labels])
        sm = smooth_points(t, pts, ok, half_window)
        for lab, p in zip(labels, sm):
            lab.points_base[k] = p
            lab.points_camera[k] = transform(camera_T_base, p[None])[0]


def label_session(path: str | Path, out: str | Path | None = None, params: LabelParams | None = None,
                  calibration: str | Path | None = None, robot: str | Path | None = None,
                  progress: Callable[[int], None] | None = None, clock=None) -> SessionResult:
    """Label one recording; writes the sidecar atomically. Raises LabelError on bad input."""
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    params = params or LabelParams()
    path = Path(path)
    res = SessionResult(str(path))
    try:
        rec = open_recording(path)
        check_rig_recording(rec)
    except RecordingError as exc:
        raise LabelError(str(exc)) from None
    cal = _load_calibration(rec, calibration)
    geo = _load_robot(rec, robot)
    from tdcr.messages import TOPIC_SIM_TRUTH
    from labeling._fit import warm_up
    labeller = FrameLabeller(cal, geo, params, naive=TOPIC_SIM_TRUTH in rec.topics or not rec.complete)
    warm_up()
    res.setup_seconds = time.perf_counter() - t_start
    K = len(geo.marker_s)
    labels: list[FrameLabel] = []
    truths: list[np.ndarray | None] = []
    label_s = 0.0
    for frame in _frames(rec):
        t0 = time.perf_counter()
        try:
            img, order = frame.decode_color()
        except RecordingError as exc:
            raise LabelError(f"{path}: {exc}") from None
        lab = labeller.label(frame.timestamp, img, order, frame.depth,
                             frame.frame_number if frame.frame_number is not None else len(labels))
        label_s += time.perf_counter() - t0
        labels.append(lab)
        truths.append(_truth_base(frame.truth, K))
        if progress is not None:
            progress(1)
    if not labels:
        if rec.truncated:
            raise LabelError(f"{path}: no complete frame before the recording becomes unreadable "
                             f"at byte offset {rec.stopped_at} ({rec.stop_reason})")
        if _no_frame_topics(rec):
            raise LabelError(f"{path}: not a rig recording: no /camera/color and /camera/depth "
                             f"frames (topics: {sorted(rec.topics) or 'none'})")
        raise LabelError(f"{path}: recording holds no colour+depth frame pair")
    _smooth(labels, params.smooth_half_window, np.linalg.inv(cal.base_T_camera))
    acc = Accuracy()
    for lab, tb in zip(labels, truths):
        if tb is not None:
            naive_b = transform(cal.base_T_camera, lab.naive_camera)
            acc.add(lab, tb, naive_b)
    res.accuracy = acc if acc.frames else None
    res.frames = len(labels)
    by_reason = {name: 0 for name in LABEL_FLAGS}
    for lab in labels:
        ff = lab.frame_flags
        if ff:
            res.flagged += 1
            for name in reasons(ff):
                by_reason[name] += 1
        elif lab.valid.all():
            res.fully_labelled += 1
    res.by_reason = by_reason
    res.truncated, res.stopped_at, res.stop_reason = rec.truncated, rec.stopped_at, rec.stop_reason
    res.damaged = [d.describe() for d in rec.damaged]
    out_path = Path(out) if out is not None else sidecar_path(path)
    if out_path.resolve() == path.resolve():
        raise LabelError(f"{path}: refusing to write labels over the raw recording")
    w = SidecarWriter(out_path)
    try:
        if clock is None:
            from tdcr.clock import HostClock
            clock = HostClock()
        w.metadata("labels", {
            "labeller": "tdcr labeling", "version": __version__, "params": params.to_dict(),
            "source": path.name, "source_bytes": str(rec.size), "source_complete": str(rec.complete),
            "truncated": str(rec.truncated), "stopped_at": str(rec.stopped_at),
            "stop_reason": rec.stop_reason, "calibration_id": cal.calibration_id,
            "robot": asdict(geo), "created_ns": str(int(clock.now_ns())),
            "points": "robot_base backbone centreline at each marker; NaN where not valid"}
            | ({"damaged": [d.as_dict() for d in rec.damaged]} if rec.damaged else {}))
        w.metadata("label_summary", {"frames": str(res.frames), "fully_labelled": str(res.fully_labelled),
                                     "flagged": str(res.flagged), "by_reason": by_reason})
        for lab in labels:
            w.write(lab)
        res.output = str(w.close())
    except BaseException:
        w.abort()
        raise
    res.seconds = time.perf_counter() - t_start
    res.cpu_seconds = time.process_time() - cpu_start
    res.label_seconds = label_s
    return res


def _frames(rec: Recording):
    """The recording's frames; a reading error is the labeller's error."""
    try:
        yield from iter_frames(rec)
    except RecordingError as exc:
        raise LabelError(str(exc)) from None


def _no_frame_topics(rec: Recording) -> bool:
    return TOPIC_COLOR not in rec.topics or TOPIC_DEPTH not in rec.topics


def _worker(path: str, out: str | None, params: LabelParams, calibration, robot, queue) -> SessionResult:
    import cv2
    cv2.setNumThreads(1)
    tick = None
    if queue is not None:
        buf = [0]

        def tick(n: int) -> None:
            buf[0] += n
            if buf[0] >= 20:
                queue.put(buf[0])
                buf[0] = 0
    try:
        res = label_session(path, out, params, calibration, robot, tick)
    except LabelError as exc:
        res = SessionResult(path, error=str(exc))
    except Exception as exc:  # one broken file must not sink the batch
        log.debug("%s", traceback.format_exc())
        res = SessionResult(path, error=f"{type(exc).__name__}: {exc}")
    return res


def label_sessions(paths: Sequence[str | Path], jobs: int | None = None,
                   params: LabelParams | None = None, calibration: str | Path | None = None,
                   robot: str | Path | None = None, progress: bool = True) -> LabelSummary:
    """Label several sessions in parallel processes; errors are reported per session."""
    from tdcr.progress import bar as progress_bar

    params = params or LabelParams()
    paths = [str(p) for p in paths]
    if not paths:
        return LabelSummary([])
    import os
    jobs = max(1, min(jobs or (os.cpu_count() or 1), len(paths)))
    bar = progress_bar(total=None, unit="frame", desc="labelling", enabled=progress, leave=False)
    results: dict[str, SessionResult] = {}
    try:
        if jobs == 1:
            for p in paths:
                results[p] = _worker(p, None, params, calibration, robot, None) if not progress else \
                    _run_inline(p, params, calibration, robot, bar)
        else:
            import multiprocessing as mp
            ctx = mp.get_context("spawn")
            with ctx.Manager() as mgr:
                q = mgr.Queue() if progress else None
                with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as ex:
                    futs = {ex.submit(_worker, p, None, params, calibration, robot, q): p for p in paths}
                    pending = set(futs)
                    while pending:
                        done = {f for f in pending if f.done()}
                        for f in done:
                            results[futs[f]] = f.result()
                        pending -= done
                        while q is not None and not q.empty():
                            bar.update(q.get())
                        if pending:
                            time.sleep(0.1)
    finally:
        bar.close()
    return LabelSummary([results[p] for p in paths])


def _run_inline(path: str, params, calibration, robot, bar) -> SessionResult:
    try:
        return label_session(path, None, params, calibration, robot, bar.update)
    except LabelError as exc:
        return SessionResult(path, error=str(exc))
    except Exception as exc:  # one broken file must not sink the batch
        log.debug("%s", traceback.format_exc())
        return SessionResult(path, error=f"{type(exc).__name__}: {exc}")


def format_summary(summary: LabelSummary) -> str:
    """Plain-text table: one row per session (its `fps` is SessionResult.frames_per_s, said
    under the table), then the accuracy against truth if any."""
    cols = ["session", "frames", "full", "flagged"] + [n.lower() for n in LABEL_FLAGS] + ["fps", "note"]
    rows = []
    for s in summary.sessions:
        name = Path(s.path).name
        if s.error:
            rows.append([name] + ["-"] * (len(cols) - 3) + ["-", "ERROR: " + s.error])
            continue
        note = f"truncated at byte {s.stopped_at}" if s.truncated else ""
        rows.append([name, str(s.frames), str(s.fully_labelled), str(s.flagged)]
                    + [str(s.by_reason.get(n, 0)) for n in LABEL_FLAGS]
                    + [f"{s.frames_per_s:.0f}", note])
    widths = [max(len(c), *(len(r[i]) for r in rows)) if i < len(cols) - 1 else 0
              for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths)).rstrip()]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
    lines.append("fps: frames a second of reading, decoding, labelling and writing the sidecar "
                 "(set-up and kernel loading not included)")
    acc = summary.accuracy()
    if acc is not None:
        a = acc.summary()
        fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
        lines.append("")
        lines.append(f"accuracy vs /sim/truth over {a['frames_with_truth']} frames: "
                     f"RMS {fmt(a['marker_error_rms_mm'])} mm, p95 {fmt(a['marker_error_p95_mm'])} mm, "
                     f"max {fmt(a['marker_error_max_mm'])} mm (unflagged markers); "
                     f"flagged {100 * (a['flagged_fraction'] or 0):.1f} %; identity swaps "
                     f"{a['identity_swaps']}; naive baseline RMS {fmt(a['naive_error_rms_mm'])} mm")
    return "\n".join(lines)
