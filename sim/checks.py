"""Checks of the simulated physics against closed forms and against a fine reference solve.

Used by tests/sim (pass/fail thresholds) and by benchmarks/sim.py (the figures). The closed forms
are computed here independently of the solver: a constant-curvature arc from the tendon loads
(linear in the tensions, exact for straight routing without external load), and the
Euler-Bernoulli cantilever F L^3 / (3 E I).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from numba import njit

from sim.hysteresis import HysteresisConfig, TendonHysteresis
from sim.statics import DEFAULT_SEGMENTS, StaticsModel
from tdcr.loads import LOAD_PRESETS, Load
from tdcr.robot import RobotConfig


def bend_to_q(robot: RobotConfig, theta: float, phi: float) -> np.ndarray:
    """Geometric constant-curvature displacements q_i = d theta cos(phi - a_i) (motion programs' map)."""
    a = np.asarray(robot.tendon_angles, dtype=float)
    return robot.tendon_offset * theta * np.cos(phi - a)


# --------------------------------------------------------------------------- closed forms


def arc_points(kappa_xy: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points of a torsion-free constant-curvature arc with body curvature (kx, ky, 0), (K, 3)."""
    kx, ky = float(kappa_xy[0]), float(kappa_xy[1])
    k = math.hypot(kx, ky)
    s = np.asarray(s, dtype=float)
    if k < 1e-12:
        return np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)
    # bending plane direction in the base xy-plane: u = k (-sin phi, cos phi, 0) bends towards phi
    phi = math.atan2(-kx, ky)
    r = (1.0 - np.cos(k * s)) / k
    return np.stack([r * math.cos(phi), r * math.sin(phi), np.sin(k * s) / k], axis=1)


def arc_curvature_from_tensions(robot: RobotConfig, tau: np.ndarray) -> np.ndarray:
    """u = (1/EI) sum_i tau_i e3 x r_i (torsion-free, no load)."""
    r = robot.tendon_offsets
    tau = np.asarray(tau, dtype=float)
    return np.array([-(tau * r[:, 1]).sum(), (tau * r[:, 0]).sum()]) / robot.bending_stiffness


def arc_tensions_from_displacements(robot: RobotConfig, q: np.ndarray) -> np.ndarray:
    """Tensions of the unloaded arc: tau_i / k = q_i - (L / EI) sum_j (r_i . r_j) tau_j on the
    taut set, tau_i = 0 on the slack set (active set by enumeration: 16 cases)."""
    r = robot.tendon_offsets[:, :2]
    G = robot.length / robot.bending_stiffness * (r @ r.T)
    k = robot.tendon_stiffness
    q = np.asarray(q, dtype=float)
    for mask in range(16):
        act = np.array([(mask >> i) & 1 for i in range(4)], dtype=bool)
        tau = np.zeros(4)
        if act.any():
            A = np.eye(act.sum()) / k + G[np.ix_(act, act)]
            tau[act] = np.linalg.solve(A, q[act])
        stretch = q - G @ tau
        if np.all(tau[act] >= -1e-12) and np.all(stretch[~act] <= 1e-12):
            return np.maximum(tau, 0.0)
    raise RuntimeError("no consistent active set (should not happen)")


# --------------------------------------------------------------------------- checks


def _bend_set(robot: RobotConfig, max_deg: float = 60.0) -> list[tuple[float, float]]:
    """(theta, phi) pairs over bends up to max_deg in eight directions (incl. the diagonals)."""
    thetas = np.radians([10.0, max_deg / 2, max_deg])
    return [(t, p) for t in thetas for p in np.radians(np.arange(0.0, 360.0, 45.0))]


def arc_error_rel(robot: RobotConfig | None = None, n_segments: int = DEFAULT_SEGMENTS,
                  max_deg: float = 60.0) -> float:
    """Largest tip distance to the analytic arc / length, over bends up to max_deg in 8 directions,
    with displacement and with tension input, no gravity and no load."""
    rb = robot or RobotConfig()
    model = StaticsModel(rb, "free", gravity=0.0, n_segments=n_segments)
    worst = 0.0
    for theta, phi in _bend_set(rb, max_deg):
        q = bend_to_q(rb, theta, phi)
        tau = arc_tensions_from_displacements(rb, q)
        expect = arc_points(arc_curvature_from_tensions(rb, tau), [rb.length])[0]
        for shape in (model.solve_displacements(q), model.solve_tensions(tau)):
            worst = max(worst, float(np.linalg.norm(shape.tip - expect)) / rb.length)
    return worst


def cantilever_error_rel(robot: RobotConfig | None = None, n_segments: int = DEFAULT_SEGMENTS,
                         deflection_frac: float = 1e-3) -> float:
    """|tip deflection - F L^3 / (3 E I)| / (F L^3 / (3 E I)) for a small tip force on the
    straight, weightless, slack-tendon rod (F sized to deflect deflection_frac * L), worst of
    two force directions (along a tendon and between two)."""
    rb = robot or RobotConfig()
    rb = dataclasses.replace(rb, backbone_density=0.0, disk_mass=0.0)
    L, EI = rb.length, rb.bending_stiffness
    delta = deflection_frac * L
    force = 3.0 * EI * delta / L ** 3
    g = 9.81
    worst = 0.0
    for ang in (0.0, math.radians(45.0)):
        direction = (math.cos(ang), math.sin(ang), 0.0)
        load = Load("cantilever", force / g, direction)
        shape = StaticsModel(rb, load, gravity=g, n_segments=n_segments).solve_tensions(np.zeros(4))
        lateral = float(np.dot(shape.tip, direction))
        worst = max(worst, abs(lateral - delta) / delta)
    return worst


def hysteresis_loop(robot: RobotConfig | None = None, hyst: HysteresisConfig | None = None,
                    load: Load | str = "free", max_deg: float = 45.0, phi: float = 0.0,
                    n: int = 31, n_segments: int = DEFAULT_SEGMENTS) -> dict:
    """Sweep the motor from straight to max_deg and back; tips at the same encoder readings."""
    rb = robot or RobotConfig()
    hys = TendonHysteresis(hyst or HysteresisConfig())
    model = StaticsModel(rb, load, n_segments=n_segments)
    thetas = np.radians(np.linspace(0.0, max_deg, n))
    up, down, q_up, q_down = [], [], [], []
    for seq, store, qs in ((thetas, up, q_up), (thetas[::-1], down, q_down)):
        for th in seq:
            q_eff = hys.update(bend_to_q(rb, th, phi))
            qs.append(q_eff)
            store.append(model.solve_displacements(q_eff).tip)
    up_a, down_a = np.array(up), np.array(down)[::-1]
    return {"theta": thetas, "tip_up": up_a, "tip_down": down_a,
            "q_eff_up": np.array(q_up), "q_eff_down": np.array(q_down)[::-1],
            "gap": np.linalg.norm(up_a - down_a, axis=1)}


def hysteresis_tip_mm(robot: RobotConfig | None = None, hyst: HysteresisConfig | None = None,
                      load: Load | str = "free", max_deg: float = 45.0) -> float:
    """Largest tip distance (mm) between up and down sweeps at equal encoder readings."""
    return float(hysteresis_loop(robot, hyst, load, max_deg)["gap"].max() * 1e3)


def trajectory(robot: RobotConfig, n: int, fps: float = 30.0, max_deg: float = 60.0) -> np.ndarray:
    """(n, 4) motor displacements at `fps`: a bend that breathes 0..max_deg every 4 s while its
    direction turns once every 10 s (the paper's bends in many directions, at capture rate)."""
    t = np.arange(n) / fps
    theta = np.radians(max_deg) * 0.5 * (1.0 - np.cos(2 * math.pi * t / 4.0))
    phi = 2 * math.pi * t / 10.0
    return np.stack([bend_to_q(robot, th, ph) for th, ph in zip(theta, phi)])


def solve_hz(n: int = 300, n_segments: int = DEFAULT_SEGMENTS, load: Load | str = "fe1",
             robot: RobotConfig | None = None, cpu_time: bool = False) -> float:
    """Warm-started displacement solves per second (one thread) along `trajectory` through the
    default hysteresis; the first solve (JIT load, cold start) is excluded. cpu_time: per second
    of this process's CPU time, i.e. on one dedicated core (stable on a shared machine); else
    per wall-clock second."""
    clock = time.process_time if cpu_time else time.perf_counter
    rb = robot or RobotConfig()
    model = StaticsModel(rb, load, n_segments=n_segments)
    hys = TendonHysteresis()
    qs = trajectory(rb, n + 1)
    model.solve_displacements(hys.update(qs[0]))
    q_eff = [hys.update(q) for q in qs[1:]]
    t0 = clock()
    for q in q_eff:
        model.solve_displacements(q)
    return n / (clock() - t0)


def cold_solve_ms(n_segments: int = DEFAULT_SEGMENTS, load: Load | str = "fe1",
                  max_deg: float = 60.0) -> float:
    """Mean time of a solve from the straight rod (no warm start) to a max_deg bend, ms."""
    rb = RobotConfig()
    model = StaticsModel(rb, load, n_segments=n_segments)
    model.solve_displacements(bend_to_q(rb, math.radians(max_deg), 0.3))
    times = []
    for phi in np.radians(np.arange(0.0, 360.0, 45.0)):
        model.reset()
        t0 = time.perf_counter()
        model.solve_displacements(bend_to_q(rb, math.radians(max_deg), phi))
        times.append(time.perf_counter() - t0)
    return float(np.mean(times) * 1e3)


def fast_path_error(n_segments: int = DEFAULT_SEGMENTS, ref_segments: int = 1024,
                    loads: tuple[str, ...] = tuple(LOAD_PRESETS), max_deg: float = 60.0) -> dict:
    """Error of the default discretisation against a fine reference solve (same model, 1024
    segments, converged to 1e-12), over bends up to max_deg in 8 directions and every preset:
    max and RMS distance at the tip and at the markers, mm."""
    rb = RobotConfig()
    tip, marks = [], []
    for name in loads:
        fast = StaticsModel(rb, name, n_segments=n_segments)
        ref = StaticsModel(rb, name, n_segments=ref_segments, tol=1e-12)
        for theta, phi in _bend_set(rb, max_deg):
            q = bend_to_q(rb, theta, phi)
            a, b = fast.solve_displacements(q), ref.solve_displacements(q)
            tip.append(np.linalg.norm(a.tip - b.tip))
            marks.append(np.linalg.norm(a.points_at(rb.marker_s) - b.points_at(rb.marker_s), axis=1))
    tip_a, m_a = np.array(tip) * 1e3, np.concatenate(marks) * 1e3
    return {"n_segments": n_segments, "ref_segments": ref_segments, "cases": len(tip),
            "tip_max_mm": float(tip_a.max()), "tip_rms_mm": float(np.sqrt((tip_a ** 2).mean())),
            "marker_max_mm": float(m_a.max()), "marker_rms_mm": float(np.sqrt((m_a ** 2).mean()))}


# --------------------------------------------------------------------------- energy reference


@njit(cache=True)
def _exp_step(R, w, h):
    """(R exp(h[w]x), R * int_0^h exp(s[w]x) e3 ds) for a constant body curvature w."""
    wx, wy, wz = w[0] * h, w[1] * h, w[2] * h
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < 1e-8:
        a = 1.0 - t2 / 6.0
        b = 0.5 - t2 / 24.0
        c = 1.0 / 6.0 - t2 / 120.0
    else:
        t = np.sqrt(t2)
        a = np.sin(t) / t
        b = (1.0 - np.cos(t)) / t2
        c = (t - np.sin(t)) / (t2 * t)
    W = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    W2 = W @ W
    E = np.eye(3) + a * W + b * W2
    d = h * (np.array([0.0, 0.0, 1.0]) + b * W[:, 2] + c * W2[:, 2])
    return R @ E, R @ d


@njit(cache=True)
def _energy(x, h, K, r, k_t, q, length, f_node, f_mid, pulley, mg_pulley, att_node):
    """Total potential energy of a piecewise-constant-curvature rod: bending/torsion, tendon
    springs k/2 max(0, e)^2, minus the work of the (constant) nodal and mid-segment forces, plus
    m g |pulley - p_att| for a wire over a stationary pulley (the mass rises as the attachment
    moves away from the pulley; mg_pulley = 0 for none)."""
    n = f_mid.shape[0]
    R = np.eye(3)
    p = np.zeros(3)
    U = 0.0
    ell = np.zeros(4)
    for k in range(n):
        u = x[3 * k:3 * k + 3]
        U += 0.5 * h * (K[0] * u[0] ** 2 + K[1] * u[1] ** 2 + K[2] * u[2] ** 2)
        for i in range(4):
            dx = u[1] * r[i, 2] - u[2] * r[i, 1]
            dy = u[2] * r[i, 0] - u[0] * r[i, 2]
            dz = 1.0 + u[0] * r[i, 1] - u[1] * r[i, 0]
            ell[i] += h * np.sqrt(dx * dx + dy * dy + dz * dz)
        _, dm = _exp_step(R, u, 0.5 * h)
        pm = p + dm
        U -= f_mid[k, 0] * pm[0] + f_mid[k, 1] * pm[1] + f_mid[k, 2] * pm[2]
        R, dp = _exp_step(R, u, h)
        p = p + dp
        U -= f_node[k + 1, 0] * p[0] + f_node[k + 1, 1] * p[1] + f_node[k + 1, 2] * p[2]
        if k + 1 == att_node and mg_pulley > 0.0:
            U += mg_pulley * np.sqrt((pulley[0] - p[0]) ** 2 + (pulley[1] - p[1]) ** 2
                                     + (pulley[2] - p[2]) ** 2)
    for i in range(4):
        e = q[i] - (length - ell[i])
        if e > 0.0:
            U += 0.5 * k_t * e * e
    return U


@njit(cache=True)
def _energy_grad(x, h, K, r, k_t, q, length, f_node, f_mid, pulley, mg_pulley, att_node, eps):
    g = np.empty(x.shape[0])
    xp = x.copy()
    for j in range(x.shape[0]):
        xp[j] = x[j] + eps
        up = _energy(xp, h, K, r, k_t, q, length, f_node, f_mid, pulley, mg_pulley, att_node)
        xp[j] = x[j] - eps
        um = _energy(xp, h, K, r, k_t, q, length, f_node, f_mid, pulley, mg_pulley, att_node)
        xp[j] = x[j]
        g[j] = (up - um) / (2.0 * eps)
    return g


def energy_reference(robot: RobotConfig, load: Load | str, q: np.ndarray, n_segments: int = 20,
                     gravity: float = 9.81) -> np.ndarray:
    """Backbone nodes (n+1, 3) of the displacement-input problem by minimising the total
    potential energy over piecewise-constant curvatures: an independent discretisation (no
    shooting, no moment balance, tendon loads only through the path lengths), robot upright.

    Disks are lumped to the nearest node, rod weight to segment midpoints, the wire force to
    the node nearest attach_s; choose n_segments a multiple of n_disks for exact disk places."""
    from scipy.optimize import minimize

    from tdcr.loads import as_load

    ld = as_load(load)
    L, n = robot.length, n_segments
    h = L / n
    g = np.array([0.0, 0.0, -gravity])
    f_node = np.zeros((n + 1, 3))
    for s in robot.disk_s:
        f_node[int(round(s / h))] += robot.disk_mass * g
    att_node = int(round(ld.attach_arc(L) / h))
    pulley = ld.pulley_world(np.array([0.0, 0.0, ld.attach_arc(L)]))
    mg_pulley = ld.mass_kg * gravity if ld.follow_pulley else 0.0
    if not ld.is_free and not ld.follow_pulley:
        f_node[att_node] += ld.force_world(gravity)
    f_mid = np.repeat((robot.mass_per_length * h * g)[None, :], n, axis=0)
    K = np.array([robot.bending_stiffness, robot.bending_stiffness, robot.torsional_stiffness])
    r = np.ascontiguousarray(robot.tendon_offsets)
    q = np.asarray(q, dtype=float)
    # scale the unknowns to ~1 (curvature for one radian over the length)
    scale = 1.0 / L
    args = (h, K, r, robot.tendon_stiffness, q, L, f_node, f_mid, pulley, mg_pulley, att_node)
    # start from the unloaded arc of the closed form (keeps BFGS in the right basin)
    tau = arc_tensions_from_displacements(robot, q)
    u_arc = arc_curvature_from_tensions(robot, tau)
    z0 = np.tile([u_arc[0] / scale, u_arc[1] / scale, 0.0], n)
    e_ref = robot.bending_stiffness / L                  # energy of a 1 rad bend, ~ 2x
    fun = lambda z: _energy(z * scale, *args) / e_ref  # noqa: E731
    jac = lambda z: _energy_grad(z * scale, *args, 1e-7 * scale) * scale / e_ref  # noqa: E731
    res = minimize(fun, z0, jac=jac, method="BFGS", options={"gtol": 1e-10, "maxiter": 5000})
    u = res.x * scale
    R = np.eye(3)
    pts = [np.zeros(3)]
    for k in range(n):
        R, dp = _exp_step(R, u[3 * k:3 * k + 3].copy(), h)
        pts.append(pts[-1] + dp)
    return np.array(pts)


ENERGY_CASES = (("fe1", 50.0, 120.0), ("fe2", 40.0, 30.0), ("fe3", 60.0, 45.0), ("free", 30.0, 10.0))


def energy_error_mm(n_segments: int = DEFAULT_SEGMENTS, ref_segments: int = 40,
                    cases=ENERGY_CASES, exact_tendon_direction: bool = True) -> float:
    """Largest tip distance (mm) between the shooting solver and the energy-minimisation
    reference over loaded, out-of-plane (twisting) cases (load name or Load, bend deg,
    direction deg)."""
    rb = RobotConfig()
    worst = 0.0
    for name, th, ph in cases:
        q = bend_to_q(rb, math.radians(th), math.radians(ph))
        ref = energy_reference(rb, name, q, ref_segments)[-1]
        tip = StaticsModel(rb, name, n_segments=n_segments,
                           exact_tendon_direction=exact_tendon_direction).solve_displacements(q).tip
        worst = max(worst, float(np.linalg.norm(tip - ref)))
    return worst * 1e3


def load_tip_shift_mm(n_segments: int = DEFAULT_SEGMENTS, max_deg: float = 60.0) -> dict:
    """Mean tip displacement (mm) each preset causes relative to free, over the bend set."""
    rb = RobotConfig()
    free = StaticsModel(rb, "free", n_segments=n_segments)
    out = {}
    for name in LOAD_PRESETS:
        if name == "free":
            continue
        model = StaticsModel(rb, name, n_segments=n_segments)
        d = [np.linalg.norm(model.solve_displacements(q).tip - free.solve_displacements(q).tip)
             for q in (bend_to_q(rb, t, p) for t, p in _bend_set(rb, max_deg))]
        out[name] = float(np.mean(d) * 1e3)
    return out


def physics_figures(quick: bool = False) -> dict:
    """Every physics figure of the sim benchmark in one JSON-able dict (quick: fewer solves)."""
    n = 100 if quick else 1000
    fast = fast_path_error(ref_segments=256 if quick else 1024)
    return {
        "solve_hz": solve_hz(n=n),
        "solve_hz_cpu": solve_hz(n=n, cpu_time=True),
        "cold_solve_ms": cold_solve_ms(),
        "n_segments": DEFAULT_SEGMENTS,
        "arc_error_rel": arc_error_rel(),
        "cantilever_error_rel": cantilever_error_rel(),
        "hysteresis_tip_mm": hysteresis_tip_mm(),
        "fast_vs_fine_tip_max_mm": fast["tip_max_mm"],
        "fast_vs_fine_marker_rms_mm": fast["marker_rms_mm"],
        "fine_ref_segments": fast["ref_segments"],
        "energy_ref_tip_max_mm": energy_error_mm(),
        "load_tip_shift_mm": load_tip_shift_mm(),
    }
