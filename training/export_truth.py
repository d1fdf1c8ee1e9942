"""The simulator's truth in an exported dataset: what evaluation measures shapes against.

Sessions recorded on the simulated rig carry `/sim/truth` (tdcr.SimTruth) for every frame, keyed
by the frame's mid-exposure time like the labels. For such datasets `tdcr export` writes, per
split, beside the training arrays (names and shapes in `dataset_format.TRUTH_ARRAYS`):

- `truth_backbone_at_markers` [N, K, 3]: the true backbone points at the target markers' arc
  lengths (what a perfect label would be);
- `truth_markers` [N, K, 3]: the true marker surface points facing the camera;
- `truth_backbone` [N, M, 3] and `truth_backbone_s` [N, M]: the dense true backbone and its arc
  lengths.

All float32, metres, robot_base. A sample whose frame has no truth message gets NaN rows (counted
in the manifest's `truth` entry). Real-rig datasets have none of these arrays; nothing trains on
them. The robot description the shape fit needs (length, marker arc lengths) goes into the
manifest's `robot` entry from each recording's `robot.json` attachment.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tdcr import messages as M
from tdcr.recording import Recording, RecordingError, iter_messages

from .dataset_format import TRUTH_ARRAYS

log = logging.getLogger(__name__)


class TruthError(ValueError):
    """A /sim/truth stream that cannot be used; the message names the file and field."""


@dataclass
class SessionTruth:
    """The /sim/truth messages of one recording, sorted by frame time."""

    t: np.ndarray                  # int64 [F]
    frame_number: np.ndarray       # int64 [F]
    at_markers: np.ndarray         # float64 [F, K, 3]
    markers: np.ndarray            # float64 [F, K, 3] (NaN when the truth has no surface points)
    backbone: np.ndarray           # float64 [F, M, 3]
    backbone_s: np.ndarray         # float64 [F, M]


def read_truth(raw: str | Path) -> SessionTruth | None:
    """The session's /sim/truth, or None for a recording without it (a real rig)."""
    raw = Path(raw)
    rows = []
    try:
        for m in iter_messages(Recording(raw), (M.TOPIC_SIM_TRUTH,)):
            p = m.proto
            t = int(p.timestamp) or int(m.log_time)
            at = np.asarray(p.backbone_at_markers_base, np.float64)
            bb = np.asarray(p.backbone_base, np.float64)
            s = np.asarray(p.backbone_s, np.float64)
            mk = np.asarray(p.markers_base, np.float64)
            if at.size == 0 or at.size % 3 or bb.size % 3 or bb.size // 3 != s.size or s.size < 2:
                raise TruthError(f"{raw}: /sim/truth at {t} ns has backbone_at_markers_base of "
                                 f"{at.size}, backbone_base of {bb.size} and backbone_s of {s.size} "
                                 f"values (expected 3K, 3M and M with M >= 2)")
            if mk.size not in (0, at.size):
                raise TruthError(f"{raw}: /sim/truth at {t} ns has {mk.size} markers_base values for "
                                 f"{at.size // 3} markers")
            rows.append((t, int(p.frame_number), at.reshape(-1, 3), mk.reshape(-1, 3) if mk.size else None,
                         bb.reshape(-1, 3), s))
    except RecordingError as exc:
        raise TruthError(str(exc)) from exc
    if not rows:
        return None
    shapes = {(r[2].shape[0], r[4].shape[0]) for r in rows}
    if len(shapes) != 1:
        raise TruthError(f"{raw}: /sim/truth marker or backbone point counts differ between frames: "
                         f"{sorted(shapes)}")
    rows.sort(key=lambda r: r[0])
    K, Mn = shapes.pop()
    return SessionTruth(
        t=np.array([r[0] for r in rows], np.int64),
        frame_number=np.array([r[1] for r in rows], np.int64),
        at_markers=np.stack([r[2] for r in rows]),
        markers=np.stack([r[3] if r[3] is not None else np.full((K, 3), np.nan) for r in rows]),
        backbone=np.stack([r[4] for r in rows]),
        backbone_s=np.stack([r[5] for r in rows]),
    )


def dense_points(truths: list[SessionTruth | None]) -> int | None:
    """M, the dense backbone's point count shared by all sessions with truth (None: no truth or mixed)."""
    ms = {tr.backbone.shape[1] for tr in truths if tr is not None}
    if len(ms) > 1:
        log.warning("sessions' /sim/truth backbones have different point counts %s; truth not exported",
                    sorted(ms))
        return None
    return ms.pop() if ms else None


def split_truth(truths: list[SessionTruth | None], session: np.ndarray, frame_time_ns: np.ndarray,
                frame_number: np.ndarray, mk: np.ndarray, m_points: int) -> tuple[dict[str, np.ndarray], int]:
    """The truth arrays of one split's samples (rows by session and frame time), and how many have truth."""
    n, K = len(session), len(mk)
    out = {name: np.full((n,) + tuple(int(d) if d.isdigit() else {"K": K, "M": m_points}[d] for d in shape),
                         np.nan, np.float32) for name, (_, shape) in TRUTH_ARRAYS.items()}
    found = 0
    for si in np.unique(session):
        tr = truths[int(si)]
        if tr is None:
            continue
        rows = np.flatnonzero(session == si)
        t = np.asarray(frame_time_ns)[rows]
        pos = np.clip(np.searchsorted(tr.t, t), 0, len(tr.t) - 1)
        hit = tr.t[pos] == t
        fn, tfn = np.asarray(frame_number)[rows], tr.frame_number[pos]
        bad = hit & (fn != 0) & (tfn != 0) & (fn != tfn)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise TruthError(f"/sim/truth frame_number {int(tfn[k])} differs from the sample's "
                             f"frame_number {int(fn[k])} at {int(t[k])} ns (session {int(si)})")
        if tr.at_markers.shape[1] <= int(mk.max()):
            raise TruthError(f"/sim/truth of session {int(si)} has {tr.at_markers.shape[1]} markers, the "
                             f"dataset's markers go to {int(mk.max()) + 1}")
        r, p = rows[hit], pos[hit]
        out["truth_backbone_at_markers"][r] = tr.at_markers[p][:, mk]
        out["truth_markers"][r] = tr.markers[p][:, mk]
        out["truth_backbone"][r] = tr.backbone[p]
        out["truth_backbone_s"][r] = tr.backbone_s[p]
        found += int(hit.sum())
    return out, found


def robot_entry(robots: list[dict], markers: tuple[int, ...], where: list[str]) -> dict | None:
    """The manifest's `robot`: length and marker arc lengths shared by the sessions' robot.json.

    None when no session describes its robot; sessions that disagree are named in the warning
    and the entry is left out (a fit would not know which robot a sample is).
    """
    keep = [(r, w) for r, w in zip(robots, where) if r]
    if not keep:
        return None
    def key(r: dict) -> tuple:
        s = r.get("marker_s")
        return (r.get("length"), tuple(float(v) for v in s) if isinstance(s, (list, tuple)) else None)
    keys = {key(r) for r, _ in keep}
    if len(keys) > 1:
        log.warning("sessions describe different robots (length, marker_s): %s; no 'robot' in the manifest",
                    "; ".join(f"{w}: {key(r)}" for r, w in keep))
        return None
    length, marker_s = keys.pop()
    if not isinstance(length, (int, float)) or not length > 0:
        return None
    entry: dict = {"length": float(length), "source": "robot.json"}
    if marker_s is not None:
        entry["marker_s"] = list(marker_s)
        if max(markers) <= len(marker_s):
            entry["target_marker_s"] = [marker_s[m - 1] for m in markers]
    return entry
