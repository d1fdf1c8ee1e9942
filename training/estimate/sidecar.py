"""The estimate sidecar `<session>.estimate.mcap`: `/estimate/shape` (tdcr.ShapeEstimate) per frame.

Written like the labels sidecar: into a temporary file beside the target, renamed over it only
once finished (`tdcr.atomic`), so a sidecar is complete under its name or not there, and the raw
recording is never opened for writing. Messages are keyed by the frame's time (log_time =
timestamp = mid-exposure), like the labels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tdcr import messages as M
from tdcr.recording import WriterError, sidecar_path
from tdcr.recording.writer import SidecarWriter

from .errors import EstimateError

def estimate_path(recording: str | Path) -> Path:
    """`x.mcap` -> `x.estimate.mcap`."""
    return sidecar_path(recording, "estimate")


@dataclass
class Estimate:
    """One frame's estimate, in SI units on the host clock."""

    t_ns: int                      # frame mid-exposure
    frame_number: int
    markers: list[int]
    points: np.ndarray             # [K, 3] robot_base
    control: np.ndarray            # [5, 3]
    curve: np.ndarray              # [M, 3]
    curve_s: np.ndarray            # [M]
    published_ns: int
    latency_ns: int
    skipped_before: int = 0
    sync_flags: int = 0

    def message(self, model: str) -> Any:
        return M.ShapeEstimate(
            timestamp=int(self.t_ns), frame_number=int(self.frame_number), model=model,
            points_base=np.asarray(self.points, np.float64).ravel().tolist(),
            bezier_control_base=np.asarray(self.control, np.float64).ravel().tolist(),
            curve_base=np.asarray(self.curve, np.float64).ravel().tolist(),
            latency_ns=int(self.latency_ns), markers=[int(m) for m in self.markers],
            curve_s=np.asarray(self.curve_s, np.float64).tolist(), published_ns=int(self.published_ns),
            skipped_before=int(self.skipped_before), sync_flags=int(self.sync_flags))


def from_message(pb: Any) -> Estimate:
    """The inverse of `Estimate.message` (for readers: the viewer, tests, benchmarks)."""
    K = len(pb.markers) or len(pb.points_base) // 3
    return Estimate(int(pb.timestamp), int(pb.frame_number), [int(m) for m in pb.markers],
                    np.array(pb.points_base, float).reshape(K, 3),
                    np.array(pb.bezier_control_base, float).reshape(-1, 3),
                    np.array(pb.curve_base, float).reshape(-1, 3), np.array(pb.curve_s, float),
                    int(pb.published_ns), int(pb.latency_ns), int(pb.skipped_before), int(pb.sync_flags))


class EstimateWriter:
    """Writes the sidecar into a temporary file in `folder`; `close(path)` publishes it there."""

    def __init__(self, folder: str | Path, name: str = "estimate") -> None:
        self.folder = Path(folder)
        try:
            self._w = SidecarWriter(self.folder / name)
        except WriterError as exc:
            raise EstimateError(f"{self.folder}: cannot create the estimate sidecar: {exc}") from None
        self.tmp = self._w.tmp
        self.frames = 0
        self.last_t: int | None = None

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        self._w.metadata(name, data)

    def write(self, est: Estimate, model: str) -> None:
        t = int(est.t_ns)
        if self.last_t is not None and t <= self.last_t:
            raise EstimateError(f"estimate at {t} ns is not after the previous one ({self.last_t} ns)")
        self.last_t = t
        self._w.write_message(M.TOPIC_ESTIMATE, est.message(model), t)
        self.frames += 1

    def close(self, path: str | Path) -> Path:
        return self._w.close(path)

    def abort(self) -> None:
        self._w.abort()
