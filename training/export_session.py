"""One labelled session read into per-frame tables, and the tendon history of its frames.

Reads the raw recording and its `.labels.mcap` sidecar through `tdcr.recording` (so a recording
cut short by a crash gives what it holds, and a damaged chunk costs only its own frames),
keeping only the small topics: frame sync, encoder
states, calibration, transforms, labels, and the timestamps of the colour images. Images are
decoded later, only for the frames that become samples.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tdcr import messages as M
from tdcr.recording import Recording, RecordingError, codecs, is_sidecar, iter_messages, sidecar_path
from tdcr.recording.codecs import stamp_ns

from .dataset_format import sha256_file
from .export_crop import CameraModel, Workspace

log = logging.getLogger(__name__)


class SessionError(ValueError):
    """A session that cannot be exported; the message names the file and the field."""


@dataclass
class SessionData:
    raw: Path
    labels: Path
    raw_sha256: str
    labels_sha256: str
    meta: dict[str, str]                    # metadata record `session`
    labels_meta: dict[str, dict[str, str]]  # every metadata record of the sidecar
    attachments: dict[str, bytes]
    truncated: bool
    camera: CameraModel | None
    # per frame of /rig/frame_sync, sorted by time
    frame_t: np.ndarray                     # int64 [F]
    frame_number: np.ndarray                # int64 [F]
    frame_q: np.ndarray                     # float64 [F, 4]
    frame_flags: np.ndarray                 # uint32 [F]
    frame_cycle: np.ndarray                 # int64 [F]
    # /tendons/state, sorted by time
    enc_t: np.ndarray                       # int64 [E]
    enc_q: np.ndarray                       # float64 [E, 4]
    image_t: np.ndarray                     # int64, sorted: times of /camera/color messages
    # /labels/markers_3d, sorted by time
    lab_t: np.ndarray                       # int64 [L]
    lab_frame_number: np.ndarray            # int64 [L]
    lab_points: np.ndarray                  # float64 [L, K, 3]
    lab_valid: np.ndarray                   # bool [L, K]
    lab_conf: np.ndarray                    # float32 [L, K]
    lab_flags: np.ndarray                   # uint32 [L, K]
    qc_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    qc_flags: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint32))
    spill: tuple[str, dict[int, tuple[int, int, int]]] | None = None   # file, time -> (offset, size, kind)
    damaged: list[dict] = field(default_factory=list)  # ranges of the recording skipped as unreadable

    # -- provenance -----------------------------------------------------------------------

    def calibration_doc(self) -> dict | None:
        data = self.attachments.get("calibration.json")
        if data is None:
            return None
        try:
            doc = json.loads(data)
        except ValueError as exc:
            raise SessionError(f"{self.raw}: attachment calibration.json is not valid JSON: {exc}") from exc
        return doc if isinstance(doc, dict) else None

    @property
    def rig_id(self) -> str:
        if self.meta.get("rig_id"):
            return self.meta["rig_id"]
        doc = self.calibration_doc() or {}
        return str(doc.get("rig_id", "")) or "unknown"

    @property
    def calibration_id(self) -> str:
        if self.meta.get("calibration_id"):
            return self.meta["calibration_id"]
        doc = self.calibration_doc() or {}
        return str(doc.get("id", "")) or "unknown"

    @property
    def load(self) -> str:
        raw = self.meta.get("load")
        if raw is None or raw == "":
            raise SessionError(f"{self.raw}: metadata 'session' has no field 'load' (the load condition)")
        try:
            val = json.loads(raw)
        except ValueError:
            return raw
        if isinstance(val, dict):
            for key in ("name", "preset", "id"):
                if val.get(key):
                    return str(val[key])
            raise SessionError(f"{self.raw}: metadata 'session' field 'load' has no name: {raw!r}")
        return str(val) if not isinstance(val, str) else val

    @property
    def labeller_version(self) -> str:
        for name in sorted(self.labels_meta):
            rec = self.labels_meta[name]
            for key in ("labeller_version", "labeler_version", "version", "software_version"):
                if rec.get(key):
                    who = rec.get("labeller", "")
                    return f"{who} {rec[key]}".strip()
        return "unknown"

    @property
    def labels_calibration_id(self) -> str:
        """The calibration the labeller used (may differ from the recording's when overridden)."""
        for name in sorted(self.labels_meta):
            if self.labels_meta[name].get("calibration_id"):
                return self.labels_meta[name]["calibration_id"]
        return ""

    def check_labels_source(self) -> None:
        """Refuse a sidecar that says it was made from a different file than this recording."""
        size = self.raw.stat().st_size
        for name in sorted(self.labels_meta):
            rec = self.labels_meta[name]
            for key in ("source_sha256",):
                if rec.get(key) and rec[key] != self.raw_sha256:
                    raise SessionError(f"{self.labels}: metadata {name!r} field {key!r} is {rec[key][:12]}..., "
                                       f"but {self.raw} has sha256 {self.raw_sha256[:12]}... (labels of "
                                       f"another recording?)")
            if rec.get("source_bytes") and rec.get("source_complete", "True") == "True":
                try:
                    want = int(rec["source_bytes"])
                except ValueError:
                    continue
                if want != size:
                    raise SessionError(f"{self.labels}: metadata {name!r} field 'source_bytes' is {want}, "
                                       f"but {self.raw} has {size} bytes (labels of another recording?)")
        if self.labels_calibration_id and self.labels_calibration_id != self.calibration_id:
            log.warning("%s: labelled with calibration %s, the recording carries %s", self.labels,
                        self.labels_calibration_id[:12], self.calibration_id[:12])

    def robot(self) -> dict:
        data = self.attachments.get("robot.json")
        if data is None:
            raise SessionError(f"{self.raw}: no attachment 'robot.json' (the robot description, needed "
                               f"for the workspace crop); give --crop or --workspace-radius")
        try:
            doc = json.loads(data)
        except ValueError as exc:
            raise SessionError(f"{self.raw}: attachment robot.json is not valid JSON: {exc}") from exc
        if isinstance(doc, dict) and isinstance(doc.get("robot"), dict):
            doc = doc["robot"]
        if not isinstance(doc, dict):
            raise SessionError(f"{self.raw}: attachment robot.json is not a JSON object")
        return doc

    def workspace(self, max_bend_deg: float = 180.0) -> Workspace:
        doc = self.robot()
        length = doc.get("length")
        if not isinstance(length, (int, float)) or not length > 0:
            raise SessionError(f"{self.raw}: attachment robot.json field 'length' must be a positive "
                               f"number of metres, got {length!r}")
        extra = max(float(doc.get("disk_radius", 0.0) or 0.0), float(doc.get("marker_radius", 0.0) or 0.0))
        return Workspace(float(length), extra, max_bend_deg)

    @property
    def n_markers(self) -> int:
        return int(self.lab_points.shape[1])

    @property
    def duration_s(self) -> float:
        return float(self.frame_t[-1] - self.frame_t[0]) * 1e-9 if len(self.frame_t) > 1 else 0.0


def session_camera(attachments: dict[str, bytes], cal, tf, path: Path) -> CameraModel | None:
    """The camera model of a recording: its /camera/calibration and /tf messages (None where it
    has none), each falling back to its calibration.json attachment."""
    cal_doc = None
    if "calibration.json" in attachments:
        try:
            cal_doc = json.loads(attachments["calibration.json"])
        except ValueError as exc:
            raise SessionError(f"{path}: attachment calibration.json is not valid JSON: {exc}") from exc
    return _camera_from_messages(cal, tf, path, cal_doc if isinstance(cal_doc, dict) else None)


def _camera_from_messages(cal, tf, path: Path, cal_doc: dict | None) -> CameraModel | None:
    """The camera model of the recording's /camera/calibration and /tf, each falling back to
    the calibration.json attachment."""
    try:
        intr = (codecs.decode_calibration(cal, f"{path}: /camera/calibration")
                if cal is not None and len(cal.K) == 9 else None)
        if intr is None and cal_doc:
            intr = codecs.calibration_doc_intrinsics(cal_doc, str(path))
        cam_T_base = codecs.camera_T_base(tf) if tf is not None else None
        if cam_T_base is None and cal_doc:
            cam_T_base = codecs.calibration_doc_camera_T_base(cal_doc, str(path))
    except RecordingError as exc:
        raise SessionError(str(exc)) from exc
    if intr is None or cam_T_base is None or intr.width <= 0 or intr.height <= 0:
        return None
    return CameraModel(intr.width, intr.height, intr.K(), intr.dist(), cam_T_base)


def resolve_inputs(paths: list[str | Path]) -> list[tuple[Path, Path]]:
    """Raw session paths (directories expanded; label and estimate sidecars given by a glob skipped)
    + label sidecar paths."""
    raws: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            raws += sorted(q for q in p.glob("*.mcap") if not is_sidecar(q))
        elif is_sidecar(p):
            continue
        else:
            raws.append(p)
    seen: set[Path] = set()
    out = []
    for r in raws:
        key = r.resolve()
        if key in seen:
            continue
        seen.add(key)
        out.append((r, sidecar_path(r)))
    return out


def _read_labels(labels: Path):
    lrec = Recording(labels)
    labs, qcs = [], []
    try:
        for m in iter_messages(lrec, (M.TOPIC_LABELS_3D, M.TOPIC_LABELS_QC)):
            p = m.proto
            if m.topic == M.TOPIC_LABELS_QC:
                qcs.append((stamp_ns(p, m.log_time), int(p.flags)))
                continue
            k = len(p.valid)
            t = stamp_ns(p, m.log_time)
            if k == 0 or len(p.points_base) != 3 * k:
                raise SessionError(f"{labels}: /labels/markers_3d at {t} ns has {len(p.points_base)} "
                                   f"points_base values for {k} markers (expected 3 per marker)")
            conf = list(p.confidence) if len(p.confidence) == k else [1.0] * k
            flags = list(p.flags) if len(p.flags) == k else [0] * k
            labs.append((t, int(p.frame_number), tuple(p.points_base), tuple(p.valid), conf, flags))
    except RecordingError as exc:
        raise SessionError(str(exc)) from exc
    if not labs:
        raise SessionError(f"{labels}: no /labels/markers_3d messages")
    return lrec, labs, qcs


SPILL_COMPRESSED, SPILL_RAW = 0, 1


def read_session(raw: Path, labels: Path, spill: Path | None = None) -> SessionData:
    """Read the small topics of a session and its labels; SessionError on anything unusable.

    With `spill`, the colour messages of labelled frames are copied into that file as they pass
    (serialised protobuf), so the image pass reads them back without decompressing the
    recording a second time.
    """
    if not raw.is_file():
        raise SessionError(f"{raw}: no such recording")
    if not labels.is_file():
        raise SessionError(f"{raw}: no labels sidecar {labels} (run `tdcr label {raw}` first)")
    lrec, labs, qcs = _read_labels(labels)
    labelled = {x[0] for x in labs}
    rec = Recording(raw)
    frames, enc, image_t = [], [], []
    spill_index: dict[int, tuple[int, int, int]] = {}
    cal = tf = None
    topics = (M.TOPIC_FRAME_SYNC, M.TOPIC_TENDON_STATE, M.TOPIC_COLOR, M.TOPIC_CAMERA_CALIBRATION, M.TOPIC_TF)
    spill_fh = open(spill, "wb") if spill is not None else None
    try:
        for m in iter_messages(rec, topics):
            if m.topic == M.TOPIC_FRAME_SYNC:
                p = m.proto
                if len(p.q) != 4:
                    raise SessionError(f"{raw}: /rig/frame_sync at log time {m.log_time} has q of length "
                                       f"{len(p.q)}, expected 4")
                frames.append((stamp_ns(p, m.log_time), int(p.frame_number), tuple(p.q), int(p.flags),
                               int(getattr(p, "cycle", 0))))
            elif m.topic == M.TOPIC_TENDON_STATE:
                p = m.proto
                if len(p.q) != 4:
                    raise SessionError(f"{raw}: /tendons/state seq {p.seq} has q of length {len(p.q)}, expected 4")
                enc.append((stamp_ns(p, m.log_time), tuple(p.q)))
            elif m.topic == M.TOPIC_COLOR:
                t = stamp_ns(m.proto, m.log_time)
                image_t.append(t)
                if spill_fh is not None and t in labelled and t not in spill_index:
                    data = m.proto.SerializeToString()
                    kind = SPILL_COMPRESSED if hasattr(m.proto, "format") else SPILL_RAW
                    spill_index[t] = (spill_fh.tell(), len(data), kind)
                    spill_fh.write(data)
            elif m.topic == M.TOPIC_CAMERA_CALIBRATION and cal is None:
                cal = m.proto
            elif m.topic == M.TOPIC_TF and tf is None:
                if {m.proto.parent_frame_id, m.proto.child_frame_id} == {M.FRAME_CAMERA, M.FRAME_BASE}:
                    tf = m.proto
    except RecordingError as exc:
        raise SessionError(str(exc)) from exc
    finally:
        if spill_fh is not None:
            spill_fh.close()
    if not frames:
        raise SessionError(f"{raw}: no /rig/frame_sync messages (is this a rig recording?)")
    if not enc:
        raise SessionError(f"{raw}: no /tendons/state messages")
    if not image_t:
        raise SessionError(f"{raw}: no /camera/color images")

    ks = {len(x[3]) for x in labs}
    if len(ks) != 1:
        raise SessionError(f"{labels}: /labels/markers_3d marker counts differ between frames: {sorted(ks)}")

    frames.sort(key=lambda r: r[0])
    enc.sort(key=lambda r: r[0])
    labs.sort(key=lambda r: r[0])
    k = ks.pop()
    camera = session_camera(rec.attachments, cal, tf, raw)
    data = SessionData(
        raw=raw, labels=labels, raw_sha256=sha256_file(raw), labels_sha256=sha256_file(labels),
        meta=dict(rec.session), labels_meta={k_: dict(v) for k_, v in lrec.metadata.items()},
        attachments=dict(rec.attachments), truncated=bool(rec.truncated or lrec.truncated),
        camera=camera,
        frame_t=np.array([f[0] for f in frames], np.int64),
        frame_number=np.array([f[1] for f in frames], np.int64),
        frame_q=np.array([f[2] for f in frames], np.float64).reshape(-1, 4),
        frame_flags=np.array([f[3] for f in frames], np.uint32),
        frame_cycle=np.array([f[4] for f in frames], np.int64),
        enc_t=np.array([e[0] for e in enc], np.int64),
        enc_q=np.array([e[1] for e in enc], np.float64).reshape(-1, 4),
        image_t=np.unique(np.array(image_t, np.int64)),
        lab_t=np.array([x[0] for x in labs], np.int64),
        lab_frame_number=np.array([x[1] for x in labs], np.int64),
        lab_points=np.array([x[2] for x in labs], np.float64).reshape(-1, k, 3),
        lab_valid=np.array([x[3] for x in labs], bool).reshape(-1, k),
        lab_conf=np.array([x[4] for x in labs], np.float32).reshape(-1, k),
        lab_flags=np.array([x[5] for x in labs], np.uint32).reshape(-1, k),
        qc_t=np.array([q[0] for q in qcs], np.int64), qc_flags=np.array([q[1] for q in qcs], np.uint32),
        spill=(str(spill), spill_index) if spill is not None else None,
        damaged=[d.as_dict() for d in rec.damaged],
    )
    data.check_labels_source()
    if np.any(np.diff(data.frame_t) <= 0):
        raise SessionError(f"{raw}: /rig/frame_sync timestamps are not strictly increasing")
    if data.truncated:
        log.warning("%s: truncated recording or sidecar; exporting what was read", raw)
    if data.damaged:
        log.warning("%s: %d damaged range(s) skipped (%s); exporting the rest", raw, len(data.damaged),
                    "; ".join(d.describe() for d in rec.damaged))
    return data


# -- tendon history ---------------------------------------------------------------------------

@dataclass
class History:
    ok: np.ndarray          # bool [F]: the frame has a full window inside the session
    q: np.ndarray           # float64 [F, T, 4]
    t: np.ndarray           # int64 [F, T]
    sync_flags: np.ndarray  # uint32 [F]: OR of SYNC_FLAGS over the window
    gap: np.ndarray         # bool [F]
    spacing_ns: float       # nominal spacing of the window rows


def frame_history(s: SessionData, length: int) -> History:
    """Windows of the last `length` synchronised frame states (/rig/frame_sync q), ending at the frame."""
    F = len(s.frame_t)
    ok = np.arange(F) >= length - 1
    idx = np.clip(np.arange(F)[:, None] - np.arange(length - 1, -1, -1)[None, :], 0, F - 1)
    q = s.frame_q[idx]
    t = s.frame_t[idx]
    flags = np.bitwise_or.reduce(s.frame_flags[idx], axis=1).astype(np.uint32)
    gap = np.zeros(F, bool)
    if length > 1:
        fn = s.frame_number[idx]
        if np.any(s.frame_number):
            gap |= np.any(np.diff(fn, axis=1) != 1, axis=1)
        drop = (s.frame_flags[idx[:, 1:]] & M.SYNC_FLAGS["FRAME_DROP_BEFORE"]) != 0
        gap |= np.any(drop, axis=1)
    spacing = float(np.median(np.diff(s.frame_t))) if F > 1 else 0.0
    return History(ok, q, t, flags, gap, spacing)


def encoder_period_ns(s: SessionData) -> float:
    if len(s.enc_t) < 2:
        raise SessionError(f"{s.raw}: fewer than two /tendons/state samples")
    return float(np.median(np.diff(s.enc_t)))


def encoder_history(s: SessionData, length: int, spacing_ns: float, max_gap_ns: float) -> History:
    """Windows of `length` tendon states interpolated from /tendons/state every `spacing_ns`.

    Linear interpolation between the bracketing encoder samples, never extrapolated: a window
    reaching before the first or after the last sample is not ok. A row interpolated across a
    bracket longer than `max_gap_ns` marks the window as crossing a gap.
    """
    F = len(s.frame_t)
    offs = np.rint(np.arange(length - 1, -1, -1) * spacing_ns).astype(np.int64)
    t = s.frame_t[:, None] - offs[None, :]
    ok = (t[:, 0] >= s.enc_t[0]) & (t[:, -1] <= s.enc_t[-1])
    base = s.enc_t[0]
    x = (s.enc_t - base).astype(np.float64)
    tf = (t - base).astype(np.float64)
    q = np.stack([np.interp(tf, x, s.enc_q[:, i]) for i in range(4)], axis=-1)
    after = np.clip(np.searchsorted(s.enc_t, t, side="left"), 1, len(s.enc_t) - 1)
    exact = s.enc_t[np.clip(after, 0, len(s.enc_t) - 1)] == t
    bracket = s.enc_t[after] - s.enc_t[after - 1]
    gap = np.any((bracket > max_gap_ns) & ~exact, axis=1)
    # the frame's own sync flags still tell whether its clocks were fitted
    return History(ok, q, t, s.frame_flags.astype(np.uint32), gap, float(spacing_ns))
