"""Compiled ray casting of the rig's solids (spheres, capsules, flat cylinders, boxes).

Why ray casting and not triangles: every solid of the rig is a quadric with a closed-form ray
intersection, so a marker sphere is exactly round at any distance and its image centroid is
exact up to the supersampling of its boundary pixels. Each primitive only visits the pixels of
its small screen-space bounding box, so a frame costs a few thousand ray tests, not W*H*P.

All geometry is in the `camera_color` frame. The ray of pixel (u, v) is (xn[v,u], yn[v,u], 1), the
undistorted normalised coordinates, so the ray parameter t of a hit *is* its depth z, and lens
distortion costs nothing. Pixel centres sit at integer coordinates (OpenCV convention).

Primitive rows (float64, `NCOL` columns): see the `C_*` column indices below.
"""

from __future__ import annotations

import numba as nb
import numpy as np

SPHERE, CAPSULE, CYLINDER, BOX = 0, 1, 2, 3

# column layout of one primitive row
C_TYPE = 0
C_A = 1          # 1..3: sphere centre / segment start / box centre
C_B = 4          # 4..6: segment end / box half extents
C_R = 7          # radius
C_ALBEDO = 8     # 8..10: linear RGB albedo
C_KS = 11        # specular strength
C_SHINE = 12     # specular exponent
C_FLAGS = 13     # F_* bits
C_LABEL = 14     # object label (sim.render.LABEL_*)
C_ROT = 15       # 15..23: box rotation, row-major, box-local -> camera
NCOL = 24

F_DEPTH = 1      # seen by the depth camera (thin fishing line is not)
F_THIN = 2       # thinner than a pixel: force supersampling of its whole footprint
F_PRECISE = 4    # boundary pixels get the fine supersampling (markers: sub-pixel centroids)

_INF = np.float32(np.inf)
GAMMA = 2.2


@nb.njit(cache=True, nogil=True, fastmath=False)
def _hit_sphere(P, k, dx, dy, dz):
    cx, cy, cz, r = P[k, C_A], P[k, C_A + 1], P[k, C_A + 2], P[k, C_R]
    dd = dx * dx + dy * dy + dz * dz
    b = dx * cx + dy * cy + dz * cz
    c = cx * cx + cy * cy + cz * cz - r * r
    h = b * b - dd * c
    if h < 0.0:
        return np.inf, 0.0, 0.0, 0.0
    t = (b - np.sqrt(h)) / dd
    if t <= 0.0:
        return np.inf, 0.0, 0.0, 0.0
    return t, (t * dx - cx) / r, (t * dy - cy) / r, (t * dz - cz) / r


@nb.njit(cache=True, nogil=True)
def _hit_segment_body(P, k, dx, dy, dz):
    """Ray against the infinite cylinder around segment a-b; returns (t_in, t_out, y_in scale)."""
    ax, ay, az = P[k, C_A], P[k, C_A + 1], P[k, C_A + 2]
    bax, bay, baz = P[k, C_B] - ax, P[k, C_B + 1] - ay, P[k, C_B + 2] - az
    r = P[k, C_R]
    oax, oay, oaz = -ax, -ay, -az
    baba = bax * bax + bay * bay + baz * baz
    bard = bax * dx + bay * dy + baz * dz
    baoa = bax * oax + bay * oay + baz * oaz
    rdoa = dx * oax + dy * oay + dz * oaz
    oaoa = oax * oax + oay * oay + oaz * oaz
    dd = dx * dx + dy * dy + dz * dz
    a = baba * dd - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r * r * baba
    return a, b, c, baba, bard, baoa


@nb.njit(cache=True, nogil=True)
def _hit_capsule(P, k, dx, dy, dz):
    a, b, c, baba, bard, baoa = _hit_segment_body(P, k, dx, dy, dz)
    r = P[k, C_R]
    if a > 1e-18 * baba:
        h = b * b - a * c
        if h < 0.0:                 # misses the infinite cylinder, so both end spheres too
            return np.inf, 0.0, 0.0, 0.0
        if h >= 0.0:
            t = (-b - np.sqrt(h)) / a
            y = baoa + t * bard
            if t > 0.0 and 0.0 < y < baba:
                # normal: (w - ba*y/baba)/r with w = t*d - a
                kk = y / baba
                nx = (t * dx - P[k, C_A] - (P[k, C_B] - P[k, C_A]) * kk) / r
                ny = (t * dy - P[k, C_A + 1] - (P[k, C_B + 1] - P[k, C_A + 1]) * kk) / r
                nz = (t * dz - P[k, C_A + 2] - (P[k, C_B + 2] - P[k, C_A + 2]) * kk) / r
                return t, nx, ny, nz
    # end caps: the nearer hemisphere along the axis
    best = np.inf
    bnx = bny = bnz = 0.0
    for end in range(2):
        o = QG_A + 3 * end              # a, then b
        cx, cy, cz = P[k, o], P[k, o + 1], P[k, o + 2]
        dd = dx * dx + dy * dy + dz * dz
        bb = dx * cx + dy * cy + dz * cz
        cc = cx * cx + cy * cy + cz * cz - r * r
        h = bb * bb - dd * cc
        if h >= 0.0:
            t = (bb - np.sqrt(h)) / dd
            if 0.0 < t < best:
                best = t
                bnx, bny, bnz = (t * dx - cx) / r, (t * dy - cy) / r, (t * dz - cz) / r
    return best, bnx, bny, bnz


@nb.njit(cache=True, nogil=True, inline="always")
def _cylinder_entry(a, b, c, a_min, bard, baoa, baba):
    """Where a ray enters a flat-capped cylinder, from its quadric terms (a t^2 + 2 b t + c of the
    infinite cylinder; a <= a_min: parallel to the axis) and its cap slab
    0 <= baoa + t bard <= baba: (hit, t_in, t0 of the cylinder, s0 of the slab; s0 >= t0: through a cap)."""
    if a > a_min:
        h = b * b - a * c
        if h < 0.0:
            return False, np.inf, 0.0, 0.0
        sh = np.sqrt(h)
        t0 = (-b - sh) / a
        t1 = (-b + sh) / a
    else:  # ray parallel to the axis
        if c > 0.0:
            return False, np.inf, 0.0, 0.0
        t0, t1 = -np.inf, np.inf
    if abs(bard) < 1e-300:
        if not (0.0 <= baoa <= baba):
            return False, np.inf, 0.0, 0.0
        s0, s1 = -np.inf, np.inf
    else:
        s0 = (0.0 - baoa) / bard
        s1 = (baba - baoa) / bard
        if s0 > s1:
            s0, s1 = s1, s0
    tin = max(t0, s0)
    tout = min(t1, s1)
    if tin > tout or tin <= 0.0:
        return False, np.inf, 0.0, 0.0
    return True, tin, t0, s0


@nb.njit(cache=True, nogil=True)
def _hit_cylinder(P, k, dx, dy, dz):
    """Flat-capped cylinder: the infinite-cylinder interval intersected with the cap slab."""
    a, b, c, baba, bard, baoa = _hit_segment_body(P, k, dx, dy, dz)
    r = P[k, C_R]
    hit, tin, t0, s0 = _cylinder_entry(a, b, c, 1e-18 * baba, bard, baoa, baba)
    if not hit:
        return np.inf, 0.0, 0.0, 0.0
    ln = np.sqrt(baba)
    if s0 >= t0:  # entered through a cap
        sgn = -1.0 if bard > 0.0 else 1.0
        return tin, sgn * (P[k, C_B] - P[k, C_A]) / ln, sgn * (P[k, C_B + 1] - P[k, C_A + 1]) / ln, sgn * (P[k, C_B + 2] - P[k, C_A + 2]) / ln
    y = baoa + tin * bard
    kk = y / baba
    nx = (tin * dx - P[k, C_A] - (P[k, C_B] - P[k, C_A]) * kk) / r
    ny = (tin * dy - P[k, C_A + 1] - (P[k, C_B + 1] - P[k, C_A + 1]) * kk) / r
    nz = (tin * dz - P[k, C_A + 2] - (P[k, C_B + 2] - P[k, C_A + 2]) * kk) / r
    return tin, nx, ny, nz


@nb.njit(cache=True, nogil=True, inline="always")
def _enter_slab(ta, tb, i, tin, tout, axis, sgn):
    """A box's slab i (the ray between ta and tb) narrows its interval [tin, tout]; `axis`, `sgn`:
    the slab the ray entered last through, and the side (for the normal)."""
    s = -1.0
    if ta > tb:
        ta, tb = tb, ta
        s = 1.0
    if ta > tin:
        tin = ta
        axis = i
        sgn = s
    if tb < tout:
        tout = tb
    return tin, tout, axis, sgn


@nb.njit(cache=True, nogil=True)
def _hit_box(P, k, dx, dy, dz):
    # into box coordinates: local = R^T (x - c)
    tin = -np.inf
    tout = np.inf
    axis = -1
    sgn = 1.0
    for i in range(3):
        rx, ry, rz = P[k, C_ROT + i], P[k, C_ROT + 3 + i], P[k, C_ROT + 6 + i]   # column i of R
        o = -(rx * P[k, C_A] + ry * P[k, C_A + 1] + rz * P[k, C_A + 2])
        d = rx * dx + ry * dy + rz * dz
        hlf = P[k, C_B + i]
        if abs(d) < 1e-300:
            if abs(o) > hlf:
                return np.inf, 0.0, 0.0, 0.0
            continue
        ta = (-hlf - o) / d
        tb = (hlf - o) / d
        tin, tout, axis, sgn = _enter_slab(ta, tb, i, tin, tout, axis, sgn)
    if tin > tout or tin <= 0.0 or axis < 0:
        return np.inf, 0.0, 0.0, 0.0
    return tin, sgn * P[k, C_ROT + axis], sgn * P[k, C_ROT + 3 + axis], sgn * P[k, C_ROT + 6 + axis]


@nb.njit(cache=True, nogil=True)
def _hit(P, k, dx, dy, dz):
    kind = int(P[k, C_TYPE])
    if kind == SPHERE:
        return _hit_sphere(P, k, dx, dy, dz)
    if kind == CAPSULE:
        return _hit_capsule(P, k, dx, dy, dz)
    if kind == CYLINDER:
        return _hit_cylinder(P, k, dx, dy, dz)
    return _hit_box(P, k, dx, dy, dz)


# --- per-primitive invariants -----------------------------------------------------------------
# A pixel loop casts thousands of rays at one primitive; every term of the `_hit_*` formulas
# that does not depend on the ray is computed once per primitive into a row of Q (NQ columns)
# by `_prepare`, and `_hitq` evaluates the rest. Each remaining operation is the same IEEE
# operation on the same operands as in `_hit` (the ray's z is 1, and x * 1.0 == x exactly), so
# the two give bit-identical hits and normals (tests/sim/test_sim_render_speed.py). The `_hitq*`
# are inlined into their callers at numba level: called across the kind dispatch they cost ~4x
# (the call and its tuple return dominate a ~5 ns intersection).
NQ = 26
Q_TYPE = 0
# sphere: centre, radius, |c|^2 - r^2
QS_C, QS_R, QS_CC = 1, 4, 5
# capsule / flat cylinder (the segment a-b): a, b, radius, b - a, -a, |b-a|^2, (b-a).(-a), the
# quadratic's constant, the end spheres' constants at a and at b, |b - a|, the degenerate-axis bound
QG_A, QG_B, QG_R, QG_BA, QG_OA, QG_BABA, QG_BAOA, QG_C, QG_SA, QG_SB, QG_LEN, QG_EPS = \
    1, 4, 7, 8, 11, 14, 15, 16, 17, 18, 19, 20
# box: rotation column i at QB_ROT + 3 i, slab offsets, slab bounds (low, high), half extents
QB_ROT, QB_O, QB_LO, QB_HI, QB_HALF = 4, 13, 16, 19, 22


@nb.njit(cache=True, nogil=True)
def _prepare(p, q):
    """Ray-independent terms of primitive row p into q (NQ,)."""
    kind = int(p[C_TYPE])
    q[Q_TYPE] = kind
    if kind == SPHERE:                               # sphere: centre, radius, |c|^2 - r^2
        cx, cy, cz, r = p[C_A], p[C_A + 1], p[C_A + 2], p[C_R]
        q[QS_C], q[QS_C + 1], q[QS_C + 2], q[QS_R] = cx, cy, cz, r
        q[QS_CC] = cx * cx + cy * cy + cz * cz - r * r
        return
    if kind == BOX:                               # box: centre, rotation columns, slab offsets
        for i in range(3):
            rx, ry, rz = p[C_ROT + i], p[C_ROT + 3 + i], p[C_ROT + 6 + i]
            o = -(rx * p[C_A] + ry * p[C_A + 1] + rz * p[C_A + 2])
            hlf = p[C_B + i]
            q[QB_ROT + 3 * i] = rx
            q[QB_ROT + 3 * i + 1] = ry
            q[QB_ROT + 3 * i + 2] = rz
            q[QB_O + i] = o
            q[QB_LO + i] = -hlf - o
            q[QB_HI + i] = hlf - o
            q[QB_HALF + i] = hlf
        return
    # capsule / flat cylinder: the segment a-b
    ax, ay, az = p[C_A], p[C_A + 1], p[C_A + 2]
    bax, bay, baz = p[C_B] - ax, p[C_B + 1] - ay, p[C_B + 2] - az
    r = p[C_R]
    oax, oay, oaz = -ax, -ay, -az
    baba = bax * bax + bay * bay + baz * baz
    baoa = bax * oax + bay * oay + baz * oaz
    oaoa = oax * oax + oay * oay + oaz * oaz
    q[QG_A], q[QG_A + 1], q[QG_A + 2] = ax, ay, az
    q[QG_B], q[QG_B + 1], q[QG_B + 2] = p[C_B], p[C_B + 1], p[C_B + 2]
    q[QG_R] = r
    q[QG_BA], q[QG_BA + 1], q[QG_BA + 2] = bax, bay, baz
    q[QG_OA], q[QG_OA + 1], q[QG_OA + 2] = oax, oay, oaz
    q[QG_BABA] = baba
    q[QG_BAOA] = baoa
    q[QG_C] = baba * oaoa - baoa * baoa - r * r * baba
    q[QG_SA] = ax * ax + ay * ay + az * az - r * r             # end sphere at a
    q[QG_SB] = p[C_B] * p[C_B] + p[C_B + 1] * p[C_B + 1] + p[C_B + 2] * p[C_B + 2] - r * r  # end sphere at b
    q[QG_LEN] = np.sqrt(baba)
    q[QG_EPS] = 1e-18 * baba


@nb.njit(cache=True, nogil=True)
def _prepare_all(P):
    Q = np.empty((P.shape[0], NQ))
    for k in range(P.shape[0]):
        _prepare(P[k], Q[k])
    return Q


@nb.njit(cache=True, nogil=True, inline="always")
def _hitq_sphere(Q, k, dx, dy):
    cx, cy, cz, r = Q[k, QS_C], Q[k, QS_C + 1], Q[k, QS_C + 2], Q[k, QS_R]
    dd = dx * dx + dy * dy + 1.0
    b = dx * cx + dy * cy + cz
    h = b * b - dd * Q[k, QS_CC]
    if h < 0.0:
        return np.inf, 0.0, 0.0, 0.0
    t = (b - np.sqrt(h)) / dd
    if t <= 0.0:
        return np.inf, 0.0, 0.0, 0.0
    return t, (t * dx - cx) / r, (t * dy - cy) / r, (t - cz) / r


@nb.njit(cache=True, nogil=True, inline="always")
def _q_segment_body(Q, k, dx, dy):
    """`_hit_segment_body` of a prepared capsule or cylinder row Q[k] for the ray (dx, dy, 1):
    its axis b - a, baba, baoa, radius, bard, dd and the quadric terms a, b."""
    bax, bay, baz = Q[k, QG_BA], Q[k, QG_BA + 1], Q[k, QG_BA + 2]
    baba = Q[k, QG_BABA]
    baoa = Q[k, QG_BAOA]
    r = Q[k, QG_R]
    bard = bax * dx + bay * dy + baz
    rdoa = dx * Q[k, QG_OA] + dy * Q[k, QG_OA + 1] + Q[k, QG_OA + 2]
    dd = dx * dx + dy * dy + 1.0
    a = baba * dd - bard * bard
    b = baba * rdoa - baoa * bard
    return bax, bay, baz, baba, baoa, r, bard, dd, a, b


@nb.njit(cache=True, nogil=True, inline="always")
def _hitq_capsule(Q, k, dx, dy):
    bax, bay, baz, baba, baoa, r, bard, dd, a, b = _q_segment_body(Q, k, dx, dy)
    if a > Q[k, QG_EPS]:
        h = b * b - a * Q[k, QG_C]
        if h < 0.0:                 # misses the infinite cylinder, so both end spheres too
            return np.inf, 0.0, 0.0, 0.0
        t = (-b - np.sqrt(h)) / a
        y = baoa + t * bard
        if t > 0.0 and 0.0 < y < baba:
            kk = y / baba
            return (t, (t * dx - Q[k, QG_A] - bax * kk) / r, (t * dy - Q[k, QG_A + 1] - bay * kk) / r,
                    (t - Q[k, QG_A + 2] - baz * kk) / r)
    best = np.inf
    bnx = bny = bnz = 0.0
    for end in range(2):
        o = QG_A + 3 * end              # a, then b
        cx, cy, cz = Q[k, o], Q[k, o + 1], Q[k, o + 2]
        bb = dx * cx + dy * cy + cz
        h = bb * bb - dd * Q[k, QG_SA + end]
        if h >= 0.0:
            t = (bb - np.sqrt(h)) / dd
            if 0.0 < t < best:
                best = t
                bnx, bny, bnz = (t * dx - cx) / r, (t * dy - cy) / r, (t - cz) / r
    return best, bnx, bny, bnz


@nb.njit(cache=True, nogil=True, inline="always")
def _hitq_cylinder(Q, k, dx, dy):
    bax, bay, baz, baba, baoa, r, bard, dd, a, b = _q_segment_body(Q, k, dx, dy)
    c = Q[k, QG_C]
    hit, tin, t0, s0 = _cylinder_entry(a, b, c, Q[k, QG_EPS], bard, baoa, baba)
    if not hit:
        return np.inf, 0.0, 0.0, 0.0
    if s0 >= t0:  # entered through a cap
        ln = Q[k, QG_LEN]
        sgn = -1.0 if bard > 0.0 else 1.0
        return tin, sgn * bax / ln, sgn * bay / ln, sgn * baz / ln
    y = baoa + tin * bard
    kk = y / baba
    return (tin, (tin * dx - Q[k, QG_A] - bax * kk) / r, (tin * dy - Q[k, QG_A + 1] - bay * kk) / r,
            (tin - Q[k, QG_A + 2] - baz * kk) / r)


@nb.njit(cache=True, nogil=True, inline="always")
def _hitq_box(Q, k, dx, dy):
    tin = -np.inf
    tout = np.inf
    axis = -1
    sgn = 1.0
    for i in range(3):
        d = Q[k, QB_ROT + 3 * i] * dx + Q[k, QB_ROT + 3 * i + 1] * dy + Q[k, QB_ROT + 3 * i + 2]
        if abs(d) < 1e-300:
            if abs(Q[k, QB_O + i]) > Q[k, QB_HALF + i]:
                return np.inf, 0.0, 0.0, 0.0
            continue
        ta = Q[k, QB_LO + i] / d
        tb = Q[k, QB_HI + i] / d
        tin, tout, axis, sgn = _enter_slab(ta, tb, i, tin, tout, axis, sgn)
    if tin > tout or tin <= 0.0 or axis < 0:
        return np.inf, 0.0, 0.0, 0.0
    return tin, sgn * Q[k, QB_ROT + 3 * axis], sgn * Q[k, QB_ROT + 3 * axis + 1], sgn * Q[k, QB_ROT + 3 * axis + 2]


@nb.njit(cache=True, nogil=True, inline="always")
def _hitq(Q, k, dx, dy):
    """`_hit(P, k, dx, dy, 1.0)` from the prepared row Q[k] of P[k], bit for bit."""
    kind = int(Q[k, Q_TYPE])
    if kind == SPHERE:
        return _hitq_sphere(Q, k, dx, dy)
    if kind == CAPSULE:
        return _hitq_capsule(Q, k, dx, dy)
    if kind == CYLINDER:
        return _hitq_cylinder(Q, k, dx, dy)
    return _hitq_box(Q, k, dx, dy)


@nb.njit(cache=True, nogil=True, inline="always")
def _shade(P, k, dx, dy, dz, nx, ny, nz, lights, ambient):
    """Lambert + Blinn-Phong in linear RGB; lights rows are (direction to light xyz, intensity)."""
    dn = np.sqrt(dx * dx + dy * dy + dz * dz)
    vx, vy, vz = -dx / dn, -dy / dn, -dz / dn
    if nx * vx + ny * vy + nz * vz < 0.0:   # seen from inside (never for closed solids)
        nx, ny, nz = -nx, -ny, -nz
    diff = ambient
    spec = 0.0
    for i in range(lights.shape[0]):
        lx, ly, lz, li = lights[i, 0], lights[i, 1], lights[i, 2], lights[i, 3]
        ndl = nx * lx + ny * ly + nz * lz
        if ndl > 0.0:
            diff += li * ndl
            hx, hy, hz = lx + vx, ly + vy, lz + vz
            hn = np.sqrt(hx * hx + hy * hy + hz * hz)
            ndh = (nx * hx + ny * hy + nz * hz) / hn
            if ndh > 0.0:
                # Schlick's rational stand-in for ndh**n: no pow in the inner loop
                n = P[k, C_SHINE]
                spec += li * ndh / (n - n * ndh + ndh)
    ks = P[k, C_KS]
    return P[k, C_ALBEDO] * diff + ks * spec, P[k, C_ALBEDO + 1] * diff + ks * spec, P[k, C_ALBEDO + 2] * diff + ks * spec


ENC_N = 4096
# linear [0, 1] -> sRGB-ish 8 bit (gamma 2.2), and back; tables instead of pow per pixel
ENCODE = np.rint(255.0 * (np.arange(ENC_N + 1) / ENC_N) ** (1.0 / GAMMA)).astype(np.uint8)
DECODE = ((np.arange(256) / 255.0) ** GAMMA).astype(np.float64)


@nb.njit(cache=True, nogil=True, inline="always")
def _to_u8(x):
    if x <= 0.0:
        return ENCODE[0]
    if x >= 1.0:
        return ENCODE[ENC_N]
    return ENCODE[int(x * ENC_N + 0.5)]


@nb.njit(cache=True, nogil=True)
def _ray_jacobian(xn, yn, u, v):
    """d(xn, yn)/d(u, v) at a pixel centre: sub-pixel rays to first order (distortion included)."""
    h, w = xn.shape
    u1 = u + 1 if u + 1 < w else u - 1
    v1 = v + 1 if v + 1 < h else v - 1
    su = 1.0 if u1 > u else -1.0
    sv = 1.0 if v1 > v else -1.0
    return ((xn[v, u1] - xn[v, u]) * su, (yn[v, u1] - yn[v, u]) * su,
            (xn[v1, u] - xn[v, u]) * sv, (yn[v1, u] - yn[v, u]) * sv)


@nb.njit(cache=True, nogil=True)
def _inflated(p, delta):
    """A copy of primitive p grown by delta in every direction (a superset of the solid's
    Minkowski sum with a ball of radius delta): a pixel's centre ray hits it whenever any ray
    within delta (at the solid's depth) of the centre ray hits p."""
    q = p.copy()
    k = int(p[C_TYPE])
    if k == BOX:                          # box: half extents
        q[C_B] += delta
        q[C_B + 1] += delta
        q[C_B + 2] += delta
        return q
    q[C_R] += delta
    if k == CYLINDER:                          # flat cylinder: the caps move out along the axis
        ax, ay, az = p[C_B] - p[C_A], p[C_B + 1] - p[C_A + 1], p[C_B + 2] - p[C_A + 2]
        ln = np.sqrt(ax * ax + ay * ay + az * az)
        if ln > 0.0:
            ax, ay, az = ax / ln * delta, ay / ln * delta, az / ln * delta
            q[C_A] -= ax
            q[C_A + 1] -= ay
            q[C_A + 2] -= az
            q[C_B] += ax
            q[C_B + 1] += ay
            q[C_B + 2] += az
    return q


@nb.njit(cache=True, nogil=True)
def _near_z(p):
    """Smallest camera z of a primitive."""
    k = int(p[C_TYPE])
    if k == BOX:
        return p[C_A + 2] - (abs(p[C_ROT + 6]) * p[C_B] + abs(p[C_ROT + 7]) * p[C_B + 1] + abs(p[C_ROT + 8]) * p[C_B + 2])
    return min(p[C_A + 2], p[C_B + 2]) - p[C_R]


@nb.njit(cache=True, nogil=True)
def _far_z(p):
    """Largest camera z of a primitive (bounds the lateral reach of a pixel's rays there)."""
    k = int(p[C_TYPE])
    if k == BOX:
        return p[C_A + 2] + abs(p[C_ROT + 6]) * p[C_B] + abs(p[C_ROT + 7]) * p[C_B + 1] + abs(p[C_ROT + 8]) * p[C_B + 2]
    return max(p[C_A + 2], p[C_B + 2]) + p[C_R]


HULL_SIDES = 12            # rims of a flat cylinder as circumscribed polygons (`_cylinder_hull_px`)
HULL_PAD = 0.01            # px of slack round a hull for rounding (the errors are ~1e-10 px)


@nb.njit(cache=True, nogil=True)
def _stadium_radius_px(p, r, f):
    """`footprints`' bound on how far (px) the image of primitive p, taken with radius r about its
    axis (a box: its centre), lies from the projected axis, + HULL_PAD; inf where unknown."""
    ax, ay, az = p[C_A], p[C_A + 1], p[C_A + 2]
    if int(p[C_TYPE]) == BOX:
        bx, by, bz = ax, ay, az
    else:
        bx, by, bz = p[C_B], p[C_B + 1], p[C_B + 2]
    zmin = min(az, bz) - r
    if not zmin > 1e-4:
        return np.inf
    c = max(np.sqrt((ax / az) ** 2 + (ay / az) ** 2), np.sqrt((bx / bz) ** 2 + (by / bz) ** 2))
    return f * (r * np.sqrt(1.0 + c * c) / zmin) + HULL_PAD


@nb.njit(cache=True, nogil=True)
def _cylinder_hull_px(p, fx, fy, cx, cy, hx, hy):
    """Convex hull, in pixels, of the projected circumscribed HULL_SIDES-gons of a flat
    cylinder's two rims (a prism holding the solid, so its image holds the solid's image) into
    hx, hy (room for 4 * HULL_SIDES + 1); returns the number of hull vertices, 0 where some
    vertex is not in front of the camera. Monotone chain, counter-clockwise."""
    m = HULL_SIDES
    ax, ay, az = p[C_B] - p[C_A], p[C_B + 1] - p[C_A + 1], p[C_B + 2] - p[C_A + 2]
    ln = np.sqrt(ax * ax + ay * ay + az * az)
    if not ln > 0.0:
        return 0
    ax, ay, az = ax / ln, ay / ln, az / ln
    if abs(ax) < 0.9:                           # e1 = axis x ref, ref = x or y
        e1x, e1y, e1z = 0.0, az, -ay
    else:
        e1x, e1y, e1z = -az, 0.0, ax
    n1 = np.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / n1, e1y / n1, e1z / n1
    e2x, e2y, e2z = ay * e1z - az * e1y, az * e1x - ax * e1z, ax * e1y - ay * e1x
    rc_ = p[C_R] / np.cos(np.pi / m) * (1.0 + 1e-9)
    n = 2 * m
    px = np.empty(n)
    py = np.empty(n)
    for end in range(2):
        o = QG_A + 3 * end              # a, then b
        for i in range(m):
            th = i * (2.0 * np.pi / m)
            c, sn = np.cos(th) * rc_, np.sin(th) * rc_
            x = p[o] + c * e1x + sn * e2x
            y = p[o + 1] + c * e1y + sn * e2y
            z = p[o + 2] + c * e1z + sn * e2z
            if not z > 1e-4:
                return 0
            px[end * m + i] = fx * (x / z) + cx
            py[end * m + i] = fy * (y / z) + cy
    order = _lex_order(px, py)
    k = 0
    for j in range(n):                          # lower chain
        i = order[j]
        while k >= 2 and (hx[k - 1] - hx[k - 2]) * (py[i] - hy[k - 2]) - (hy[k - 1] - hy[k - 2]) * (px[i] - hx[k - 2]) <= 0.0:
            k -= 1
        hx[k], hy[k] = px[i], py[i]
        k += 1
    lo = k + 1
    for j in range(n - 2, -1, -1):              # upper chain
        i = order[j]
        while k >= lo and (hx[k - 1] - hx[k - 2]) * (py[i] - hy[k - 2]) - (hy[k - 1] - hy[k - 2]) * (px[i] - hx[k - 2]) <= 0.0:
            k -= 1
        hx[k], hy[k] = px[i], py[i]
        k += 1
    return k - 1                                # the last vertex repeats the first


@nb.njit(cache=True, nogil=True)
def _lex_order(px, py):
    """Indices sorting points by x, then y (insertion sort: a few dozen points)."""
    n = px.shape[0]
    order = np.arange(n)
    for i in range(1, n):
        j = i
        while j > 0 and (px[order[j - 1]] > px[order[j]]
                         or (px[order[j - 1]] == px[order[j]] and py[order[j - 1]] > py[order[j]])):
            order[j - 1], order[j] = order[j], order[j - 1]
            j -= 1
    return order


@nb.njit(cache=True, nogil=True)
def _hull_band(hx, hy, nh, y0, y1):
    """(x min, x max) of a convex polygon (nh vertices) within the band y0 <= y <= y1; min > max
    where the band misses it. The extremes lie on a vertex inside the band or where an edge
    crosses one of the band's lines."""
    lo = np.inf
    hi = -np.inf
    for i in range(nh):
        xa, ya = hx[i], hy[i]
        xb, yb = hx[(i + 1) % nh], hy[(i + 1) % nh]
        if y0 <= ya <= y1:
            lo = min(lo, xa)
            hi = max(hi, xa)
        if ya != yb:
            for yl in (y0, y1):
                if min(ya, yb) <= yl <= max(ya, yb):
                    x = xa + (yl - ya) * (xb - xa) / (yb - ya)
                    lo = min(lo, x)
                    hi = max(hi, x)
    return lo, hi


@nb.njit(cache=True, nogil=True)
def render_prims(prims, bbox, xn, yn, lights, ambient, vig,
                 rgb, zcol, zdep, pid, base_rgb, base_z, ss_hi, ss_lo, stats, reach, spans):
    """Draw `prims` over a base layer, z-tested, with supersampled boundary pixels.

    In/out: rgb (H,W,3) uint8 sRGB, zcol (H,W) colour z-buffer, zdep (H,W) depth-camera z-buffer,
    pid (H,W) int32 winning primitive index (< 0: base layer). Read-only: base_rgb/base_z, the
    layer underneath (for boundary supersamples that miss every primitive). Boundary pixels that an
    F_PRECISE primitive may cover get ss_hi^2 samples, others ss_lo^2. Returns nothing;
    stats (P, 5) gets per primitive: [visible coverage px, sum u, sum v, unoccluded px,
    boundary pixels it was a candidate for]. reach: an upper bound of how far (in normalised
    image coordinates) any point of a pixel lies from its centre (`pixel_reach`; negative: the
    same, but boundary candidates are not culled, for tests). spans (P, 6):
    each primitive's image inside a pixel-space stadium (`footprints`: segment ax ay bx by, radius;
    radius < 0: none known), so a row only visits the columns the solid can reach.
    """
    h, w = zcol.shape
    npr = prims.shape[0]
    cull = reach >= 0.0            # a negative reach: the same reach, every candidate kept (tests)
    reach = abs(reach)
    force = np.zeros((h, w), dtype=np.uint8)
    x0 = w
    y0 = h
    x1 = -1
    y1 = -1
    for k in range(npr):
        if bbox[k, 2] >= bbox[k, 0] and bbox[k, 3] >= bbox[k, 1]:
            x0 = min(x0, bbox[k, 0])
            y0 = min(y0, bbox[k, 1])
            x1 = max(x1, bbox[k, 2])
            y1 = max(y1, bbox[k, 3])
    if x1 < 0:
        return
    # boundary-pass tiles over the union box (one pixel wider): which ones hold a drawn pixel
    x0 = max(x0 - 1, 0)
    y0 = max(y0 - 1, 0)
    x1 = min(x1 + 1, w - 1)
    y1 = min(y1 + 1, h - 1)
    T = 8
    ntx = (x1 - x0) // T + 1
    nty = (y1 - y0) // T + 1
    drawn = np.zeros((nty + 2, ntx + 2), dtype=np.uint8)     # padded by one tile
    Q = _prepare_all(prims)
    Qf = np.empty((1, NQ))
    # where spans are known the grid is a pinhole's (xn = (u - cx) / fx): its intrinsics, for the
    # hulls of flat cylinders (a disk seen edge-on fills a small part of its stadium)
    fxp = (w - 1) / (xn[0, w - 1] - xn[0, 0]) if w > 1 else 1.0
    fyp = (h - 1) / (yn[h - 1, 0] - yn[0, 0]) if h > 1 else 1.0
    cxp = -xn[0, 0] * fxp
    cyp = -yn[0, 0] * fyp
    hx = np.empty(4 * HULL_SIDES + 1)
    hy = np.empty(4 * HULL_SIDES + 1)
    for k in range(npr):
        p = prims[k]
        flags = int(p[C_FLAGS])
        bu0, bv0, bu1, bv1 = bbox[k, 0], bbox[k, 1], bbox[k, 2], bbox[k, 3]
        if bu1 < bu0 or bv1 < bv0:
            continue
        thin = (flags & F_THIN) != 0
        r_main = p[C_R]                 # what a centre ray must reach: the solid, or its grown copy
        if thin:
            # a copy inflated by ~1 px marks the pixels a sub-pixel solid may touch
            fat = p.copy()
            # (grown by the reach of a pixel's sub-samples at its far depth: every pixel that a
            # sub-sample of the solid can touch, and no more)
            fat[C_R] = p[C_R] + reach * max(_far_z(p), 1e-3)
            _prepare(fat, Qf[0])
            r_main = fat[C_R]
        sax, say, sbx, sby, srad = spans[k, 0], spans[k, 1], spans[k, 2], spans[k, 3], spans[k, 4]
        if srad >= 0.0:
            # the stadium holds the image with a pixel to spare (and thin solids grown by one);
            # centre rays only need the image of what they test: the same bound, for r_main
            srad = min(srad, _stadium_radius_px(p, r_main, max(fxp, fyp)))
        nh = 0
        if srad >= 0.0 and int(p[C_TYPE]) == CYLINDER and not thin and w > 1 and h > 1:
            nh = _cylinder_hull_px(p, fxp, fyp, cxp, cyp, hx, hy)
        for v in range(bv0, bv1 + 1):
            cu0, cu1 = bu0, bu1
            if srad >= 0.0:
                # columns of row v within srad of the segment: its part with |y - v| <= srad
                s0, s1 = 0.0, 1.0
                dyy = sby - say
                if abs(dyy) > 1e-12:
                    s0 = (v - srad - say) / dyy
                    s1 = (v + srad - say) / dyy
                    if s0 > s1:
                        s0, s1 = s1, s0
                    s0 = max(s0, 0.0)
                    s1 = min(s1, 1.0)
                elif abs(v - say) > srad:
                    continue
                if s0 > s1:
                    continue
                xa = sax + s0 * (sbx - sax)
                xb = sax + s1 * (sbx - sax)
                cu0 = max(bu0, int(np.floor(min(xa, xb) - srad)))
                cu1 = min(bu1, int(np.ceil(max(xa, xb) + srad)))
            if nh > 0:
                # a pixel whose centre ray hits the solid projects into the solid's image, inside
                # the hull (to ~1e-10 px): the hull's extent on the row, in a band of +-HULL_PAD
                lo_x, hi_x = _hull_band(hx, hy, nh, v - HULL_PAD, v + HULL_PAD)
                if lo_x > hi_x:
                    continue
                cu0 = max(cu0, int(np.floor(lo_x - HULL_PAD)))
                cu1 = min(cu1, int(np.ceil(hi_x + HULL_PAD)))
                if cu1 < cu0:
                    continue
            for u in range(cu0, cu1 + 1):
                dx = xn[v, u]
                dy = yn[v, u]
                if thin:
                    tf, _a, _b, _c = _hitq(Qf, 0, dx, dy)
                    if tf == np.inf:           # the grown copy holds the solid: a miss of both
                        continue
                    force[v, u] = 1
                    drawn[(v - y0) // T + 1, (u - x0) // T + 1] = 1
                t, nx, ny, nz = _hitq(Q, k, dx, dy)
                if t == np.inf:
                    continue
                stats[k, 3] += 1.0
                if flags & F_DEPTH and t < zdep[v, u]:
                    zdep[v, u] = t
                if t < zcol[v, u]:
                    zcol[v, u] = t
                    pid[v, u] = k
                    drawn[(v - y0) // T + 1, (u - x0) // T + 1] = 1
                    r, g, b = _shade(prims, k, dx, dy, 1.0, nx, ny, nz, lights, ambient)
                    s = vig[v, u]
                    rgb[v, u, 0] = _to_u8(r * s)
                    rgb[v, u, 1] = _to_u8(g * s)
                    rgb[v, u, 2] = _to_u8(b * s)
    if ss_hi <= 0:
        return
    # boundary pass: pixels whose 8-neighbourhood mixes primitives get ss x ss samples
    cand = np.empty(npr, dtype=np.int64)
    # Candidates of a boundary pixel: primitives whose bounding box holds it (binned into TxT
    # tiles, so a pixel looks at a few, not all) and whose copy grown by the pixel's reach
    # (half its footprint at the primitive's far depth) the centre ray hits: the others cannot
    # be hit by any of its sub-samples, so they are not tested ss*ss times.
    grown = np.empty_like(prims)
    Qg = np.empty((npr, NQ))
    always = np.zeros(npr, dtype=np.bool_)
    nearz = np.empty(npr)
    for k in range(npr):
        nearz[k] = _near_z(prims[k])
        grown[k] = _inflated(prims[k], reach * max(_far_z(prims[k]), 0.0) + 1e-9)
        _prepare(grown[k], Qg[k])
        # a grown copy reaching the camera has no entry point in front of it: keep it always
        always[k] = not (cull and _near_z(grown[k]) > 1e-6)
    tcount = np.zeros(ntx * nty + 1, dtype=np.int64)
    for k in range(npr):
        if bbox[k, 2] < bbox[k, 0] or bbox[k, 3] < bbox[k, 1]:
            continue
        for ty in range((max(bbox[k, 1], y0) - y0) // T, (min(bbox[k, 3], y1) - y0) // T + 1):
            for tx in range((max(bbox[k, 0], x0) - x0) // T, (min(bbox[k, 2], x1) - x0) // T + 1):
                tcount[ty * ntx + tx + 1] += 1
    for i in range(ntx * nty):
        tcount[i + 1] += tcount[i]
    tlist = np.empty(tcount[ntx * nty], dtype=np.int64)
    tfill = tcount[:-1].copy()
    for k in range(npr):
        if bbox[k, 2] < bbox[k, 0] or bbox[k, 3] < bbox[k, 1]:
            continue
        for ty in range((max(bbox[k, 1], y0) - y0) // T, (min(bbox[k, 3], y1) - y0) // T + 1):
            for tx in range((max(bbox[k, 0], x0) - x0) // T, (min(bbox[k, 2], x1) - x0) // T + 1):
                tlist[tfill[ty * ntx + tx]] = k
                tfill[ty * ntx + tx] += 1
    # a boundary pixel is drawn or beside a drawn one: only tiles with a drawn pixel in them or
    # in a neighbouring tile are looked at (and they lie in some primitive's box)
    for ty in range(nty):
        for tx in range(ntx):
            tile0 = ty * ntx + tx
            if tcount[tile0] == tcount[tile0 + 1]:
                continue
            near = 0
            for a in range(3):
                for b in range(3):
                    near += drawn[ty + a, tx + b]
            if near == 0:
                continue
            for v in range(y0 + ty * T, min(y0 + ty * T + T, y1 + 1)):
                for u in range(x0 + tx * T, min(x0 + tx * T + T, x1 + 1)):
                    me = pid[v, u]
                    edge = force[v, u] == 1
                    if not edge:
                        # 4-neighbours across a silhouette: another solid, or the same kind of solid
                        # at a different depth (joints between backbone segments are not edges)
                        zm = zcol[v, u]
                        lm = prims[me, 14] if me >= 0 else -1.0
                        for nb_i in range(4):
                            vv = v + (nb_i == 1) - (nb_i == 0)
                            uu = u + (nb_i == 3) - (nb_i == 2)
                            if vv < 0 or vv >= h or uu < 0 or uu >= w:
                                continue
                            o = pid[vv, uu]
                            if o == me or (o < 0 and me < 0):
                                continue
                            lo = prims[o, C_LABEL] if o >= 0 else -2.0
                            if lo != lm or abs(zcol[vv, uu] - zm) > 0.002:
                                edge = True
                                break
                    if not edge:
                        if me >= 0:
                            stats[me, 0] += 1.0
                            stats[me, 1] += u
                            stats[me, 2] += v
                        continue
                    nc = 0
                    precise = False
                    tile = ((v - y0) // T) * ntx + (u - x0) // T
                    for ti in range(tcount[tile], tcount[tile + 1]):
                        k = tlist[ti]
                        if bbox[k, 0] <= u <= bbox[k, 2] and bbox[k, 1] <= v <= bbox[k, 3]:
                            stats[k, 4] += 1.0
                            sr = spans[k, 5] if cull else -1.0
                            if sr >= 0.0:
                                # cheap first: the pixel centre within the solid's stadium
                                ex = spans[k, 2] - spans[k, 0]
                                ey = spans[k, 3] - spans[k, 1]
                                qx = u - spans[k, 0]
                                qy = v - spans[k, 1]
                                ee = ex * ex + ey * ey
                                f = 0.0
                                if ee > 1e-12:
                                    f = min(max((qx * ex + qy * ey) / ee, 0.0), 1.0)
                                qx -= f * ex
                                qy -= f * ey
                                if qx * qx + qy * qy > sr * sr:
                                    continue
                            tg = 0.0
                            # spheres and capsules: the stadium is as tight as the grown solid
                            if not always[k] and (sr < 0.0 or prims[k, C_TYPE] >= CYLINDER):
                                tg, _a, _b, _c = _hitq(Qg, k, xn[v, u], yn[v, u])
                            if tg < np.inf:
                                # keep candidates nearest first (insertion; lists are short)
                                j = nc
                                while j > 0 and nearz[cand[j - 1]] > nearz[k]:
                                    cand[j] = cand[j - 1]
                                    j -= 1
                                cand[j] = k
                                nc += 1
                                if int(prims[k, C_FLAGS]) & F_PRECISE:      # a marker may cover part of this pixel
                                    precise = True
                    ss = ss_hi if precise else ss_lo
                    inv = 1.0 / (ss * ss)
                    zb = base_z[v, u]
                    br = DECODE[base_rgb[v, u, 0]]
                    bg = DECODE[base_rgb[v, u, 1]]
                    bb = DECODE[base_rgb[v, u, 2]]
                    s = vig[v, u]
                    ar = 0.0
                    ag = 0.0
                    ab = 0.0
                    dxu, dyu, dxv, dyv = _ray_jacobian(xn, yn, u, v)
                    x00 = xn[v, u]
                    y00 = yn[v, u]
                    for i in range(ss):
                        fv = (i + 0.5) / ss - 0.5
                        for j in range(ss):
                            fu = (j + 0.5) / ss - 0.5
                            dx = x00 + fu * dxu + fv * dxv
                            dy = y00 + fu * dyu + fv * dyv
                            best = zb
                            bk = -1
                            bnx = bny = bnz = 0.0
                            for c in range(nc):
                                k = cand[c]
                                if nearz[k] > best:      # this and the rest lie behind the hit
                                    break
                                t, nx, ny, nz = _hitq(Q, k, dx, dy)
                                if t < best or (t == best and bk >= 0 and k < bk):   # ties: lowest index
                                    best = t
                                    bk = k
                                    bnx, bny, bnz = nx, ny, nz
                            if bk < 0:
                                ar += br
                                ag += bg
                                ab += bb
                            else:
                                r, g, b = _shade(prims, bk, dx, dy, 1.0, bnx, bny, bnz, lights, ambient)
                                ar += r * s
                                ag += g * s
                                ab += b * s
                                stats[bk, 0] += inv
                                stats[bk, 1] += (u + fu) * inv
                                stats[bk, 2] += (v + fv) * inv
                    rgb[v, u, 0] = _to_u8(ar * inv)
                    rgb[v, u, 1] = _to_u8(ag * inv)
                    rgb[v, u, 2] = _to_u8(ab * inv)


def pixel_reach(xn: np.ndarray, yn: np.ndarray) -> float:
    """Upper bound over the image of the distance, in normalised coordinates, from a pixel's
    centre to any point of the pixel (half its footprint's two sides), with 5 % to spare."""
    du = np.hypot(np.diff(xn, axis=1), np.diff(yn, axis=1)).max() if xn.shape[1] > 1 else 0.0
    dv = np.hypot(np.diff(xn, axis=0), np.diff(yn, axis=0)).max() if xn.shape[0] > 1 else 0.0
    return float(0.5 * (du + dv) * 1.05)


def footprints(prims: np.ndarray, fx: float, fy: float, cx: float, cy: float, thin_px: float = 1.0,
               reach_px: float = 0.75) -> np.ndarray:
    """(P, 6) pixel-space stadiums (segment a, b, radius for the main pass, radius for boundary
    candidates) holding each camera-frame primitive's image, for an undistorted pinhole camera;
    radii -1 where unknown (behind or at the camera).

    A point P = S + r n (|n| <= 1) of a capsule about axis point S projects to S' + r M n / P_z,
    M = [[1, 0, -S'x], [0, 1, -S'y]], |M| = sqrt(1 + |S'|^2): within r sqrt(1 + |S'|^2) / (S_z - r)
    of S' (normalised coordinates), and S' runs along the projected axis (lines stay lines).
    Cylinders lie inside their capsule, boxes inside their bounding sphere. Thin solids are grown
    by the ~1 px their forced supersampling looks at (`thin_px`), and every radius by 1 px. The
    candidate radius adds only the reach of a pixel's sub-samples (`reach_px`) to the solid's."""
    n = len(prims)
    out = np.full((n, 6), -1.0)
    if n == 0:
        return out
    is_box = prims[:, C_TYPE] == BOX
    a = prims[:, C_A:C_A + 3]
    b = np.where(is_box[:, None], a, prims[:, C_B:C_B + 3])
    r0 = prims[:, C_R].copy()
    thin = (prims[:, C_FLAGS].astype(np.int64) & F_THIN) != 0
    zmax = np.maximum(a[:, 2], b[:, 2])
    r = np.where(thin, r0 + thin_px * 1.01 * zmax / min(fx, fy), r0)
    zmin = np.minimum(a[:, 2], b[:, 2]) - r
    ok = zmin > 1e-4
    with np.errstate(divide="ignore", invalid="ignore"):
        an = a[:, :2] / a[:, 2:3]
        bn = b[:, :2] / b[:, 2:3]
        c = np.maximum(np.linalg.norm(an, axis=1), np.linalg.norm(bn, axis=1))
        k = np.sqrt(1 + c * c)
        rho = r * k / zmin
        rho0 = r0 * k / (np.minimum(a[:, 2], b[:, 2]) - r0)
    out[:, 0] = fx * an[:, 0] + cx
    out[:, 1] = fy * an[:, 1] + cy
    out[:, 2] = fx * bn[:, 0] + cx
    out[:, 3] = fy * bn[:, 1] + cy
    out[:, 4] = max(fx, fy) * rho + 1.0
    out[:, 5] = max(fx, fy) * rho0 + reach_px + 1e-6
    ok &= np.isfinite(out).all(axis=1)
    out[~ok] = -1.0
    return np.ascontiguousarray(out)


@nb.njit(cache=True, nogil=True)
def stadium_boxes(prims, fx, fy, cx, cy, thin_px, reach_px, w, h):
    """`footprints` and the pixel boxes of `Renderer.boxes_and_spans` in one compiled pass, the
    same operations in the same order per row (bit-identical, tests/sim/test_sim_render_speed.py).
    Returns (spans (P, 6), boxes (P, 4) int64, ok (P,)): rows not ok (at or behind the camera)
    have spans -1 and need `Renderer.bboxes`."""
    n = prims.shape[0]
    out = np.full((n, 6), -1.0)
    bb = np.empty((n, 4), np.int64)
    good = np.zeros(n, np.bool_)
    fmin = min(fx, fy)
    fmax = max(fx, fy)
    for i in range(n):
        is_box = prims[i, C_TYPE] == BOX
        ax, ay, az = prims[i, C_A], prims[i, C_A + 1], prims[i, C_A + 2]
        if is_box:
            bx, by, bz = ax, ay, az
        else:
            bx, by, bz = prims[i, C_B], prims[i, C_B + 1], prims[i, C_B + 2]
        r0 = prims[i, C_R]
        thin = (np.int64(prims[i, C_FLAGS]) & F_THIN) != 0
        zmax = max(az, bz)
        r = r0 + thin_px * 1.01 * zmax / fmin if thin else r0
        zmin = min(az, bz) - r
        anx, any_ = ax / az, ay / az
        bnx, bny = bx / bz, by / bz
        c = max(np.sqrt(anx * anx + any_ * any_), np.sqrt(bnx * bnx + bny * bny))
        k = np.sqrt(1 + c * c)
        rho = r * k / zmin
        rho0 = r0 * k / (min(az, bz) - r0)
        o0 = fx * anx + cx
        o1 = fy * any_ + cy
        o2 = fx * bnx + cx
        o3 = fy * bny + cy
        o4 = fmax * rho + 1.0
        o5 = fmax * rho0 + reach_px + 1e-6
        if not (zmin > 1e-4 and np.isfinite(o0) and np.isfinite(o1) and np.isfinite(o2)
                and np.isfinite(o3) and np.isfinite(o4) and np.isfinite(o5)):
            continue
        good[i] = True
        out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4], out[i, 5] = o0, o1, o2, o3, o4, o5
        rr = o4 + 2.0                                  # the 2 px margin of `Renderer.bboxes`
        lo_u = np.floor(min(o0, o2) - rr)
        hi_u = np.ceil(max(o0, o2) + rr)
        lo_v = np.floor(min(o1, o3) - rr)
        hi_v = np.ceil(max(o1, o3) + rr)
        if hi_u < 0 or lo_u > w - 1 or hi_v < 0 or lo_v > h - 1:
            bb[i, 0], bb[i, 1], bb[i, 2], bb[i, 3] = 1, 1, 0, 0      # empty
            continue
        bb[i, 0] = np.int64(min(max(lo_u, 0.0), w - 1.0))
        bb[i, 1] = np.int64(min(max(lo_v, 0.0), h - 1.0))
        bb[i, 2] = np.int64(min(max(hi_u, 0.0), w - 1.0))
        bb[i, 3] = np.int64(min(max(hi_v, 0.0), h - 1.0))
    return out, bb, good


def empty_prims(n: int = 0) -> np.ndarray:
    return np.zeros((n, NCOL), dtype=np.float64)


# --- primitive rows (numpy, any frame) ----------------------------------------------------------
def _row(kind, a, b, r, albedo, ks, shine, flags, label) -> np.ndarray:
    row = np.zeros(NCOL)
    row[C_TYPE] = kind
    row[C_A:C_A + 3] = a
    row[C_B:C_B + 3] = b
    row[C_R] = r
    row[C_ALBEDO:C_ALBEDO + 3] = albedo
    row[C_KS], row[C_SHINE], row[C_FLAGS], row[C_LABEL] = ks, shine, flags, label
    row[C_ROT:C_ROT + 9] = np.eye(3).ravel()
    return row


def sphere(c, r, albedo, label, ks=0.05, shine=20.0, flags=F_DEPTH) -> np.ndarray:
    return _row(SPHERE, c, c, r, albedo, ks, shine, flags, label)


def capsule(a, b, r, albedo, label, ks=0.05, shine=20.0, flags=F_DEPTH) -> np.ndarray:
    return _row(CAPSULE, a, b, r, albedo, ks, shine, flags, label)


def cylinder(a, b, r, albedo, label, ks=0.05, shine=20.0, flags=F_DEPTH) -> np.ndarray:
    return _row(CYLINDER, a, b, r, albedo, ks, shine, flags, label)


def box(centre, half, R, albedo, label, ks=0.05, shine=20.0, flags=F_DEPTH) -> np.ndarray:
    row = _row(BOX, centre, half, 0.0, albedo, ks, shine, flags, label)
    row[C_ROT:C_ROT + 9] = np.asarray(R, float).ravel()
    row[C_R] = float(np.linalg.norm(half))
    return row


def transform_prims(prims: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Rows in frame B -> rows in frame A, for A_T_B = T."""
    out = prims.copy()
    R, t = T[:3, :3], T[:3, 3]
    out[:, C_A:C_A + 3] = prims[:, C_A:C_A + 3] @ R.T + t
    is_box = prims[:, C_TYPE] == BOX
    seg = ~is_box
    out[seg, C_B:C_B + 3] = prims[seg, C_B:C_B + 3] @ R.T + t
    if is_box.any():
        rots = prims[is_box, C_ROT:C_ROT + 9].reshape(-1, 3, 3)
        out[is_box, C_ROT:C_ROT + 9] = np.einsum("ij,njk->nik", R, rots).reshape(-1, 9)
    return out


def aabb(prims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (P,3), (P,3) of each primitive in its own frame."""
    a = prims[:, C_A:C_A + 3]
    b = prims[:, C_B:C_B + 3]
    r = prims[:, C_R:C_R + 1]
    lo = np.minimum(a, b) - r
    hi = np.maximum(a, b) + r
    is_box = prims[:, C_TYPE] == BOX
    if is_box.any():
        R = prims[is_box, C_ROT:C_ROT + 9].reshape(-1, 3, 3)
        ext = np.einsum("nij,nj->ni", np.abs(R), b[is_box])
        lo[is_box] = a[is_box] - ext
        hi[is_box] = a[is_box] + ext
    return lo, hi


def rows(kind: int, a, b, r, albedo, label, ks=0.05, shine=20.0, flags=F_DEPTH) -> np.ndarray:
    """Many primitives of one kind at once: a, b (n, 3); r, label scalars or (n,)."""
    a = np.atleast_2d(np.asarray(a, float))
    n = len(a)
    out = np.zeros((n, NCOL))
    out[:, C_TYPE] = kind
    out[:, C_A:C_A + 3] = a
    out[:, C_B:C_B + 3] = np.broadcast_to(np.asarray(b, float), (n, 3))
    out[:, C_R] = r
    out[:, C_ALBEDO:C_ALBEDO + 3] = np.broadcast_to(np.asarray(albedo, float), (n, 3))
    out[:, C_KS], out[:, C_SHINE], out[:, C_FLAGS], out[:, C_LABEL] = ks, shine, flags, label
    out[:, C_ROT:C_ROT + 9] = np.eye(3).ravel()
    return out
