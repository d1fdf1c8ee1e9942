"""A recorded session as estimation reads it: its description, its frame states, its colour frames.

The one place estimation reads recordings (through `tdcr.recording`, the reader the export uses,
so a recording cut short by a crash gives what it holds). Two passes: the small topics first
(/rig/frame_sync, calibration, /tf, /sim/truth), then the colour images one at a time in file
order, which the capture writer keeps in time order.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from tdcr import messages as M
from tdcr.recording import Recording, RecordingError, iter_messages

from .errors import EstimateError


@dataclass
class FrameState:
    t_ns: int
    frame_number: int
    q: np.ndarray                 # [4] m
    flags: int                    # SYNC_FLAGS


@dataclass
class RecordedSession:
    path: Path
    meta: dict[str, str]
    attachments: dict[str, bytes]
    frames: list[FrameState]                       # /rig/frame_sync in time order
    camera: Any = None                             # training.export_crop.CameraModel or None
    truth: dict[int, np.ndarray] = field(default_factory=dict)   # t -> true backbone at the markers [K0, 3]
    truncated: bool = False

    @property
    def calibration_id(self) -> str:
        return self.meta.get("calibration_id", "none")

    @property
    def rig_id(self) -> str:
        return self.meta.get("rig_id", "none")

    @property
    def robot_json(self) -> bytes | None:
        return self.attachments.get("robot.json")


def read_session(path: str | Path) -> RecordedSession:
    """Pass 1: everything but the images; EstimateError if it is not a usable rig recording."""
    from training.export_session import SessionError, session_camera, stamp_ns

    path = Path(path)
    if not path.is_file():
        raise EstimateError(f"{path}: no such recording")
    rec = Recording(path)
    frames: list[FrameState] = []
    truth: dict[int, np.ndarray] = {}
    cal = tf = None
    topics = (M.TOPIC_FRAME_SYNC, M.TOPIC_CAMERA_CALIBRATION, M.TOPIC_TF, M.TOPIC_SIM_TRUTH)
    try:
        for m in iter_messages(rec, topics):
            p = m.proto
            if m.topic == M.TOPIC_FRAME_SYNC:
                if len(p.q) != 4:
                    raise EstimateError(f"{path}: /rig/frame_sync at log time {m.log_time} has q of length "
                                        f"{len(p.q)}, expected 4")
                frames.append(FrameState(stamp_ns(p, m.log_time), int(p.frame_number), np.array(p.q, float),
                                         int(p.flags)))
            elif m.topic == M.TOPIC_SIM_TRUTH:
                truth[stamp_ns(p, m.log_time)] = np.array(p.backbone_at_markers_base, float).reshape(-1, 3)
            elif m.topic == M.TOPIC_CAMERA_CALIBRATION and cal is None:
                cal = p
            elif m.topic == M.TOPIC_TF and tf is None:
                if {p.parent_frame_id, p.child_frame_id} == {M.FRAME_CAMERA, M.FRAME_BASE}:
                    tf = p
    except RecordingError as exc:
        raise EstimateError(str(exc)) from exc
    if not frames:
        raise EstimateError(f"{path}: no /rig/frame_sync messages (is this a rig recording?)")
    if rec.counts.get(M.TOPIC_COLOR, 0) == 0:
        raise EstimateError(f"{path}: no /camera/color images")
    frames.sort(key=lambda f: f.t_ns)
    if any(b.t_ns <= a.t_ns for a, b in zip(frames, frames[1:])):
        raise EstimateError(f"{path}: /rig/frame_sync timestamps are not strictly increasing")
    try:
        camera = session_camera(rec.attachments, cal, tf, path)
    except SessionError as exc:
        raise EstimateError(str(exc)) from exc
    return RecordedSession(path, dict(rec.session), dict(rec.attachments), frames, camera, truth,
                           bool(rec.truncated))


def iter_colour(path: Path) -> Iterator[tuple[int, np.ndarray]]:
    """Pass 2: (frame time, RGB HxWx3 uint8) of every colour image, decoded as the export does."""
    from training.export import ExportError, decode_image
    from training.export_session import stamp_ns

    rec = Recording(Path(path))
    try:
        for m in iter_messages(rec, (M.TOPIC_COLOR,)):
            t = stamp_ns(m.proto, m.log_time)
            try:
                yield t, decode_image(m.proto, f"{path}: /camera/color at {t} ns")
            except ExportError as exc:
                raise EstimateError(str(exc)) from exc
    except RecordingError as exc:
        raise EstimateError(str(exc)) from exc
