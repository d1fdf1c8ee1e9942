"""The tendon history of a frame, built causally frame by frame exactly as the dataset defines it.

The dataset's `frame` spacing (training.export_session.frame_history and its QC) makes the window
of frame i from the `/rig/frame_sync` q of frames i-T+1 .. i, and leaves a frame out when its
window is short, crosses a dropped frame (a frame-number jump or FRAME_DROP_BEFORE on any row
but the first) or holds a frame with an excluded sync flag. Pushing the frames one by one into
`FrameHistory` gives the same windows and the same verdicts without looking ahead: a gap restarts
the window at the frame after it, so estimates resume T frames later.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from tdcr import messages as M


@dataclass(frozen=True)
class HistoryPolicy:
    """What the model's dataset asked of a window (from its manifest's `options`)."""

    length: int                       # T
    sync_mask: int = 0                # SYNC_FLAGS that disqualify a window
    exclude_gaps: bool = True         # windows across a dropped frame are not estimated

    @classmethod
    def from_manifest(cls, manifest: dict, where: str) -> "HistoryPolicy":
        opts = manifest.get("options") or {}
        spacing = str(opts.get("spacing", "frame"))
        if spacing != "frame":
            raise ValueError(f"{where}: the model's dataset uses tendon history spacing {spacing!r}; "
                             f"estimation supports the default 'frame' spacing (/rig/frame_sync states)")
        T = int(opts.get("history") or manifest.get("dims", {}).get("T", 0))
        if T < 1:
            raise ValueError(f"{where}: manifest field 'options.history' must be >= 1, got {T}")
        qc = opts.get("qc") or {}
        mask = 0
        for name in qc.get("exclude_sync_flags", ("EXTRAPOLATED", "NO_ENCODER", "CLOCK_UNFIT")):
            if name not in M.SYNC_FLAGS:
                raise ValueError(f"{where}: manifest field 'options.qc.exclude_sync_flags' names "
                                 f"unknown flag {name!r}")
            mask |= M.SYNC_FLAGS[name]
        return cls(T, mask, bool(qc.get("exclude_history_gaps", True)))


class FrameHistory:
    """The last T frame states; `push` says whether the window restarted and why."""

    def __init__(self, policy: HistoryPolicy) -> None:
        self.policy = policy
        self._rows: deque[tuple[int, int, np.ndarray, int]] = deque(maxlen=policy.length)
        self._last_number: int | None = None

    def clear(self) -> None:
        self._rows.clear()
        self._last_number = None

    def push(self, t_ns: int, frame_number: int, q, flags: int) -> str | None:
        """Add one frame; returns the reason the window was restarted at it, or None."""
        q = np.asarray(q, np.float64)
        if q.shape != (4,):
            raise ValueError(f"frame {frame_number} at {t_ns} ns: q has shape {q.shape}, expected (4,)")
        reason = None
        prev = self._last_number
        self._last_number = int(frame_number)
        if self._rows and self.policy.exclude_gaps:
            if (prev or frame_number) and frame_number != prev + 1:
                reason = f"frame number {prev} -> {frame_number}"
            elif flags & M.SYNC_FLAGS["FRAME_DROP_BEFORE"]:
                reason = "frames dropped before it"
            if reason:
                self._rows.clear()
        if flags & self.policy.sync_mask:
            self._rows.clear()
            return "sync flags " + ",".join(M.flag_names(int(flags) & self.policy.sync_mask, M.SYNC_FLAGS))
        self._rows.append((int(t_ns), int(frame_number), q, int(flags)))
        return reason

    @property
    def full(self) -> bool:
        return len(self._rows) == self.policy.length

    def window(self) -> tuple[np.ndarray, np.ndarray, int] | None:
        """(q float32 [T, 4] oldest first, times int64 [T], OR of sync flags), or None when short."""
        if not self.full:
            return None
        q = np.stack([r[2] for r in self._rows]).astype(np.float32)
        t = np.array([r[0] for r in self._rows], np.int64)
        flags = 0
        for r in self._rows:
            flags |= r[3]
        return q, t, flags
