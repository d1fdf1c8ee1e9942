"""Per-marker quality flags and confidence (tdcr.messages.LABEL_FLAGS).

Flags say why a label should not be trusted; they never remove a frame. `valid` only says that a
3D point exists (detected, depth usable); consumers choose their own policy from the flags.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tdcr.messages import LABEL_FLAGS, flag_names

MISSING = LABEL_FLAGS["MISSING"]
OCCLUDED = LABEL_FLAGS["OCCLUDED"]
DEPTH_INVALID = LABEL_FLAGS["DEPTH_INVALID"]
JUMP = LABEL_FLAGS["JUMP"]
IDENTITY_UNCERTAIN = LABEL_FLAGS["IDENTITY_UNCERTAIN"]
OUT_OF_WORKSPACE = LABEL_FLAGS["OUT_OF_WORKSPACE"]


@dataclass(frozen=True)
class QCParams:
    # true-silhouette share of the outline below this: OCCLUDED. The outline share runs well
    # under the visible share (tendons and disk edges cut the outline more than the disc), so
    # 0.45 flagged markers that were 60-90 % visible and measured as well as unoccluded ones; below
    # 0.3 the centre error does rise (demo cycles sessions: RMS 0.58 mm vs 0.33 mm above)
    occluded_coverage: float = 0.30
    min_valid_coverage: float = 0.2   # below this the centre is not located: not valid
    max_speed_m_s: float = 0.5        # faster marker motion between frames is a JUMP
    jump_floor_m: float = 0.003       # plus this much for noise
    jump_window_s: float = 0.2        # compare with the last valid point at most this old
    workspace_tol_m: float = 0.004    # slack on the chord/arc-length bounds
    base_below_m: float = 0.010       # how far below the base plane a marker may be


def workspace_flags(points_base: np.ndarray, valid: np.ndarray, marker_s: np.ndarray,
                    p: QCParams) -> np.ndarray:
    """OUT_OF_WORKSPACE where a point is farther from the base than its arc length allows, below
    the base, or farther from its neighbour than the arc between them."""
    K = len(marker_s)
    f = np.zeros(K, dtype=np.uint32)
    tol = p.workspace_tol_m
    for k in range(K):
        if not valid[k]:
            continue
        q = points_base[k]
        if np.linalg.norm(q) > marker_s[k] + tol or q[2] < -p.base_below_m:
            f[k] |= OUT_OF_WORKSPACE
    for k in range(1, K):
        if valid[k] and valid[k - 1]:
            if np.linalg.norm(points_base[k] - points_base[k - 1]) > marker_s[k] - marker_s[k - 1] + tol:
                f[k] |= OUT_OF_WORKSPACE
                f[k - 1] |= OUT_OF_WORKSPACE
    return f


class JumpDetector:
    """Flags a marker whose point moved faster than the robot can between frames."""

    def __init__(self, n: int, p: QCParams) -> None:
        self.p = p
        self.last: list[tuple[int, np.ndarray] | None] = [None] * n

    def __call__(self, t_ns: int, points: np.ndarray, valid: np.ndarray) -> np.ndarray:
        f = np.zeros(len(self.last), dtype=np.uint32)
        for k, prev in enumerate(self.last):
            if not valid[k]:
                continue
            if prev is not None:
                dt = (t_ns - prev[0]) * 1e-9
                if 0 < dt <= self.p.jump_window_s:
                    if np.linalg.norm(points[k] - prev[1]) > self.p.max_speed_m_s * dt + self.p.jump_floor_m:
                        f[k] |= JUMP
            self.last[k] = (t_ns, points[k].copy())
        return f


def confidence(flags: np.ndarray, coverage: np.ndarray, depth_sigma_m: np.ndarray,
               fit_rms_px: np.ndarray) -> np.ndarray:
    """[0, 1]: outline support x depth precision x fit quality, cut down by each flag."""
    c = np.clip(coverage, 0, 1).astype(float)
    c *= np.exp(-np.nan_to_num(depth_sigma_m, nan=1.0) / 0.0005)
    c *= np.exp(-np.nan_to_num(fit_rms_px, nan=10.0) / 2.0)
    for bit, factor in ((OCCLUDED, 0.7), (JUMP, 0.3), (IDENTITY_UNCERTAIN, 0.3),
                        (OUT_OF_WORKSPACE, 0.2)):
        c = np.where(flags & bit, c * factor, c)
    c = np.where(flags & (MISSING | DEPTH_INVALID), 0.0, c)
    return np.clip(c, 0, 1).astype(np.float32)


def reasons(frame_flags: int) -> list[str]:
    return flag_names(int(frame_flags), LABEL_FLAGS)
