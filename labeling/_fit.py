"""Numba kernels of the silhouette fit (small arrays, many frames: Python overhead would dominate)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _basis(d):
    if abs(d[1]) < 0.9:
        a = np.array([0.0, 1.0, 0.0])
    else:
        a = np.array([1.0, 0.0, 0.0])
    e1 = np.array([d[1] * a[2] - d[2] * a[1], d[2] * a[0] - d[0] * a[2], d[0] * a[1] - d[1] * a[0]])
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([d[1] * e1[2] - d[2] * e1[1], d[2] * e1[0] - d[0] * e1[2], d[0] * e1[1] - d[1] * e1[0]])
    return e1, e2


@njit(cache=True)
def _gnomonic(rays, d, e1, e2):
    n = rays.shape[0]
    x = np.empty(n)
    y = np.empty(n)
    for i in range(n):
        w = rays[i, 0] * d[0] + rays[i, 1] * d[1] + rays[i, 2] * d[2]
        x[i] = (rays[i, 0] * e1[0] + rays[i, 1] * e1[1] + rays[i, 2] * e1[2]) / w
        y[i] = (rays[i, 0] * e2[0] + rays[i, 1] * e2[1] + rays[i, 2] * e2[2]) / w
    return x, y


@njit(cache=True)
def _kasa(x, y, keep):
    # normal equations of [x y 1] s = x^2 + y^2
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for i in range(x.size):
        if not keep[i]:
            continue
        v0, v1 = x[i], y[i]
        rhs = v0 * v0 + v1 * v1
        A[0, 0] += v0 * v0; A[0, 1] += v0 * v1; A[0, 2] += v0
        A[1, 1] += v1 * v1; A[1, 2] += v1; A[2, 2] += 1.0
        b[0] += v0 * rhs; b[1] += v1 * rhs; b[2] += rhs
    A[1, 0] = A[0, 1]; A[2, 0] = A[0, 2]; A[2, 1] = A[1, 2]
    s = np.linalg.solve(A, b)
    cx, cy = s[0] / 2, s[1] / 2
    r2 = s[2] + cx * cx + cy * cy
    return cx, cy, np.sqrt(max(r2, 1e-18))


@njit(cache=True)
def _refine(x, y, keep, cx, cy, r, fixed, iters):
    for _ in range(iters):
        nf = 2 if fixed else 3
        A = np.zeros((3, 3))
        g = np.zeros(3)
        for i in range(x.size):
            if not keep[i]:
                continue
            dx, dy = x[i] - cx, y[i] - cy
            rho = np.sqrt(dx * dx + dy * dy) + 1e-18
            j0, j1, j2 = -dx / rho, -dy / rho, -1.0
            res = rho - r
            A[0, 0] += j0 * j0; A[0, 1] += j0 * j1; A[0, 2] += j0 * j2
            A[1, 1] += j1 * j1; A[1, 2] += j1 * j2; A[2, 2] += j2 * j2
            g[0] -= j0 * res; g[1] -= j1 * res; g[2] -= j2 * res
        A[1, 0] = A[0, 1]; A[2, 0] = A[0, 2]; A[2, 1] = A[1, 2]
        if nf == 2:
            det = A[0, 0] * A[1, 1] - A[0, 1] * A[0, 1]
            if abs(det) < 1e-30:
                break
            s0 = (A[1, 1] * g[0] - A[0, 1] * g[1]) / det
            s1 = (A[0, 0] * g[1] - A[0, 1] * g[0]) / det
            s2 = 0.0
        else:
            if abs(np.linalg.det(A)) < 1e-30:
                break
            s = np.linalg.solve(A, g)
            s0, s1, s2 = s[0], s[1], s[2]
        cx += s0; cy += s1; r += s2
        if max(abs(s0), abs(s1), abs(s2)) < 1e-10:
            break
    return cx, cy, r


@njit(cache=True)
def _coverage(x, y, keep, cx, cy):
    bins = np.zeros(36, dtype=np.bool_)
    for i in range(x.size):
        if keep[i]:
            a = np.arctan2(y[i] - cy, x[i] - cx)
            k = int((a + np.pi) / (2 * np.pi) * 36) % 36
            bins[k] = True
    return bins.sum() / 36.0


@njit(cache=True)
def _ransac_fixed(x, y, r, tol):
    """Centre of a circle of known radius r through the visible arc of a partly hidden outline:
    every pair of points gives two candidate centres; the best has most points on the circle
    and none outside it (occluder edges lie inside the true circle, never outside)."""
    n = x.size
    best, bx, by = -1e18, 0.0, 0.0
    step = max(1, n // 24)
    for i in range(0, n, step):
        for j in range(i + 1, n, step):
            dx, dy = x[j] - x[i], y[j] - y[i]
            d2 = dx * dx + dy * dy
            if d2 < 1e-20 or d2 > 4 * r * r:
                continue
            h = np.sqrt(max(r * r - d2 / 4, 0.0) / d2)
            mx, my = 0.5 * (x[i] + x[j]), 0.5 * (y[i] + y[j])
            for sgn in (-1.0, 1.0):
                cx, cy = mx - sgn * h * dy, my + sgn * h * dx
                score = 0.0
                for k in range(n):
                    res = np.sqrt((x[k] - cx) ** 2 + (y[k] - cy) ** 2) - r
                    if abs(res) <= tol:
                        score += 1.0
                    elif res > tol:
                        score -= 3.0
                if score > best:
                    best, bx, by = score, cx, cy
    return bx, by, best


@njit(cache=True)
def fit_cone(rays, f, inner_tol, outer_tol, expected_tan, min_cov_free):
    """Robust fit of a circular cone (a sphere's silhouette) to unit contour rays.

    Returns (ok, d[3], tan_alpha, coverage, rms_px, fixed)."""
    n = rays.shape[0]
    d = np.zeros(3)
    if n < 6:
        return False, d, 0.0, 0.0, 0.0, False
    for i in range(n):
        d += rays[i]
    d /= np.sqrt(d @ d)
    keep = np.ones(n, dtype=np.bool_)
    fixed = False
    r = 0.0
    for it in range(4):
        e1, e2 = _basis(d)
        x, y = _gnomonic(rays, d, e1, e2)
        if keep.sum() < (4 if fixed else 6):
            return False, d, 0.0, 0.0, 0.0, False
        cx, cy = 0.0, 0.0
        if it == 0:
            cx, cy, r = _kasa(x, y, keep)
        use_fixed = False
        if expected_tan > 0:
            if it == 0 or _coverage(x, y, keep, cx, cy) < min_cov_free:
                use_fixed = True
                fixed = True
                r = expected_tan
                if it == 0:
                    cx, cy, _ = _ransac_fixed(x, y, r, inner_tol / f)
                    for i in range(n):
                        res = (np.sqrt((x[i] - cx) ** 2 + (y[i] - cy) ** 2) - r) * f
                        keep[i] = res > -inner_tol and res < outer_tol
                    if keep.sum() < 4:
                        return False, d, 0.0, 0.0, 0.0, False
        cx, cy, r = _refine(x, y, keep, cx, cy, r, use_fixed, 4 if it == 0 else 2)
        for i in range(n):
            res = (np.sqrt((x[i] - cx) ** 2 + (y[i] - cy) ** 2) - r) * f
            keep[i] = res > -inner_tol and res < outer_tol
        d = d + cx * e1 + cy * e2
        d /= np.sqrt(d @ d)
    e1, e2 = _basis(d)
    x, y = _gnomonic(rays, d, e1, e2)
    ss = 0.0
    m = 0
    for i in range(n):
        res = (np.sqrt(x[i] ** 2 + y[i] ** 2) - r) * f
        keep[i] = res > -inner_tol and res < outer_tol
        if keep[i]:
            ss += res * res
            m += 1
    if m < (4 if fixed else 6):
        return False, d, 0.0, 0.0, 0.0, False
    cov = _coverage(x, y, keep, 0.0, 0.0)
    return True, d, r, cov, np.sqrt(ss / m), fixed


@njit(cache=True)
def lut_mask(rgb, lut, stride, shift, bits):
    """uint8 mask of rgb[::stride, ::stride] through the colour table (see labeling.colour)."""
    H = (rgb.shape[0] + stride - 1) // stride
    W = (rgb.shape[1] + stride - 1) // stride
    out = np.empty((H, W), dtype=np.uint8)
    for i in range(H):
        for j in range(W):
            r = rgb[i * stride, j * stride, 0] >> shift
            g = rgb[i * stride, j * stride, 1] >> shift
            b = rgb[i * stride, j * stride, 2] >> shift
            out[i, j] = lut[(np.int64(r) << (2 * bits)) | (np.int64(g) << bits) | np.int64(b)]
    return out


def warm_up() -> None:
    """Load (or compile) the kernels now, so the first frame's timing is not a compile."""
    rays = np.zeros((8, 3))
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    rays[:, 0], rays[:, 1], rays[:, 2] = 0.01 * np.cos(a), 0.01 * np.sin(a), 1.0
    rays /= np.sqrt((rays ** 2).sum(axis=1))[:, None]
    fit_cone(rays, 600.0, 0.9, 1.6, -1.0, 0.5)
    lut_mask(np.zeros((4, 4, 3), np.uint8), np.zeros(1 << 21, np.uint8), 2, 1, 7)
    centre_ranges(rays, np.full(8, 3000.0), 1e-4, 0.0, np.array([0.0, 0.0, 1.0]), 0.003, 0.99, 4, 2.5)
    blob_depth(np.ones((4, 4), np.uint16), np.arange(4), np.arange(4))
    # the argument types frames bring: an ROI slice of the decoded image (non-contiguous), and
    # depth parsed in place from the recording (read-only) or made in memory (writable)
    img = np.zeros((10, 10, 3), np.uint8)
    for roi in (img, img[1:9, 1:9]):
        refine_edges(roi, np.full(2, 4.0), np.array([4.0, 5.0]), 4.0, 4.0, 2.0, 0.5, 10.0, 0.5)
    edge_rays(np.zeros((4, 4, 2), np.float32), np.array([1.5]), np.array([1.5]))
    ro = np.frombuffer(bytes(32), dtype="<u2").reshape(4, 4)
    for depth in (np.ones((4, 4), np.uint16), ro, ro[:, :3]):
        occluder_edges(np.arange(3), np.arange(3), depth, 1e-4, 0.0, 0.3, 2.0, 0.001)


@njit(cache=True)
def centre_ranges(rays, raw, scale, bias, d, radius, cos_core, min_px, trim):
    """Per-pixel closed-form sphere-centre ranges along d, robustly combined.

    rays: (N, 3) unit rays of the blob's pixels; raw: (N,) raw depth (0 invalid).
    Returns (ok, range, n_used, n_valid, spread)."""
    n = rays.shape[0]
    t = np.empty(n)
    core = np.empty(n, dtype=np.bool_)
    m = 0
    n_valid = 0
    for i in range(n):
        if raw[i] == 0:
            continue
        n_valid += 1
        z = raw[i] * scale - bias
        px, py, pz = rays[i, 0] * z / rays[i, 2], rays[i, 1] * z / rays[i, 2], z
        b = px * d[0] + py * d[1] + pz * d[2]
        perp2 = max(px * px + py * py + pz * pz - b * b, 0.0)
        t[m] = b + np.sqrt(max(radius * radius - perp2, 0.0))
        core[m] = rays[i, 0] * d[0] + rays[i, 1] * d[1] + rays[i, 2] * d[2] >= cos_core
        m += 1
    if m < min_px:
        return False, np.nan, m, n_valid, np.nan
    tt = t[:m]
    if core[:m].sum() >= min_px:
        tt = tt[core[:m]]
    med = np.median(tt)
    mad = 1.4826 * np.median(np.abs(tt - med))
    sig = max(mad, 1e-5)
    s = 0.0
    s2 = 0.0
    k = 0
    for v in tt:
        if abs(v - med) <= trim * sig:
            s += v
            s2 += v * v
            k += 1
    if k == 0:
        return False, med, 0, n_valid, sig
    mean = s / k
    var = max(s2 / k - mean * mean, 0.0)
    return k >= min_px, mean, k, n_valid, np.sqrt(var) if k > 1 else sig


@njit(cache=True)
def blob_depth(raw, ys, xs):
    """Median raw depth over the blob's valid pixels (0 if fewer than 3)."""
    vals = np.empty(xs.size)
    m = 0
    for i in range(xs.size):
        v = raw[ys[i], xs[i]]
        if v > 0:
            vals[m] = v
            m += 1
    if m < 3:
        return 0.0
    return np.median(vals[:m])


@njit(cache=True)
def _chroma(img, i, j):
    a, b, c = np.float64(img[i, j, 0]), np.float64(img[i, j, 1]), np.float64(img[i, j, 2])
    return max(a, b, c) - min(a, b, c)


@njit(cache=True)
def _bilinear(img, x, y):
    """Chroma (max - min channel) of an HxWx3 uint8 image at a sub-pixel position."""
    H, W = img.shape[0], img.shape[1]
    if x < 0.0:
        x = 0.0
    if y < 0.0:
        y = 0.0
    if x > W - 1.001:
        x = W - 1.001
    if y > H - 1.001:
        y = H - 1.001
    i, j = int(y), int(x)
    fy, fx = y - i, x - j
    return ((1 - fy) * ((1 - fx) * _chroma(img, i, j) + fx * _chroma(img, i, j + 1))
            + fy * ((1 - fx) * _chroma(img, i + 1, j) + fx * _chroma(img, i + 1, j + 1)))


@njit(cache=True)
def edge_rays(rays_xy, ox, oy):
    """Unit rays at sub-pixel positions, bilinear in the undistorted (x/z, y/z) table."""
    H, W = rays_xy.shape[0], rays_xy.shape[1]
    n = ox.shape[0]
    out = np.empty((n, 3))
    for k in range(n):
        x = min(max(ox[k], 0.0), W - 1.001)
        y = min(max(oy[k], 0.0), H - 1.001)
        i, j = int(y), int(x)
        fy, fx = y - i, x - j
        for c in range(2):
            out[k, c] = ((1 - fy) * ((1 - fx) * rays_xy[i, j, c] + fx * rays_xy[i, j + 1, c])
                         + fy * ((1 - fx) * rays_xy[i + 1, j, c] + fx * rays_xy[i + 1, j + 1, c]))
        out[k, 2] = 1.0
        nn = np.sqrt(out[k, 0] ** 2 + out[k, 1] ** 2 + 1.0)
        out[k, 0] /= nn
        out[k, 1] /= nn
        out[k, 2] /= nn
    return out


@njit(cache=True)
def occluder_edges(cxp, cyp, raw, scale, bias, z_rim, probe, margin):
    """Contour points whose outside neighbour (probe px outwards from the contour's mean) has
    valid depth nearer than z_rim - margin."""
    n = cxp.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    if n == 0:
        return out
    mx, my = 0.0, 0.0
    for i in range(n):
        mx += cxp[i]
        my += cyp[i]
    mx /= n
    my /= n
    H, W = raw.shape
    for i in range(n):
        dx, dy = cxp[i] - mx, cyp[i] - my
        nn = max(np.sqrt(dx * dx + dy * dy), 1e-9)
        x = int(np.rint(cxp[i] + probe * dx / nn))
        y = int(np.rint(cyp[i] + probe * dy / nn))
        x = min(max(x, 0), W - 1)
        y = min(max(y, 0), H - 1)
        z = raw[y, x]
        out[i] = z > 0 and z * scale - bias < z_rim - margin
    return out


@njit(cache=True)
def refine_edges(chroma, px, py, cx, cy, reach, step, min_contrast, edge_offset):
    """Sub-pixel silhouette points: along the ray from (cx, cy) through each boundary pixel,
    where the chroma profile crosses half-way between its level inside and outside.

    A fixed colour threshold puts the mask's edge inside the silhouette where the marker is
    shaded (its lit side reaches the threshold later than its dark side), which shifts the
    fitted centre towards the light; a local half-way crossing does not depend on the shading
    level. Points without enough contrast keep their pixel centre (ok False)."""
    n = px.shape[0]
    ox = np.empty(n)
    oy = np.empty(n)
    ok = np.zeros(n, dtype=np.bool_)
    m = int(round(reach / step))
    prof = np.empty(2 * m + 1)
    for i in range(n):
        dx, dy = px[i] - cx, py[i] - cy
        nn = np.sqrt(dx * dx + dy * dy)
        ox[i], oy[i] = px[i], py[i]
        if nn < 1e-6:
            continue
        dx /= nn
        dy /= nn
        ox[i] = px[i] + edge_offset * dx
        oy[i] = py[i] + edge_offset * dy
        for s in range(2 * m + 1):
            t = (s - m) * step
            prof[s] = _bilinear(chroma, px[i] + t * dx, py[i] + t * dy)
        inside = prof[0]
        for s in range(m // 2 + 1):
            if prof[s] > inside:
                inside = prof[s]
        outside = prof[2 * m]
        for s in range(m + m // 2, 2 * m + 1):
            if prof[s] < outside:
                outside = prof[s]
        if inside - outside < min_contrast:
            continue
        half = 0.5 * (inside + outside)
        # the downward crossing nearest the boundary pixel (a tendon across the marker makes
        # another one farther inside)
        best = 1e9
        for s in range(1, 2 * m + 1):
            if prof[s - 1] >= half and prof[s] < half:
                t = (s - 1 - m + (prof[s - 1] - half) / (prof[s - 1] - prof[s])) * step
                if abs(t) < abs(best):
                    best = t
        if best > 1e8:
            continue
        # again with the levels taken just inside and just outside that edge: on a shading
        # gradient the level deep inside is brighter than at the rim
        t1 = best
        a_in = (t1 - 1.0) / step + m
        a_out = (t1 + 1.5) / step + m
        if a_in < 0 or a_out > 2 * m:
            ox[i] = px[i] + t1 * dx
            oy[i] = py[i] + t1 * dy
            ok[i] = True
            continue
        j = min(int(a_in), 2 * m - 1)
        inside = prof[j] + (a_in - j) * (prof[j + 1] - prof[j])
        outside = prof[2 * m]
        for s in range(min(int(np.ceil(a_out)), 2 * m), 2 * m + 1):
            if prof[s] < outside:
                outside = prof[s]
        if inside - outside >= min_contrast:
            half = 0.5 * (inside + outside)
            for s in range(1, 2 * m + 1):
                if prof[s - 1] >= half and prof[s] < half:
                    t = (s - 1 - m + (prof[s - 1] - half) / (prof[s - 1] - prof[s])) * step
                    if abs(t - t1) < abs(best - t1) or best == t1:
                        best = t
        ox[i] = px[i] + best * dx
        oy[i] = py[i] + best * dy
        ok[i] = True
    return ox, oy, ok
