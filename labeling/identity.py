"""Which blob is which marker: ordered from the base, kept across frames, never swapped silently.

Two independent cues decide. Geometry: a marker at arc length s_k lies at a chord distance
|p| <= s_k from the base origin, and not much less for any reachable bend, so the 3D distance to
the base orders the markers from the base on every frame by itself (the base marker, fixed in the
image, comes first). Tracking: constant-velocity predictions of each marker's pixel position,
matched by Hungarian assignment (scipy's linear_sum_assignment). The assignment solves both cues
together; a marker is flagged IDENTITY_UNCERTAIN when an alternative assignment is nearly as good,
or when tracking alone and geometry alone disagree about it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

_BIG = 1e6


@dataclass(frozen=True)
class IdentityParams:
    sigma_px: float = 4.0           # tracking residual scale
    gate_px: float = 40.0           # farther than this from the prediction: not this marker
    # |p_k| >= ratio * s_k - tol for any reachable shape: 0.85 is a bend of ~110 deg at the
    # marker (constant curvature), about twice what the paper's +-60 deg protocol reaches; with
    # the tolerance it keeps adjacent markers' distance ranges apart (20 mm arc spacing)
    chord_min_ratio: float = 0.85
    chord_tol_m: float = 0.0025     # depth noise, marker-radius and calibration slack
    chord_veto_m: float = 0.002     # beyond the range by more than this: cannot be this marker
    sigma_hinge_m: float = 0.001    # cost scale of a violation inside the veto band
    chord_nominal_ratio: float = 0.97  # geometry-only expectation |p_k| ~ ratio * s_k
    sigma_chord_m: float = 0.004
    margin: float = 4.0             # cost margin below which an alternative assignment is "close"
    track_timeout_s: float = 0.15   # predictions older than this are not used


@dataclass
class _Track:
    t_ns: int
    uv: np.ndarray
    vel: np.ndarray = field(default_factory=lambda: np.zeros(2))


class IdentityTracker:
    """Stateful over one session's frames, in time order."""

    def __init__(self, marker_s, params: IdentityParams | None = None,
                 base_marker_uv: np.ndarray | None = None, base_gate_px: float = 0.0) -> None:
        self.s = np.asarray(marker_s, dtype=float)
        self.p = params or IdentityParams()
        self.tracks: list[_Track | None] = [None] * len(self.s)
        self.base_uv = None if base_marker_uv is None else np.asarray(base_marker_uv, float)
        self.base_gate_px = base_gate_px

    def _geom_cost(self, dist: np.ndarray) -> np.ndarray:
        """J x K: hinge on the reachable chord range (NaN distance: no information)."""
        lo = self.p.chord_min_ratio * self.s - self.p.chord_tol_m
        hi = self.s + self.p.chord_tol_m
        d = dist[:, None]
        viol = np.maximum(lo - d, 0) + np.maximum(d - hi, 0)
        # a veto, not a soft preference: a soft hinge let a confident track or a missing-marker
        # penalty pull a detection onto its neighbour's identity (a silent swap, 20 mm off)
        c = np.where(viol > self.p.chord_veto_m, _BIG, (viol / self.p.sigma_hinge_m) ** 2)
        return np.where(np.isnan(d), 0.0, c)

    def _nominal_cost(self, dist: np.ndarray) -> np.ndarray:
        d = dist[:, None]
        c = ((d - self.p.chord_nominal_ratio * self.s) / self.p.sigma_chord_m) ** 2
        return np.where(np.isnan(d), 0.0, c)

    def _predict(self, t_ns: int) -> list[np.ndarray | None]:
        out: list[np.ndarray | None] = []
        for tr in self.tracks:
            if tr is None or (t_ns - tr.t_ns) * 1e-9 > self.p.track_timeout_s:
                out.append(None)
            else:
                out.append(tr.uv + tr.vel * (t_ns - tr.t_ns) * 1e-9)
        return out

    def _track_cost(self, uv: np.ndarray, pred: list[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:
        J, K = uv.shape[0], len(self.s)
        c = np.zeros((J, K))
        known = np.zeros(K, dtype=bool)
        for k, pk in enumerate(pred):
            if pk is None:
                if k == 0 and self.base_uv is not None:
                    pk = self.base_uv
                else:
                    continue
            dd = np.linalg.norm(uv - pk, axis=1)
            if not np.any(dd <= self.p.gate_px):
                continue        # nothing near the prediction: let geometry re-acquire it
            known[k] = True
            c[:, k] = np.where(dd > self.p.gate_px, _BIG, (dd / self.p.sigma_px) ** 2)
        return c, known

    @staticmethod
    def _solve(cost: np.ndarray, unassigned: float) -> tuple[np.ndarray, float]:
        """Marker k -> detection index or -1, with a dummy 'missing' option per marker."""
        J, K = cost.shape
        full = np.full((J + K, K), _BIG)
        full[:J] = cost
        full[J + np.arange(K), np.arange(K)] = unassigned
        rows, cols = linear_sum_assignment(full.T)  # markers as rows
        assign = np.full(K, -1)
        total = 0.0
        for k, j in zip(rows, cols):
            total += full[j, k]
            if j < J:
                assign[k] = j
        return assign, total

    def _fill_from_neighbours(self, uv: np.ndarray, assign: np.ndarray) -> None:
        """Stage 2: leftover detections to leftover markers by their place in the image chain
        (between, or in line with, the neighbours assigned in stage 1)."""
        K = len(assign)
        free_k = [k for k in range(K) if assign[k] < 0]
        free_j = [j for j in range(uv.shape[0]) if j not in set(assign[assign >= 0].tolist())]
        if not free_k or not free_j:
            return
        pred, spacing = {}, {}
        for k in free_k:
            a = lambda i: assign[i] if 0 <= i < K else -1  # noqa: E731
            if a(k - 1) >= 0 and a(k + 1) >= 0:
                p0, p1 = uv[a(k - 1)], uv[a(k + 1)]
                pred[k], spacing[k] = 0.5 * (p0 + p1), 0.5 * np.linalg.norm(p1 - p0)
            elif a(k - 1) >= 0 and a(k - 2) >= 0:
                p0, p1 = uv[a(k - 2)], uv[a(k - 1)]
                pred[k], spacing[k] = 2 * p1 - p0, np.linalg.norm(p1 - p0)
            elif a(k + 1) >= 0 and a(k + 2) >= 0:
                p0, p1 = uv[a(k + 2)], uv[a(k + 1)]
                pred[k], spacing[k] = 2 * p1 - p0, np.linalg.norm(p1 - p0)
        ks = [k for k in free_k if k in pred]
        if not ks:
            return
        c = np.full((len(free_j), len(ks)), _BIG)
        for b, k in enumerate(ks):
            d = np.linalg.norm(uv[free_j] - pred[k], axis=1)
            c[:, b] = np.where(d < 0.4 * spacing[k], d, _BIG)
        rows, cols = linear_sum_assignment(c)
        for r, cc in zip(rows, cols):
            if c[r, cc] < _BIG:
                assign[ks[cc]] = free_j[r]

    def assign(self, t_ns: int, uv: np.ndarray, dist_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """uv: J x 2 pixels; dist_base: J distances |p| to the base origin (NaN: no depth).

        Returns (assign[K] detection index or -1, uncertain[K] bool)."""
        K = len(self.s)
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        J = uv.shape[0]
        uncertain = np.zeros(K, dtype=bool)
        if J == 0:
            return np.full(K, -1), uncertain
        pred = self._predict(t_ns)
        tcost, known = self._track_cost(uv, pred)
        geo = self._geom_cost(dist_base)
        nominal = self._nominal_cost(dist_base)
        # markers without a track lean on the nominal geometry to order themselves; a detection
        # with neither depth nor a track to match has no identity cue here (stage 2 below)
        no_cue = np.isnan(dist_base)[:, None] & ~known[None, :]
        cost = tcost + geo + np.where(known[None, :], 0.0, nominal) + np.where(no_cue, _BIG, 0.0)
        unassigned = (self.p.gate_px / self.p.sigma_px) ** 2
        assign, best = self._solve(cost, unassigned)
        # margin test: forbid each chosen pair in turn
        for k in range(K):
            j = assign[k]
            if j < 0:
                continue
            alt = cost.copy()
            alt[j, k] = _BIG
            a2, c2 = self._solve(alt, unassigned)
            if c2 - best < self.p.margin:
                changed = np.nonzero((a2 != assign) & ((a2 >= 0) | (assign >= 0)))[0]
                # an alternative that only drops the marker is "missing", not a swap
                if np.any(a2[changed] >= 0):
                    uncertain[changed] = True
        # independent cues must agree where both speak
        has_depth = ~np.isnan(dist_base)
        if known.any() and has_depth.any():
            geo_only, _ = self._solve(geo + nominal + np.where(has_depth[:, None], 0.0, _BIG / 10),
                                      unassigned)
            trk_only, _ = self._solve(tcost + np.where(known[None, :], 0.0, _BIG / 10), unassigned)
            for k in range(K):
                jt, jg = trk_only[k], geo_only[k]
                if known[k] and jt >= 0 and jg >= 0 and jt != jg:
                    uncertain[k] = True
        self._fill_from_neighbours(uv, assign)
        if self.base_uv is not None and assign[0] >= 0 and self.base_gate_px > 0:
            if np.linalg.norm(uv[assign[0]] - self.base_uv) > self.base_gate_px:
                uncertain[0] = True
        # update tracks with confident assignments only
        for k in range(K):
            j = assign[k]
            if j < 0 or uncertain[k]:
                continue
            tr = self.tracks[k]
            if tr is not None and 0 < t_ns - tr.t_ns <= self.p.track_timeout_s * 1e9:
                dt = (t_ns - tr.t_ns) * 1e-9
                vel = (uv[j] - tr.uv) / dt
                tr.vel = 0.5 * tr.vel + 0.5 * vel
                tr.uv, tr.t_ns = uv[j].copy(), t_ns
            else:
                self.tracks[k] = _Track(t_ns, uv[j].copy())
        return assign, uncertain
