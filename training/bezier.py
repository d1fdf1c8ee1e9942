"""The continuous shape of the paper (section II-C): a 4th-order Bezier curve through predicted points.

B(t) = sum_i C(4, i) (1 - t)^(4 - i) t^i p_i, t in [0, 1]. The base control point p_0 is fixed at
the robot base (the robot_base origin, which does not move); the other four control points are
the linear least-squares fit to the predicted points, each at the curve parameter t_k = s_k / L
(the point's known arc length along the backbone over the robot length), optionally refined by
re-parameterising each point to its closest curve point and refitting.

The paper fixes only p_0, so that is the default. With three predicted points (the paper's
markers 3-5) four free control points are under-determined (9 equations, 12 unknowns); a tiny
penalty on the control polygon's second differences picks, among the curves through the points,
the one whose control polygon bends least, and is negligible when the points determine the curve.
`base_tangent` (optional) also pins p_1 on the line from p_0 along the given direction (the
backbone leaves the base disk along robot_base z), a physical constraint the paper does not use.

Everything is batched over frames: points [N, K, 3], parameters [K] or [N, K], controls [N, 5, 3].
"""

from __future__ import annotations

from math import comb

import numpy as np

DEGREE = 4
SMOOTHING = 1e-9          # weight of the control polygon's second differences (relative to the data)


def bernstein(t: np.ndarray, degree: int = DEGREE) -> np.ndarray:
    """Bernstein basis [..., degree + 1] at parameters t [...]."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    i = np.arange(degree + 1)
    c = np.array([comb(degree, k) for k in i], dtype=np.float64)
    return c * (1.0 - t) ** (degree - i) * t ** i


def evaluate(control: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Curve points [N, M, 3] of controls [N, 5, 3] at t [M] or [N, M]."""
    control = np.asarray(control, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if t.ndim == 1:
        t = np.broadcast_to(t, (control.shape[0], t.shape[0]))
    return np.einsum("nmi,nic->nmc", bernstein(t, control.shape[1] - 1), control)


def derivative(control: np.ndarray, t: np.ndarray) -> np.ndarray:
    """dB/dt [N, M, 3] at t [M] or [N, M]."""
    control = np.asarray(control, dtype=np.float64)
    n = control.shape[1] - 1
    return evaluate(n * np.diff(control, axis=1), t)


def sample(control: np.ndarray, m: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """(t [m], points [N, m, 3]): the curve at m evenly spaced parameters from base to tip."""
    t = np.linspace(0.0, 1.0, int(m))
    return t, evaluate(control, t)


def parameters(arc_lengths: np.ndarray, length: float) -> np.ndarray:
    """The curve parameter of a point at arc length s: s / L, in [0, 1]."""
    if not length > 0:
        raise ValueError(f"robot length must be > 0 m, got {length!r}")
    t = np.asarray(arc_lengths, dtype=np.float64) / float(length)
    if np.any(t < -1e-9) or np.any(t > 1 + 1e-9):
        raise ValueError(f"arc lengths {np.asarray(arc_lengths).tolist()} lie outside [0, {length}] m")
    return np.clip(t, 0.0, 1.0)


def _solve(points: np.ndarray, t: np.ndarray, p0: np.ndarray, tangent: np.ndarray | None,
           smoothing: float) -> np.ndarray:
    """The least-squares controls of every frame for fixed parameters t [N, K].

    The controls, flattened [15], are c0 + G x with x the free unknowns: p1..p4 (12), or with a
    base tangent d, (a, p2, p3, p4) where p1 = p0 + a d (10). Data rows: B(t_k) = P_k; smoothing
    rows: w (p_i - 2 p_{i+1} + p_{i+2}) = 0. Solved per frame from the normal equations.
    """
    N, K, _ = points.shape
    I3 = np.eye(3)
    A = np.einsum("nki,cd->nkcid", bernstein(t), I3).reshape(N, 3 * K, 15)    # (B(t) (x) I3)
    D = np.zeros((3, 5))
    for i in range(3):
        D[i, i:i + 3] = (1.0, -2.0, 1.0)
    Dk = np.kron(D, I3)                                                         # [9, 15]
    c0 = np.zeros((N, 15))
    c0[:, :3] = p0
    if tangent is None:
        G = np.broadcast_to(np.eye(15)[:, 3:], (N, 15, 12))
    else:
        c0[:, 3:6] = p0
        G = np.zeros((N, 15, 10))
        G[:, 3:6, 0] = tangent
        G[:, 6:, 1:] = np.eye(9)
    w = np.sqrt(smoothing)
    M = np.concatenate([A @ G, w * (Dk @ G)], axis=1)                           # [N, 3K + 9, n_x]
    b = np.concatenate([points.reshape(N, 3 * K) - np.einsum("nij,nj->ni", A, c0),
                        -w * c0 @ Dk.T], axis=1)
    MtM = np.einsum("nri,nrj->nij", M, M)
    Mtb = np.einsum("nri,nr->ni", M, b)
    x = np.linalg.solve(MtM, Mtb[..., None])[..., 0] if N else np.zeros((0, G.shape[-1]))
    return (c0 + np.einsum("nij,nj->ni", G, x)).reshape(N, 5, 3)


def closest_parameters(control: np.ndarray, points: np.ndarray, t0: np.ndarray, steps: int = 8) -> np.ndarray:
    """Per point, the parameter of its closest curve point, by Newton steps from t0 [N, K]."""
    t = np.array(t0, dtype=np.float64)
    c1 = 4 * np.diff(control, axis=1)
    c2 = 3 * np.diff(c1, axis=1)
    for _ in range(steps):
        r = evaluate(control, t) - points
        d1 = evaluate(c1, t)
        d2 = evaluate(c2, t)
        g = np.einsum("nkc,nkc->nk", r, d1)
        h = np.einsum("nkc,nkc->nk", d1, d1) + np.einsum("nkc,nkc->nk", r, d2)
        step = np.where(h > 1e-12, g / np.where(h > 1e-12, h, 1.0), 0.0)
        t = np.clip(t - step, 0.0, 1.0)
    return t


def fit(points: np.ndarray, t: np.ndarray, base: np.ndarray | None = None, *, iterations: int = 0,
        base_tangent: np.ndarray | None = None, smoothing: float = SMOOTHING) -> np.ndarray:
    """Controls [N, 5, 3] of the curves through predicted points [N, K, 3].

    t: parameters [K] or [N, K] (`parameters(marker arc lengths, robot length)`); base: the fixed
    p_0 [3] or [N, 3] (default: the robot_base origin); iterations: closest-point
    re-parameterisations after the first fit; base_tangent: optional direction [3] pinning p_1.
    The smoothing weight is relative to the points' scale (the robot length in metres is ~0.1),
    so it is applied to the squared residuals as given.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be [N, K, 3], got {points.shape}")
    N, K, _ = points.shape
    t = np.asarray(t, dtype=np.float64)
    t = np.broadcast_to(t, (N, K)).copy() if t.ndim == 1 else t.astype(np.float64)
    if t.shape != (N, K):
        raise ValueError(f"parameters {t.shape} do not match points {points.shape}")
    p0 = np.zeros((N, 3)) if base is None else np.broadcast_to(np.asarray(base, np.float64), (N, 3))
    tangent = None
    if base_tangent is not None:
        d = np.asarray(base_tangent, np.float64)
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        tangent = np.broadcast_to(d, (N, 3))
    control = _solve(points, t, p0, tangent, smoothing)
    for _ in range(int(iterations)):
        t = closest_parameters(control, points, t)
        control = _solve(points, t, p0, tangent, smoothing)
    return control


# -- errors of a fitted shape against the true backbone ----------------------------------------

def backbone_errors(control: np.ndarray, truth_s: np.ndarray, truth_points: np.ndarray,
                    length: float) -> np.ndarray:
    """Distance [N, M] between the curve at each true backbone point's parameter s / L and that point.

    truth_s: arc lengths [M] or [N, M] of the dense true backbone truth_points [N, M, 3] (m).
    """
    truth_points = np.asarray(truth_points, dtype=np.float64)
    t = np.clip(np.asarray(truth_s, np.float64) / float(length), 0.0, 1.0)
    curve = evaluate(control, t)
    return np.linalg.norm(curve - truth_points, axis=-1)


def error_summary(errors: np.ndarray) -> dict:
    """mean, max and tip (last backbone point) error over frames, m, from backbone_errors' [N, M]."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return {"mean": None, "max": None, "tip_mean": None, "tip_max": None, "frames": 0}
    return {"mean": float(e.mean()), "max": float(e.max()), "tip_mean": float(e[:, -1].mean()),
            "tip_max": float(e[:, -1].max()), "frames": int(e.shape[0])}


def error_profile(errors: np.ndarray, percentile: float = 95.0) -> dict[str, np.ndarray]:
    """Error along the backbone: mean and a percentile over frames at every backbone point [M]."""
    e = np.asarray(errors, dtype=np.float64)
    return {"mean": e.mean(axis=0), f"p{percentile:g}": np.percentile(e, percentile, axis=0)}
