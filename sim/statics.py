"""Quasi-static Cosserat-rod (Kirchhoff) statics of a single-section TDCR with straight routing.

Model (derivation and defaults in docs/sim-physics.md). The rod is inextensible and unshearable
(NiTi rod, slenderness ~ 100); p' = R e3, R' = R [u]x. Cutting the robot at arc length s, the free
body distal of the cut is the rod, the disks AND the tendon pieces; its external loads (gravity on
rod and disks, the wire force) give a total force N(s) and moment M(s) about p(s) that obey

    N(s) = sum of external forces distal of s   (known in closed form: all loads have fixed
                                                  world directions)
    M'(s) = -p'(s) x N(s),   M(L) = 0,

and the rod carries what the tendons do not (Rucker & Webster 2011, straight routing):

    R K u = M - sum_i tau_i (R r_i) x t_i,   t_i = R (e3 + u x r_i) / |e3 + u x r_i|,

K = diag(EI, EI, GJ). Tendon i's path length is l_i = int |e3 + u x r_i| ds; its stretch is
e_i = q_i - (L - l_i) and its tension tau_i = k_t max(0, e_i) (tendons cannot push).

Numerics: the unknowns are the base moment M(0) (3) and, for displacement input, the four
tensions. One shooting pass integrates N segments with an explicit-midpoint Lie-group step
(rotation by the exponential map, so a constant-curvature arc is integrated exactly), compiled
with numba. A semismooth Newton method (forward-difference Jacobian of the smooth parts, the
complementarity branch taken analytically) closes M(L) = 0 and min(tau/k, tau/k - e) = 0.
Warm-started from the previous solution it takes 1-3 iterations.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from sim.loads import Load, STANDARD_GRAVITY, as_load
from sim.robot import ConfigError, RobotConfig

log = logging.getLogger(__name__)

DEFAULT_SEGMENTS = 32


class SolveError(RuntimeError):
    """The statics did not converge (the shape returned would be wrong)."""


# ---------------------------------------------------------------------------------------------
# compiled kernels


@njit(cache=True)
def _strains(R, Mx, My, Mz, Nx, Ny, Nz, tau, r, cinv, n_fix):
    """Body curvature u and (for a shearable/extensible rod) strain v from the cut loads M, N.

    cinv = (1/EI, 1/EI, 1/GJ, 1/(k GA), 1/(k GA), 1/EA); zeros in the last three: Kirchhoff."""
    mx = R[0, 0] * Mx + R[1, 0] * My + R[2, 0] * Mz
    my = R[0, 1] * Mx + R[1, 1] * My + R[2, 1] * Mz
    mz = R[0, 2] * Mx + R[1, 2] * My + R[2, 2] * Mz
    nx = R[0, 0] * Nx + R[1, 0] * Ny + R[2, 0] * Nz
    ny = R[0, 1] * Nx + R[1, 1] * Ny + R[2, 1] * Nz
    nz = R[0, 2] * Nx + R[1, 2] * Ny + R[2, 2] * Nz
    # tangent approximation t_i = e3: tendon moment -tau r x e3 = tau (-ry, rx, 0), force tau e3
    sx = 0.0
    sy = 0.0
    st = 0.0
    for i in range(4):
        sx += tau[i] * -r[i, 1]
        sy += tau[i] * r[i, 0]
        st += tau[i]
    ux = cinv[0] * (mx + sx)
    uy = cinv[1] * (my + sy)
    uz = cinv[2] * mz
    vx = cinv[3] * nx
    vy = cinv[4] * ny
    vz = 1.0 + cinv[5] * (nz - st)
    # fixed point on the exact tendon directions t_i = (v + u x r_i) / |.| (contraction
    # ~ tau d^2 / EI, a few percent)
    for _ in range(n_fix):
        ax = 0.0
        ay = 0.0
        az = 0.0
        fx = 0.0
        fy = 0.0
        fz = 0.0
        for i in range(4):
            rx = r[i, 0]
            ry = r[i, 1]
            rz = r[i, 2]
            dx = vx + uy * rz - uz * ry
            dy = vy + uz * rx - ux * rz
            dz = vz + ux * ry - uy * rx
            inv = tau[i] / np.sqrt(dx * dx + dy * dy + dz * dz)
            ax += (ry * dz - rz * dy) * inv
            ay += (rz * dx - rx * dz) * inv
            az += (rx * dy - ry * dx) * inv
            fx += dx * inv
            fy += dy * inv
            fz += dz * inv
        ux = cinv[0] * (mx - ax)
        uy = cinv[1] * (my - ay)
        uz = cinv[2] * (mz - az)
        vx = cinv[3] * (nx - fx)
        vy = cinv[4] * (ny - fy)
        vz = 1.0 + cinv[5] * (nz - fz)
    return ux, uy, uz, vx, vy, vz


@njit(cache=True)
def _step(R, ux, uy, uz, vx, vy, vz, h, Rout):
    """Rout = R exp(h [u]x); returns the position increment R * int_0^h exp(s [u]x) v ds."""
    wx = ux * h
    wy = uy * h
    wz = uz * h
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < 1e-8:
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        c = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    else:
        t = np.sqrt(t2)
        st = np.sin(t)
        ct = np.cos(t)
        a = st / t
        b = (1.0 - ct) / t2
        c = (t - st) / (t2 * t)
    # E = I + a W + b W^2
    e00 = 1.0 - b * (wy * wy + wz * wz)
    e11 = 1.0 - b * (wx * wx + wz * wz)
    e22 = 1.0 - b * (wx * wx + wy * wy)
    e01 = -a * wz + b * wx * wy
    e10 = a * wz + b * wx * wy
    e02 = a * wy + b * wx * wz
    e20 = -a * wy + b * wx * wz
    e12 = -a * wx + b * wy * wz
    e21 = a * wx + b * wy * wz
    # local displacement d = h (v + b w x v + c w x (w x v))
    cx = wy * vz - wz * vy
    cy = wz * vx - wx * vz
    cz = wx * vy - wy * vx
    ccx = wy * cz - wz * cy
    ccy = wz * cx - wx * cz
    ccz = wx * cy - wy * cx
    dx = h * (vx + b * cx + c * ccx)
    dy = h * (vy + b * cy + c * ccy)
    dz = h * (vz + b * cz + c * ccz)
    for i in range(3):
        r0 = R[i, 0]
        r1 = R[i, 1]
        r2 = R[i, 2]
        Rout[i, 0] = r0 * e00 + r1 * e10 + r2 * e20
        Rout[i, 1] = r0 * e01 + r1 * e11 + r2 * e21
        Rout[i, 2] = r0 * e02 + r1 * e12 + r2 * e22
    px = R[0, 0] * dx + R[0, 1] * dy + R[0, 2] * dz
    py = R[1, 0] * dx + R[1, 1] * dy + R[1, 2] * dz
    pz = R[2, 0] * dx + R[2, 1] * dy + R[2, 2] * dz
    return px, py, pz


@njit(cache=True)
def _shoot(M0, tau, r, cinv, h, loads, n_fix, out, P, RR, store):
    """Integrate base -> tip. out[0:3] = M(L), out[3:7] = tendon path lengths.

    loads[k] = (integral of N(s) over segment k, over its first half, N just after the segment
    start, N at the midpoint). If store, node positions and frames go to P and RR."""
    n = loads.shape[0]
    R = np.eye(3)
    Rh = np.empty((3, 3))
    Rn = np.empty((3, 3))
    px = 0.0
    py = 0.0
    pz = 0.0
    Mx = M0[0]
    My = M0[1]
    Mz = M0[2]
    ell = np.zeros(4)
    if store:
        P[0, 0] = 0.0
        P[0, 1] = 0.0
        P[0, 2] = 0.0
        RR[0] = R
    inv_half = 2.0 / h
    inv_h = 1.0 / h
    for k in range(n):
        ux, uy, uz, vx, vy, vz = _strains(R, Mx, My, Mz, loads[k, 2, 0], loads[k, 2, 1],
                                          loads[k, 2, 2], tau, r, cinv, n_fix)
        dx, dy, dz = _step(R, ux, uy, uz, vx, vy, vz, 0.5 * h, Rh)
        # M at the midpoint: M' = -p' x N, p' ~ dp / (h/2), N averaged over the half segment
        nx = loads[k, 1, 0] * inv_half
        ny = loads[k, 1, 1] * inv_half
        nz = loads[k, 1, 2] * inv_half
        Mhx = Mx - (dy * nz - dz * ny)
        Mhy = My - (dz * nx - dx * nz)
        Mhz = Mz - (dx * ny - dy * nx)
        ux, uy, uz, vx, vy, vz = _strains(Rh, Mhx, Mhy, Mhz, loads[k, 3, 0], loads[k, 3, 1],
                                          loads[k, 3, 2], tau, r, cinv, n_fix)
        dx, dy, dz = _step(R, ux, uy, uz, vx, vy, vz, h, Rn)
        nx = loads[k, 0, 0] * inv_h
        ny = loads[k, 0, 1] * inv_h
        nz = loads[k, 0, 2] * inv_h
        Mx -= dy * nz - dz * ny
        My -= dz * nx - dx * nz
        Mz -= dx * ny - dy * nx
        px += dx
        py += dy
        pz += dz
        for i in range(4):
            rx = r[i, 0]
            ry = r[i, 1]
            rz = r[i, 2]
            ax = vx + uy * rz - uz * ry
            ay = vy + uz * rx - ux * rz
            az = vz + ux * ry - uy * rx
            ell[i] += h * np.sqrt(ax * ax + ay * ay + az * az)
        for i in range(3):
            for j in range(3):
                R[i, j] = Rn[i, j]
        if store:
            P[k + 1, 0] = px
            P[k + 1, 1] = py
            P[k + 1, 2] = pz
            RR[k + 1] = R
    out[0] = Mx
    out[1] = My
    out[2] = Mz
    for i in range(4):
        out[3 + i] = ell[i]


@njit(cache=True)
def _residual(x, mode, q, tau_in, r, cinv, h, loads, n_fix, s_m, s_t, k_t, length,
              d_ref, F, smooth, P, RR, store):
    """Scaled residual F and its smooth parts (scaled M(L), tendon stretch e / d_ref)."""
    M0 = np.empty(3)
    for i in range(3):
        M0[i] = x[i] * s_m
    tau = np.empty(4)
    if mode == 0:
        for i in range(4):
            tau[i] = tau_in[i]
    else:
        for i in range(4):
            tau[i] = x[3 + i] * s_t
    out = np.empty(7)
    _shoot(M0, tau, r, cinv, h, loads, n_fix, out, P, RR, store)
    for i in range(3):
        smooth[i] = out[i] / s_m
        F[i] = smooth[i]
    if mode == 1:
        for i in range(4):
            e = (q[i] - (length - out[3 + i])) / d_ref
            smooth[3 + i] = e
            a = tau[i] / k_t / d_ref
            F[3 + i] = min(a, a - e)
    else:
        for i in range(4):
            smooth[3 + i] = (q[i] - (length - out[3 + i])) / d_ref


@njit(cache=True)
def _newton(x, mode, q, tau_in, r, cinv, h, loads, n_fix, s_m, s_t, k_t, length, d_ref,
            tol, max_iter, P, RR, info):
    """Semismooth Newton with backtracking. x is updated in place.

    info[0] = iterations, info[1] = max |F| at exit, info[2] = shooting passes."""
    m = 3 if mode == 0 else 7
    F = np.empty(7)
    S = np.empty(7)
    Ft = np.empty(7)
    St = np.empty(7)
    J = np.empty((m, m))
    xt = np.empty(7)
    nshoot = 0
    _residual(x, mode, q, tau_in, r, cinv, h, loads, n_fix, s_m, s_t, k_t, length, d_ref,
              F, S, P, RR, False)
    nshoot += 1
    it = 0
    fnorm = 0.0
    for i in range(m):
        fnorm = max(fnorm, abs(F[i]))
    while fnorm > tol and it < max_iter:
        it += 1
        # forward-difference Jacobian of the smooth parts
        for j in range(m):
            for i in range(7):
                xt[i] = x[i]
            step = 1e-7 * max(1.0, abs(x[j]))
            xt[j] += step
            _residual(xt, mode, q, tau_in, r, cinv, h, loads, n_fix, s_m, s_t, k_t,
                      length, d_ref, Ft, St, P, RR, False)
            nshoot += 1
            for i in range(m):
                J[i, j] = (St[i] - S[i]) / step
        if mode == 1:
            # complementarity rows: phi = min(a, a - e), a = tau / (k d_ref) = x * c
            c = s_t / k_t / d_ref
            for i in range(4):
                a = x[3 + i] * c
                taut = (a - S[3 + i]) < a
                for j in range(m):
                    J[3 + i, j] = -J[3 + i, j] if taut else 0.0
                J[3 + i, 3 + i] += c
        rhs = np.empty(m)
        for i in range(m):
            rhs[i] = -F[i]
        dx = np.linalg.solve(J, rhs)
        # backtracking on the max-norm of the residual
        alpha = 1.0
        accepted = False
        while alpha > 1.0 / 256.0:
            for i in range(7):
                xt[i] = x[i]
            for i in range(m):
                xt[i] = x[i] + alpha * dx[i]
            _residual(xt, mode, q, tau_in, r, cinv, h, loads, n_fix, s_m, s_t, k_t,
                      length, d_ref, Ft, St, P, RR, False)
            nshoot += 1
            fn = 0.0
            for i in range(m):
                fn = max(fn, abs(Ft[i]))
            if fn < (1.0 - 1e-4 * alpha) * fnorm or fn <= tol:
                accepted = True
                break
            alpha *= 0.5
        for i in range(m):
            x[i] = xt[i]
        for i in range(7):
            F[i] = Ft[i]
            S[i] = St[i]
        fnorm = fn
        if not accepted and alpha * np.max(np.abs(dx)) < 1e-14:
            break
    info[0] = it
    info[1] = fnorm
    info[2] = nshoot


@njit(cache=True)
def _store(x, mode, q, tau_in, r, cinv, h, loads, n_fix, s_m, s_t, k_t, length, d_ref,
           P, RR, smooth):
    F = np.empty(7)
    _residual(x, mode, q, tau_in, r, cinv, h, loads, n_fix, s_m, s_t, k_t, length, d_ref,
              F, smooth, P, RR, True)


# ---------------------------------------------------------------------------------------------
# results


def _so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of (..., 3, 3) rotations (angles < pi)."""
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.sin(th)
    k = np.where(th < 1e-6, 0.5 + th ** 2 / 12.0, th / (2.0 * np.where(s == 0, 1.0, s)))
    return v * k[..., None]


def _so3_exp(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1)
    small = th < 1e-8
    ts = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ts)) / ts ** 2)
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    W[..., 1, 0], W[..., 2, 0], W[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


@dataclass(frozen=True)
class Shape:
    """A solved backbone in robot_base: nodes s (N,), points p (N, 3), material frames R (N, 3, 3)
    (column 3 is the tangent), tendon tensions (4,) N."""

    s: np.ndarray
    p: np.ndarray
    R: np.ndarray
    tension: np.ndarray
    q_eff: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))   # effective displacement, m
    tendon_stretch: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))  # q - path shortening, m
    iterations: int = 0
    residual: float = 0.0

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def tip(self) -> np.ndarray:
        return self.p[-1].copy()

    def _locate(self, s_query) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sq = np.atleast_1d(np.asarray(s_query, dtype=float))
        if np.any(sq < self.s[0] - 1e-12) or np.any(sq > self.s[-1] + 1e-12):
            raise ValueError(f"s_query outside the backbone [0, {self.s[-1]}] m: {sq}")
        sq = np.clip(sq, self.s[0], self.s[-1])
        k = np.clip(np.searchsorted(self.s, sq, side="right") - 1, 0, len(self.s) - 2)
        h = self.s[k + 1] - self.s[k]
        return sq, k, (sq - self.s[k]) / h

    def points_at(self, s_query) -> np.ndarray:
        """(K, 3) backbone points; cubic Hermite between nodes using the exact tangents R e3."""
        _, k, t = self._locate(s_query)
        h = (self.s[k + 1] - self.s[k])[:, None]
        t = t[:, None]
        p0, p1 = self.p[k], self.p[k + 1]
        m0, m1 = self.R[k, :, 2] * h, self.R[k + 1, :, 2] * h
        t2, t3 = t * t, t * t * t
        return ((2 * t3 - 3 * t2 + 1) * p0 + (t3 - 2 * t2 + t) * m0
                + (-2 * t3 + 3 * t2) * p1 + (t3 - t2) * m1)

    def frames_at(self, s_query) -> np.ndarray:
        """(K, 3, 3) material frames, geodesic interpolation between nodes."""
        _, k, t = self._locate(s_query)
        R0 = self.R[k]
        rel = np.einsum("kji,kjl->kil", R0, self.R[k + 1])
        return R0 @ _so3_exp(_so3_log(rel) * t[:, None])


# ---------------------------------------------------------------------------------------------
# model


def _load_table(s_nodes: np.ndarray, length: float, w_rod: np.ndarray,
                point_s: np.ndarray, point_f: np.ndarray) -> np.ndarray:
    """(n, 4, 3): per segment, the integral of N(s) over it and over its first half, N just after
    its start and N at its midpoint, where N(s) = w_rod (L - s) + sum_j f_j [s < s_j] is the force
    of everything distal of s (robot_base)."""

    def integral(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        rod = w_rod[None, :] * (length * (b - a) - 0.5 * (b ** 2 - a ** 2))[:, None]
        span = np.clip(point_s[None, :] - a[:, None], 0.0, None) - \
            np.clip(point_s[None, :] - b[:, None], 0.0, None)           # |[a, b) ∩ [0, s_j)|
        return rod + span @ point_f

    def value_after(s: np.ndarray) -> np.ndarray:
        return w_rod[None, :] * (length - s)[:, None] + (point_s[None, :] > s[:, None]) @ point_f

    a, b = s_nodes[:-1], s_nodes[1:]
    m = 0.5 * (a + b)
    return np.ascontiguousarray(np.stack([integral(a, b), integral(a, m), value_after(a),
                                          value_after(m)], axis=1))


class StaticsModel:
    """Tendon displacements or tensions -> backbone Shape, for one robot, load and mounting.

    Warm-starts every solve from the previous solution. Calls are serialised by a lock, so the
    model may be shared between threads, but only one solve runs at a time; give each thread its
    own model if they must run in parallel (warm starts are per model anyway).
    """

    def __init__(self, robot: RobotConfig | None = None, load: Load | str | None = None,
                 world_T_base: np.ndarray | None = None, gravity: float = STANDARD_GRAVITY,
                 n_segments: int = DEFAULT_SEGMENTS, tol: float = 1e-10, max_iter: int = 40,
                 exact_tendon_direction: bool = True, shear_extension: bool = False) -> None:
        self.robot = (robot or RobotConfig()).validate()
        self.load = as_load(load).validate(length=self.robot.length)
        T = np.eye(4) if world_T_base is None else np.asarray(world_T_base, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or \
                not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise ConfigError("world_T_base", "must be a 4x4 rigid transform")
        if not (isinstance(gravity, (int, float)) and np.isfinite(gravity) and gravity >= 0):
            raise ConfigError("gravity", f"must be a finite value >= 0 m/s^2, got {gravity!r}")
        if isinstance(n_segments, bool) or not isinstance(n_segments, (int, np.integer)) \
                or n_segments < 2:
            raise ConfigError("n_segments", f"must be an integer >= 2, got {n_segments!r}")
        self.world_T_base = T
        self.gravity = float(gravity)
        self.n_segments = n_segments = int(n_segments)
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self._n_fix = 2 if exact_tendon_direction else 0
        rb = self.robot
        L = rb.length
        self.s = np.linspace(0.0, L, n_segments + 1)
        self._h = L / n_segments
        base_R_world = T[:3, :3].T
        g_base = base_R_world @ np.array([0.0, 0.0, -self.gravity])
        point_s = [*rb.disk_s]
        point_f = [rb.disk_mass * g_base for _ in rb.disk_s]
        if not self.load.is_free:
            point_s.append(self.load.attach_arc(L))
            point_f.append(base_R_world @ self.load.force_world(self.gravity))
        self._loads = _load_table(self.s, L, rb.mass_per_length * g_base,
                                  np.asarray(point_s, float), np.asarray(point_f, float).reshape(-1, 3))
        self._r = np.ascontiguousarray(rb.tendon_offsets)
        self.shear_extension = bool(shear_extension)
        se = (1.0 / rb.shear_stiffness, 1.0 / rb.shear_stiffness, 1.0 / rb.axial_stiffness) \
            if shear_extension else (0.0, 0.0, 0.0)
        self._cinv = np.array([1.0 / rb.bending_stiffness, 1.0 / rb.bending_stiffness,
                               1.0 / rb.torsional_stiffness, *se])
        self._s_m = rb.bending_stiffness / L                   # moment for 1 rad over the length
        self._s_t = self._s_m / rb.tendon_offset               # tension for 1 rad
        self._k_t = rb.tendon_stiffness
        self._d_ref = rb.tendon_offset
        self._x = {0: np.zeros(7), 1: np.zeros(7)}             # warm starts per input mode
        self._lock = threading.Lock()
        self.last_info = np.zeros(3)

    # -------------------------------------------------------------------------------- public
    def solve_displacements(self, q_eff) -> Shape:
        """Effective tendon displacements (4,) m, pull positive -> Shape."""
        q = self._vec4(q_eff, "q_eff")
        return self._solve(1, q, np.zeros(4))

    def solve_tensions(self, tau) -> Shape:
        """Tendon tensions (4,) N, >= 0 -> Shape."""
        t = self._vec4(tau, "tau")
        if np.any(t < 0):
            raise ValueError(f"tau: tendons cannot push, got tensions {t} N")
        return self._solve(0, np.zeros(4), t)

    def reset(self) -> None:
        """Forget the warm start (the next solve starts from the straight rod)."""
        with self._lock:
            self._x = {0: np.zeros(7), 1: np.zeros(7)}

    # ------------------------------------------------------------------------------- helpers
    @staticmethod
    def _vec4(v, name: str) -> np.ndarray:
        a = np.asarray(v, dtype=float).reshape(-1)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: expected 4 finite values, got {v!r}")
        return np.ascontiguousarray(a)

    def _run(self, x: np.ndarray, mode: int, q: np.ndarray, tau: np.ndarray) -> np.ndarray:
        info = np.zeros(3)
        _newton(x, mode, q, tau, self._r, self._cinv, self._h, self._loads,
                self._n_fix, self._s_m, self._s_t, self._k_t, self.robot.length, self._d_ref,
                self.tol, self.max_iter, self._dummy_p, self._dummy_r, info)
        return info

    _dummy_p = np.zeros((1, 3))
    _dummy_r = np.zeros((1, 3, 3))

    def _solve(self, mode: int, q: np.ndarray, tau: np.ndarray) -> Shape:
        with self._lock:
            x = self._x[mode].copy()
            info = self._run(x, mode, q, tau)
            if not info[1] <= self.tol * 10:
                x, info = self._fallback(mode, q, tau, info)
            self._x[mode] = x
            self.last_info = info
            return self._shape(x, mode, q, tau, info)

    def _fallback(self, mode: int, q: np.ndarray, tau: np.ndarray, info: np.ndarray):
        """Cold start, then continuation from the unloaded straight rod in growing input steps."""
        log.debug("statics: warm start failed (|F| = %.3g), trying continuation", info[1])
        x = np.zeros(7)
        for n_steps in (1, 4, 16, 64):
            x = np.zeros(7)
            ok = True
            for j in range(1, n_steps + 1):
                f = j / n_steps
                info = self._run(x, mode, q * f, tau * f)
                if not info[1] <= self.tol * 10:
                    ok = False
                    break
            if ok:
                return x, info
        raise SolveError(f"statics did not converge for mode={'tensions' if mode == 0 else 'displacements'}"
                         f" input={q if mode else tau} (residual {info[1]:.3g})")

    def _shape(self, x: np.ndarray, mode: int, q: np.ndarray, tau: np.ndarray, info) -> Shape:
        n = self.n_segments
        P = np.empty((n + 1, 3))
        RR = np.empty((n + 1, 3, 3))
        smooth = np.empty(7)
        _store(x, mode, q, tau, self._r, self._cinv, self._h, self._loads,
               self._n_fix, self._s_m, self._s_t, self._k_t, self.robot.length, self._d_ref,
               P, RR, smooth)
        if mode == 1:
            tension = np.maximum(x[3:7] * self._s_t, 0.0)
            stretch = smooth[3:7] * self._d_ref
            q_eff = q.copy()
        else:
            tension = tau.copy()
            stretch = smooth[3:7] * self._d_ref          # with q = 0: minus the path shortening
            q_eff = -stretch + tension / self._k_t       # displacement that would give these tensions
            stretch = tension / self._k_t
        return Shape(s=self.s.copy(), p=P, R=RR, tension=tension, q_eff=q_eff,
                     tendon_stretch=stretch, iterations=int(info[0]), residual=float(info[1]))
