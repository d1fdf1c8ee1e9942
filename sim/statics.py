"""Quasi-static Cosserat-rod statics of a single-section TDCR with straight routing.

Model (derivation and defaults in docs/sim-physics.md). By default the rod is inextensible and
unshearable (Kirchhoff; NiTi rod, slenderness ~ 100): p' = R e3, R' = R [u]x; `shear_extension`
adds v = e3 + C_se n. Cutting the robot at arc length s, the free body distal of the cut is the
rod, the disks AND the tendon pieces; its external loads (gravity on rod and disks, the wire
force) give a total force N(s) and moment M(s) about p(s) that obey

    N(s) = sum of external forces distal of s   (closed form for fixed-direction loads)
    M'(s) = -p'(s) x N(s),   M(L) = 0,

and the rod carries what the tendons do not (Rucker & Webster 2011, straight routing):

    R K u = M - sum_i tau_i (R r_i) x t_i,   t_i = R (v + u x r_i) / |v + u x r_i|,

K = diag(EI, EI, GJ). Tendon i's path length is l_i = int |v + u x r_i| ds; its stretch is
e_i = q_i - (L - l_i) and its tension tau_i = k_t max(0, e_i) (tendons cannot push).

Numerics: the unknowns are the base moment M(0) (3), for displacement input the four tensions,
and for a wire over a stationary pulley (`Load.follow_pulley`) the wire force (3). One shooting
pass integrates N segments with an explicit-midpoint Lie-group step (rotation by the exponential
map, so a constant-curvature arc is integrated exactly), compiled with numba. A semismooth Newton
method (forward-difference Jacobian of the smooth parts, the complementarity branch taken
analytically) closes M(L) = 0, min(tau/k, tau/k - e) = 0 and F/(m g) = unit(pulley - p_att).
Warm-started from the previous solution it takes 1-3 iterations.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from tdcr.loads import Load, STANDARD_GRAVITY, as_load
from tdcr.robot import ConfigError, RobotConfig

log = logging.getLogger(__name__)

DEFAULT_SEGMENTS = 32


class SolveError(RuntimeError):
    """The statics did not converge (the shape returned would be wrong)."""


# ---------------------------------------------------------------------------------------------
# compiled kernels


@njit(cache=True, nogil=True, inline="always")
def _tendon_tangent(ux, uy, uz, vx, vy, vz, rx, ry, rz):
    """Body-frame direction (not unit) of a tendon routed at offset r: v + u x r."""
    return vx + uy * rz - uz * ry, vy + uz * rx - ux * rz, vz + ux * ry - uy * rx


@njit(cache=True, nogil=True, inline="always")
def _less_cross(mx, my, mz, dx, dy, dz, nx, ny, nz):
    """m - d x n (the cut moment carried over a step d under the force n)."""
    return mx - (dy * nz - dz * ny), my - (dz * nx - dx * nz), mz - (dx * ny - dy * nx)


@njit(cache=True, nogil=True, inline="always")
def _put_frame(out, o, px, py, pz, R):
    """out[o:o+6] = the point p and the frame's z axis (R's third column)."""
    out[o] = px
    out[o + 1] = py
    out[o + 2] = pz
    out[o + 3] = R[0, 2]
    out[o + 4] = R[1, 2]
    out[o + 5] = R[2, 2]


@njit(cache=True, nogil=True)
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
    # Newton on the exact tendon directions t_i = (v + u x r_i) / |.|:
    #   g(u) = K u + sum tau_i r_i x t_i - m = 0,
    #   dg/du = K + sum (tau_i / |d_i|) (|r_i|^2 I - r_i r_i^T - w_i w_i^T),  w_i = r_i x t_i
    # (positive: tension stiffens the twist), so it converges for any tension; a fixed number of
    # steps keeps the result a smooth function of the inputs (for the outer Jacobian).
    kx = 1.0 / cinv[0]
    ky = 1.0 / cinv[1]
    kz = 1.0 / cinv[2]
    for _ in range(n_fix):
        ax = 0.0
        ay = 0.0
        az = 0.0
        fx = 0.0
        fy = 0.0
        fz = 0.0
        j00 = kx
        j11 = ky
        j22 = kz
        j01 = 0.0
        j02 = 0.0
        j12 = 0.0
        for i in range(4):
            rx = r[i, 0]
            ry = r[i, 1]
            rz = r[i, 2]
            dx, dy, dz = _tendon_tangent(ux, uy, uz, vx, vy, vz, rx, ry, rz)
            nd = np.sqrt(dx * dx + dy * dy + dz * dz)
            tx = dx / nd
            ty = dy / nd
            tz = dz / nd
            wx = ry * tz - rz * ty
            wy = rz * tx - rx * tz
            wz = rx * ty - ry * tx
            ax += tau[i] * wx
            ay += tau[i] * wy
            az += tau[i] * wz
            fx += tau[i] * tx
            fy += tau[i] * ty
            fz += tau[i] * tz
            c = tau[i] / nd
            r2 = rx * rx + ry * ry + rz * rz
            j00 += c * (r2 - rx * rx - wx * wx)
            j11 += c * (r2 - ry * ry - wy * wy)
            j22 += c * (r2 - rz * rz - wz * wz)
            j01 -= c * (rx * ry + wx * wy)
            j02 -= c * (rx * rz + wx * wz)
            j12 -= c * (ry * rz + wy * wz)
        gx = kx * ux + ax - mx
        gy = ky * uy + ay - my
        gz = kz * uz + az - mz
        # symmetric 3x3 solve by cofactors
        c00 = j11 * j22 - j12 * j12
        c01 = j02 * j12 - j01 * j22
        c02 = j01 * j12 - j02 * j11
        c11 = j00 * j22 - j02 * j02
        c12 = j01 * j02 - j00 * j12
        c22 = j00 * j11 - j01 * j01
        det = j00 * c00 + j01 * c01 + j02 * c02
        ux -= (c00 * gx + c01 * gy + c02 * gz) / det
        uy -= (c01 * gx + c11 * gy + c12 * gz) / det
        uz -= (c02 * gx + c12 * gy + c22 * gz) / det
        vx = cinv[3] * (nx - fx)
        vy = cinv[4] * (ny - fy)
        vz = 1.0 + cinv[5] * (nz - fz)
    return ux, uy, uz, vx, vy, vz


@njit(cache=True, nogil=True)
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


# integer / float parameter slots of the kernels (one array each keeps the signatures short)
_I_MODE, _I_FOLLOW, _I_NFIX, _I_ATTK = range(4)
_P_H, _P_SM, _P_ST, _P_KT, _P_LEN, _P_DREF, _P_SF, _P_ATTT, _P_CX, _P_CY, _P_CZ = range(11)


@njit(cache=True, nogil=True)
def _shoot(M0, tau, Fw, r, cinv, loads, fcoef, ipar, par, out, P, RR, store):
    """Integrate base -> tip. out[0:3] = M(L), out[3:7] = tendon path lengths, out[7:10] = the
    point at the wire attachment.

    The cut force is N = loads[k, j] + fcoef[k, j] * Fw, j = (integral over segment k, over its
    first half, value just after its start, value at its midpoint); Fw is the wire force.
    If store, node positions and frames go to P and RR."""
    n = loads.shape[0]
    h = par[_P_H]
    n_fix = ipar[_I_NFIX]
    att_k = ipar[_I_ATTK]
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
    att = np.zeros(12)          # p_k, t_k, p_k+1, t_k+1 around the attachment
    if store:
        P[0, 0] = 0.0
        P[0, 1] = 0.0
        P[0, 2] = 0.0
        RR[0] = R
    inv_half = 2.0 / h
    inv_h = 1.0 / h
    N = np.empty((4, 3))
    for k in range(n):
        for j in range(4):
            for i in range(3):
                N[j, i] = loads[k, j, i] + fcoef[k, j] * Fw[i]
        if k == att_k:
            _put_frame(att, 0, px, py, pz, R)
        ux, uy, uz, vx, vy, vz = _strains(R, Mx, My, Mz, N[2, 0], N[2, 1], N[2, 2],
                                          tau, r, cinv, n_fix)
        dx, dy, dz = _step(R, ux, uy, uz, vx, vy, vz, 0.5 * h, Rh)
        # M at the midpoint: M' = -p' x N, p' ~ dp / (h/2), N averaged over the half segment
        nx = N[1, 0] * inv_half
        ny = N[1, 1] * inv_half
        nz = N[1, 2] * inv_half
        Mhx, Mhy, Mhz = _less_cross(Mx, My, Mz, dx, dy, dz, nx, ny, nz)
        ux, uy, uz, vx, vy, vz = _strains(Rh, Mhx, Mhy, Mhz, N[3, 0], N[3, 1], N[3, 2],
                                          tau, r, cinv, n_fix)
        dx, dy, dz = _step(R, ux, uy, uz, vx, vy, vz, h, Rn)
        nx = N[0, 0] * inv_h
        ny = N[0, 1] * inv_h
        nz = N[0, 2] * inv_h
        Mx, My, Mz = _less_cross(Mx, My, Mz, dx, dy, dz, nx, ny, nz)
        px += dx
        py += dy
        pz += dz
        for i in range(4):
            ax, ay, az = _tendon_tangent(ux, uy, uz, vx, vy, vz, r[i, 0], r[i, 1], r[i, 2])
            ell[i] += h * np.sqrt(ax * ax + ay * ay + az * az)
        for i in range(3):
            for j in range(3):
                R[i, j] = Rn[i, j]
        if k == att_k:
            _put_frame(att, 6, px, py, pz, R)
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
    # cubic Hermite at the attachment (same interpolation as Shape.points_at)
    t = par[_P_ATTT]
    t2 = t * t
    t3 = t2 * t
    for i in range(3):
        out[7 + i] = ((2 * t3 - 3 * t2 + 1) * att[i] + (t3 - 2 * t2 + t) * h * att[3 + i]
                      + (-2 * t3 + 3 * t2) * att[6 + i] + (t3 - t2) * h * att[9 + i])


@njit(cache=True, nogil=True)
def _residual(x, q, tau_in, Fw_in, r, cinv, loads, fcoef, ipar, par, F, smooth, P, RR, store):
    """Scaled residual F (10,) and its smooth parts: M(L) / s_m, tendon stretch e / d_ref and,
    for a wire towards a stationary pulley, F / (m g) - unit(pulley - attach point)."""
    mode = ipar[_I_MODE]
    s_m = par[_P_SM]
    s_t = par[_P_ST]
    d_ref = par[_P_DREF]
    length = par[_P_LEN]
    M0 = np.empty(3)
    for i in range(3):
        M0[i] = x[i] * s_m
    tau = np.empty(4)
    for i in range(4):
        tau[i] = tau_in[i] if mode == 0 else x[3 + i] * s_t
    Fw = np.empty(3)
    for i in range(3):
        Fw[i] = x[7 + i] * par[_P_SF] if ipar[_I_FOLLOW] == 1 else Fw_in[i]
    out = np.empty(10)
    _shoot(M0, tau, Fw, r, cinv, loads, fcoef, ipar, par, out, P, RR, store)
    for i in range(3):
        smooth[i] = out[i] / s_m
        F[i] = smooth[i]
    for i in range(4):
        e = (q[i] - (length - out[3 + i])) / d_ref
        smooth[3 + i] = e
        a = tau[i] / par[_P_KT] / d_ref
        F[3 + i] = min(a, a - e) if mode == 1 else 0.0
    wx = par[_P_CX] - out[7]
    wy = par[_P_CY] - out[8]
    wz = par[_P_CZ] - out[9]
    wn = np.sqrt(wx * wx + wy * wy + wz * wz)
    if wn < 1e-12:
        wn = 1e-12
    smooth[7] = x[7] - wx / wn
    smooth[8] = x[8] - wy / wn
    smooth[9] = x[9] - wz / wn
    for i in range(3):
        F[7 + i] = smooth[7 + i] if ipar[_I_FOLLOW] == 1 else 0.0


@njit(cache=True, nogil=True)
def _solve_linear(A, b):
    """x = A^-1 b by Gaussian elimination with partial pivoting (m <= 10; A, b overwritten).
    Hand-written: numba's LAPACK binding costs seconds of compile time for nothing here."""
    m = b.shape[0]
    for k in range(m):
        piv = k
        big = abs(A[k, k])
        for i in range(k + 1, m):
            if abs(A[i, k]) > big:
                big = abs(A[i, k])
                piv = i
        if big == 0.0:
            A[k, k] = 1e-300
        elif piv != k:
            for j in range(m):
                t = A[k, j]
                A[k, j] = A[piv, j]
                A[piv, j] = t
            t = b[k]
            b[k] = b[piv]
            b[piv] = t
        for i in range(k + 1, m):
            f = A[i, k] / A[k, k]
            if f != 0.0:
                for j in range(k, m):
                    A[i, j] -= f * A[k, j]
                b[i] -= f * b[k]
    x = np.empty(m)
    for k in range(m - 1, -1, -1):
        acc = b[k]
        for j in range(k + 1, m):
            acc -= A[k, j] * x[j]
        x[k] = acc / A[k, k]
    return x


@njit(cache=True, nogil=True)
def _newton(x, q, tau_in, Fw_in, r, cinv, loads, fcoef, ipar, par, tol, max_iter, P, RR, info,
            smooth_out, store):
    """Semismooth Newton with backtracking over the active unknowns; x (10,) updated in place.

    Unknowns (scaled): M(0) always; tensions for displacement input; the wire force for a
    stationary pulley. info[0] = iterations, info[1] = max |F| at exit, info[2] = passes.
    If store, a last pass writes the nodes to P, RR and the smooth residual parts to smooth_out
    (one entry point keeps numba's compile time down)."""
    mode = ipar[_I_MODE]
    act = np.empty(10, dtype=np.int64)
    m = 0
    for i in range(3):
        act[m] = i
        m += 1
    if mode == 1:
        for i in range(3, 7):
            act[m] = i
            m += 1
    if ipar[_I_FOLLOW] == 1:
        for i in range(7, 10):
            act[m] = i
            m += 1
    F = np.empty(10)
    S = np.empty(10)
    Ft = np.empty(10)
    St = np.empty(10)
    J = np.empty((m, m))
    xt = np.empty(10)
    nshoot = 0
    _residual(x, q, tau_in, Fw_in, r, cinv, loads, fcoef, ipar, par, F, S, P, RR, False)
    nshoot += 1
    it = 0
    fnorm = 0.0
    for a in range(m):
        fnorm = max(fnorm, abs(F[act[a]]))
    c = par[_P_ST] / par[_P_KT] / par[_P_DREF]
    while fnorm > tol and it < max_iter:
        it += 1
        # forward-difference Jacobian of the smooth parts
        for b in range(m):
            jb = act[b]
            for i in range(10):
                xt[i] = x[i]
            step = 1e-7 * max(1.0, abs(x[jb]))
            xt[jb] += step
            _residual(xt, q, tau_in, Fw_in, r, cinv, loads, fcoef, ipar, par, Ft, St, P, RR, False)
            nshoot += 1
            for a in range(m):
                J[a, b] = (St[act[a]] - S[act[a]]) / step
        if mode == 1:
            # complementarity rows (positions 3..6): phi = min(a, a - e), a = tau/(k d_ref) = x c
            for i in range(4):
                av = x[3 + i] * c
                taut = (av - S[3 + i]) < av
                for b in range(m):
                    J[3 + i, b] = -J[3 + i, b] if taut else 0.0
                J[3 + i, 3 + i] += c
        rhs = np.empty(m)
        for a in range(m):
            rhs[a] = -F[act[a]]
        dx = _solve_linear(J, rhs)
        # backtracking on the max-norm of the residual
        alpha = 1.0
        accepted = False
        fn = fnorm
        while alpha > 1.0 / 256.0:
            for i in range(10):
                xt[i] = x[i]
            for a in range(m):
                xt[act[a]] = x[act[a]] + alpha * dx[a]
            _residual(xt, q, tau_in, Fw_in, r, cinv, loads, fcoef, ipar, par, Ft, St, P, RR, False)
            nshoot += 1
            fn = 0.0
            for a in range(m):
                fn = max(fn, abs(Ft[act[a]]))
            if fn < (1.0 - 1e-4 * alpha) * fnorm or fn <= tol:
                accepted = True
                break
            alpha *= 0.5
        for i in range(10):
            x[i] = xt[i]
            F[i] = Ft[i]
            S[i] = St[i]
        fnorm = fn
        if not accepted and alpha * np.max(np.abs(dx)) < 1e-14:
            break
    if store:
        _residual(x, q, tau_in, Fw_in, r, cinv, loads, fcoef, ipar, par, Ft, smooth_out, P, RR, True)
        nshoot += 1
    info[0] = it
    info[1] = fnorm
    info[2] = nshoot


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
    load_force: np.ndarray = field(default_factory=lambda: np.zeros(3))  # wire force on the robot, N, robot_base
    iterations: int = 0
    residual: float = 0.0

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def tip(self) -> np.ndarray:
        return self.p[-1].copy()

    def _locate(self, s_query) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(clipped s, segment index k, fraction t along it) of each query."""
        sq, k, t, _ = self._lookup(s_query)
        return sq, k, t

    def _lookup(self, s_query) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple]:
        """`_locate` and the Hermite basis of each query, memoised per (node grid, queries):
        the renderer asks for the same arc lengths on the same grid every frame, and the
        search, range check and basis cost more than the interpolation itself."""
        sq = np.atleast_1d(np.asarray(s_query, dtype=float))
        key = (self.s.tobytes(), sq.tobytes())
        hit = _LOOKUPS.get(key)
        if hit is not None:
            return hit
        if np.any(sq < self.s[0] - 1e-12) or np.any(sq > self.s[-1] + 1e-12):
            raise ValueError(f"s_query outside the backbone [0, {self.s[-1]}] m: {sq}")
        sq = np.clip(sq, self.s[0], self.s[-1])
        k = np.clip(np.searchsorted(self.s, sq, side="right") - 1, 0, len(self.s) - 2)
        h = self.s[k + 1] - self.s[k]
        t = (sq - self.s[k]) / h
        h, tc = h[:, None], t[:, None]
        t2, t3 = tc * tc, tc * tc * tc
        basis = (h, 2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + tc, -2 * t3 + 3 * t2, t3 - t2)
        for a in (sq, k, t, *basis):
            a.setflags(write=False)
        out = (sq, k, t, basis)
        with _LOOKUPS_LOCK:                                  # (misses only: a few per world)
            while len(_LOOKUPS) >= _LOOKUPS_MAX:
                _LOOKUPS.pop(next(iter(_LOOKUPS)))           # oldest first
            _LOOKUPS[key] = out
        return out

    def points_at(self, s_query) -> np.ndarray:
        """(K, 3) backbone points; cubic Hermite between nodes using the exact tangents R e3."""
        _, k, _, basis = self._lookup(s_query)
        return _hermite(np.ascontiguousarray(self.p, np.float64), np.ascontiguousarray(self.R, np.float64),
                        k, *basis)

    def frames_at(self, s_query) -> np.ndarray:
        """(K, 3, 3) material frames, geodesic interpolation between nodes."""
        _, k, t = self._locate(s_query)
        R0 = self.R[k]
        rel = np.einsum("kji,kjl->kil", R0, self.R[k + 1])
        return R0 @ _so3_exp(_so3_log(rel) * t[:, None])


# keeps the interpreter lock (a call is a few microseconds): one call instead of ~13 small numpy
# ones, twice a frame (the rows and the truth)
@njit(cache=True)
def _hermite(p, R, k, h, c0, c1, c2, c3):
    """c0 p0 + c1 (R0 e3 h) + c2 p1 + c3 (R1 e3 h) per query, element by element, summed left to
    right (no contraction): the numpy expression of tests/sim/test_sim_frame_kernels.py, bit for bit."""
    n = k.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        a = k[i]
        hi = h[i, 0]
        for d in range(3):
            m0 = R[a, d, 2] * hi
            m1 = R[a + 1, d, 2] * hi
            out[i, d] = c0[i, 0] * p[a, d] + c1[i, 0] * m0 + c2[i, 0] * p[a + 1, d] + c3[i, 0] * m1
    return out


# memo of Shape._lookup: (node grid bytes, query bytes) -> read-only arrays; a handful of query
# sets per world, so a small bound is plenty (dict order evicts the oldest)
_LOOKUPS: dict[tuple[bytes, bytes], tuple] = {}
_LOOKUPS_MAX = 64
_LOOKUPS_LOCK = threading.Lock()


# ---------------------------------------------------------------------------------------------
# model


def _point_coefficients(s_nodes: np.ndarray, point_s: np.ndarray) -> np.ndarray:
    """(n, 4, P): how much of a unit point force at each point_s enters, per segment, the
    integral of N(s) over it and over its first half, N just after its start and N at its
    midpoint (N(s) = force of everything distal of s, so a point force counts where s < s_j)."""
    a, b = s_nodes[:-1], s_nodes[1:]
    m = 0.5 * (a + b)

    def span(lo, hi):                        # |[lo, hi) ∩ [0, s_j)|
        return np.clip(point_s[None, :] - lo[:, None], 0.0, None) - \
            np.clip(point_s[None, :] - hi[:, None], 0.0, None)

    after = lambda s: (point_s[None, :] > s[:, None]).astype(float)  # noqa: E731
    return np.stack([span(a, b), span(a, m), after(a), after(m)], axis=1)


def _rod_table(s_nodes: np.ndarray, length: float, w_rod: np.ndarray) -> np.ndarray:
    """(n, 4, 3): the same four quantities for the rod's own weight, N(s) = w_rod (L - s)."""
    a, b = s_nodes[:-1], s_nodes[1:]
    m = 0.5 * (a + b)
    integ = lambda lo, hi: length * (hi - lo) - 0.5 * (hi ** 2 - lo ** 2)  # noqa: E731
    coef = np.stack([integ(a, b), integ(a, m), length - a, length - m], axis=1)
    return coef[:, :, None] * w_rod[None, None, :]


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
        self.shear_extension = bool(shear_extension)
        rb = self.robot
        L = rb.length
        self.s = np.linspace(0.0, L, n_segments + 1)
        h = L / n_segments
        base_R_world = T[:3, :3].T
        g_base = base_R_world @ np.array([0.0, 0.0, -self.gravity])
        disks = _point_coefficients(self.s, np.asarray(rb.disk_s, float))
        self._loads = np.ascontiguousarray(
            _rod_table(self.s, L, rb.mass_per_length * g_base)
            + (disks @ np.repeat((rb.disk_mass * g_base)[None, :], len(rb.disk_s), axis=0)))
        # the wire: fixed force, or towards the stationary pulley (then an unknown of the solve)
        a = self.load.attach_arc(L)
        self._fcoef = np.ascontiguousarray(_point_coefficients(self.s, np.array([a]))[:, :, 0])
        self._f_fixed = base_R_world @ self.load.force_world(self.gravity)
        mg = self.load.mass_kg * self.gravity
        self.follow_pulley = bool(self.load.follow_pulley and mg > 0)
        rest = T @ np.array([0.0, 0.0, a, 1.0])
        self.pulley_base = base_R_world @ (self.load.pulley_world(rest[:3]) - T[:3, 3])
        att_k = min(int(a / h), n_segments - 1)
        self._ipar = np.array([0, int(self.follow_pulley), 2 if exact_tendon_direction else 0,
                               att_k], dtype=np.int64)
        s_m = rb.bending_stiffness / L                         # moment for 1 rad over the length
        self._par = np.array([h, s_m, s_m / rb.tendon_offset, rb.tendon_stiffness, L,
                              rb.tendon_offset, mg if mg > 0 else 1.0, (a - self.s[att_k]) / h,
                              *self.pulley_base])
        self._r = np.ascontiguousarray(rb.tendon_offsets)
        se = (1.0 / rb.shear_stiffness, 1.0 / rb.shear_stiffness, 1.0 / rb.axial_stiffness) \
            if shear_extension else (0.0, 0.0, 0.0)
        self._cinv = np.array([1.0 / rb.bending_stiffness, 1.0 / rb.bending_stiffness,
                               1.0 / rb.torsional_stiffness, *se])
        self._lock = threading.Lock()
        self._x = {0: self._x0(), 1: self._x0()}               # warm starts per input mode
        self._out_p = np.empty((n_segments + 1, 3))             # written by the last solve
        self._out_r = np.empty((n_segments + 1, 3, 3))
        self._out_smooth = np.empty(10)
        self.last_info = np.zeros(3)

    def __getstate__(self) -> dict:              # picklable (for worker processes): no lock
        state = self.__dict__.copy()
        del state["_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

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
            self._x = {0: self._x0(), 1: self._x0()}

    # ------------------------------------------------------------------------------- helpers
    def _x0(self) -> np.ndarray:
        x = np.zeros(10)
        if self.follow_pulley:                 # wire direction of the unbent robot
            x[7:10] = self._f_fixed / self._par[_P_SF]
        return x

    @staticmethod
    def _vec4(v, name: str) -> np.ndarray:
        a = np.asarray(v, dtype=float).reshape(-1)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: expected 4 finite values, got {v!r}")
        return np.ascontiguousarray(a)

    def _run(self, x: np.ndarray, mode: int, q: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """One Newton solve from x (in place); stores nodes into self._out_* on the way out."""
        info = np.zeros(3)
        self._ipar[_I_MODE] = mode
        _newton(x, q, tau, self._f_fixed, self._r, self._cinv, self._loads, self._fcoef,
                self._ipar, self._par, self.tol, self.max_iter, self._out_p, self._out_r, info,
                self._out_smooth, True)
        return info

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
        x = self._x0()
        for n_steps in (1, 4, 16, 64):
            x = self._x0()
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
        P, RR, smooth = self._out_p.copy(), self._out_r.copy(), self._out_smooth
        d_ref, k_t = self._par[_P_DREF], self._par[_P_KT]
        if mode == 1:
            tension = np.maximum(x[3:7] * self._par[_P_ST], 0.0)
            stretch = smooth[3:7] * d_ref
            q_eff = q.copy()
        else:
            tension = tau.copy()
            q_eff = -smooth[3:7] * d_ref + tension / k_t   # displacement that gives these tensions
            stretch = tension / k_t
        force = x[7:10] * self._par[_P_SF] if self.follow_pulley else self._f_fixed.copy()
        return Shape(s=self.s.copy(), p=P, R=RR, tension=tension, q_eff=q_eff,
                     tendon_stretch=stretch, load_force=force, iterations=int(info[0]),
                     residual=float(info[1]))

