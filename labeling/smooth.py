"""Optional temporal smoothing of labelled points that never hides a real jump.

Each marker's track is cut into runs at every flagged or invalid frame and at time gaps; inside a
run a centred local-linear fit over a short window replaces each point, unless some point of the
window is farther than `keep_raw_m` from the fitted line: then the window holds a real change of
motion (a step, a fast reversal) and the raw value is kept, since that is data, not noise. Off by default: the raw labels are what the accuracy figures report.
"""

from __future__ import annotations

import numpy as np


def smooth_points(t_ns: np.ndarray, points: np.ndarray, ok: np.ndarray, half_window: int,
                  max_gap_s: float = 0.1, keep_raw_m: float = 0.001) -> np.ndarray:
    """t_ns [N], points [N, 3] of one marker, ok [N] (valid and unflagged) -> smoothed [N, 3]."""
    out = points.copy()
    if half_window <= 0 or len(t_ns) < 3:
        return out
    t = (np.asarray(t_ns, dtype=np.int64) - int(t_ns[0])) * 1e-9
    n = len(t)
    run_id = np.zeros(n, dtype=int)
    rid = 0
    for i in range(n):
        if not ok[i] or (i and (not ok[i - 1] or t[i] - t[i - 1] > max_gap_s)):
            rid += 1
        run_id[i] = rid
    for i in range(n):
        if not ok[i]:
            continue
        lo, hi = max(0, i - half_window), min(n, i + half_window + 1)
        sel = np.arange(lo, hi)
        sel = sel[(run_id[sel] == run_id[i]) & ok[sel]]
        if sel.size < 3:
            continue
        tt = t[sel] - t[i]
        A = np.stack([np.ones_like(tt), tt], axis=1)
        coef, *_ = np.linalg.lstsq(A, points[sel], rcond=None)
        resid = np.linalg.norm(points[sel] - A @ coef, axis=1)
        if resid.max() <= keep_raw_m:      # the window moves smoothly: smooth; else keep raw
            out[i] = coef[0]
    return out
