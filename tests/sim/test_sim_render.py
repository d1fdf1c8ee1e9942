"""Renderer: sub-pixel marker centroids, occlusion order, analytic depth, boards, bad input."""

import cv2
import numpy as np
import pytest

from sim import raycast as rc
from sim.camera import SimCamera
from sim.render import (LABEL_BOARD, LABEL_MARKER0, Board, Renderer, RenderError, RenderOptions)
from tdcr.transforms import look_at, transform


def _quiet_camera(**kw) -> SimCamera:
    return SimCamera(color_noise_std=0.0, **kw)


@pytest.fixture(scope="module")
def renderer():
    return Renderer(_quiet_camera(), RenderOptions(color_noise=False, depth_noise=False))


def _random_spheres(rng, cam: SimCamera, n: int, r: float = 0.003) -> np.ndarray:
    """n non-overlapping spheres inside the view, world frame, distinct labels."""
    wTc = cam.world_T_camera
    pts = []
    while len(pts) < n:
        z = rng.uniform(0.25, 0.45)
        u, v = rng.uniform(40, cam.width - 40), rng.uniform(40, cam.height - 40)
        pc = np.array([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z])
        if all(np.linalg.norm(pc - p) > 4 * r for p in pts):
            pts.append(pc)
    pw = transform(wTc, np.array(pts))
    return np.vstack([rc.sphere(p, r, (0.9, 0.2, 0.02), LABEL_MARKER0 + k, flags=rc.F_DEPTH | rc.F_PRECISE)
                      for k, p in enumerate(pw)])


def _image_centroid(with_m: np.ndarray, without: np.ndarray, colour, around: np.ndarray, r_px: float) -> np.ndarray:
    """Centroid of the marker's coverage read back from the image: flat-lit, so each pixel's
    linear colour is alpha * marker + (1 - alpha) * background."""
    lin = lambda im: (im.astype(float) / 255.0) ** rc.GAMMA
    a, b = lin(with_m), lin(without)
    m = np.asarray(colour, float)
    alpha = np.clip(((a - b) * (m - b)).sum(axis=2) / np.maximum(((m - b) ** 2).sum(axis=2), 1e-9), 0, 1)
    u0, v0 = np.round(around).astype(int)
    k = int(np.ceil(r_px + 4))
    win = alpha[v0 - k:v0 + k + 1, u0 - k:u0 + k + 1]
    vv, uu = np.mgrid[v0 - k:v0 + k + 1, u0 - k:u0 + k + 1]
    return np.array([(win * uu).sum(), (win * vv).sum()]) / win.sum()


@pytest.mark.parametrize("dist", [(0, 0, 0, 0, 0), (-0.06, 0.09, 0.001, -0.0008, 0.0)])
def test_marker_centroids_match_projected_centres(dist):
    cam = _quiet_camera(dist=dist)
    flat = RenderOptions(color_noise=False, depth_noise=False, ambient=1.0, lights=(), vignetting=0.0)
    ren = Renderer(cam, flat)
    rng = np.random.default_rng(3)
    prims = _random_spheres(rng, cam, 12)
    frame = ren.render(prims)
    empty = ren.render(np.zeros((0, rc.NCOL)))
    centres = ren.project_world(prims[:, rc.C_A:rc.C_A + 3])
    z = transform(ren.cTw, prims[:, rc.C_A:rc.C_A + 3])[:, 2]
    for k in range(len(prims)):
        area, cov_c, full = frame.object_stats(LABEL_MARKER0 + k)
        r_px = cam.fx * 0.003 / z[k]
        assert area == pytest.approx(full, rel=0.08)                     # nothing hides it
        assert area > 0.9 * np.pi * r_px ** 2
        assert np.linalg.norm(cov_c - centres[k]) < 0.05                  # supersampled coverage
        img_c = _image_centroid(frame.color, empty.color, (0.9, 0.2, 0.02), centres[k], r_px)
        assert np.linalg.norm(img_c - centres[k]) < 0.1                   # from the colour image


def test_occlusion_order_and_analytic_depth(renderer):
    ren = renderer
    cam = ren.camera
    wTc = cam.world_T_camera
    near_c, far_c = np.array([0.0, 0.0, 0.30]), np.array([0.004, 0.0, 0.33])
    near, far = transform(wTc, np.array([near_c, far_c]))
    red, blue = (0.9, 0.02, 0.02), (0.02, 0.02, 0.9)
    for order in ([0, 1], [1, 0]):                          # draw order must not matter
        rows = [rc.sphere(near, 0.006, red, LABEL_MARKER0), rc.sphere(far, 0.006, blue, LABEL_MARKER0 + 1)]
        f = ren.render(np.vstack([rows[i] for i in order]))
        lab = f.labels()
        uc, vc = np.round(cam.project(near_c[None])[0]).astype(int)
        assert lab[vc, uc] == LABEL_MARKER0
        px = f.color[vc, uc]
        assert px[0] > 3 * px[2]                              # red in front
        # true depth at pixel centres = nearest sphere surface along the ray
        for du in (-3, 0, 4, 9):
            u, v = uc + du, vc
            d = np.array([ren.xn[v, u], ren.yn[v, u], 1.0])
            best = np.inf
            for c in (near_c, far_c):
                b, cc = d @ c, c @ c - 0.006 ** 2
                h = b * b - (d @ d) * cc
                if h >= 0:
                    best = min(best, (b - np.sqrt(h)) / (d @ d))
            if np.isfinite(best):
                assert f.depth_m[v, u] == pytest.approx(best, abs=1e-6)
        _, _, full_far = f.object_stats(LABEL_MARKER0 + 1)
        vis_far, _, _ = f.object_stats(LABEL_MARKER0 + 1)
        assert 0 < vis_far < 0.9 * full_far                   # partly hidden behind the near one


def test_solids_intersect_correctly():
    """Ray casting of each solid kind agrees with brute-force point sampling of its volume."""
    rng = np.random.default_rng(0)
    kinds = [
        rc.capsule([0.0, -0.01, 0.3], [0.01, 0.02, 0.32], 0.004, (1, 1, 1), 1),
        rc.cylinder([0.0, -0.01, 0.3], [0.004, 0.002, 0.305], 0.01, (1, 1, 1), 1),
        rc.box([0.0, 0.0, 0.3], [0.01, 0.006, 0.004], look_at([0, 0, 0], [1, 2, 3])[:3, :3], (1, 1, 1), 1),
    ]
    for prim in kinds:
        for _ in range(300):
            d = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), 1.0])
            t, *_ = rc._hit(prim[None], 0, d[0], d[1], 1.0)
            ts = np.linspace(0.2, 0.4, 4001)
            inside = _inside(prim, ts[:, None] * d)
            if not inside.any():
                assert t == np.inf
            else:
                assert t == pytest.approx(ts[np.argmax(inside)], abs=1e-4)


def _inside(prim, P):
    a, b, r = prim[1:4], prim[4:7], prim[7]
    kind = int(prim[0])
    if kind == rc.BOX:
        R = prim[rc.C_ROT:rc.C_ROT + 9].reshape(3, 3)
        loc = (P - a) @ R
        return np.all(np.abs(loc) <= b, axis=1)
    ab = b - a
    y = np.clip(((P - a) @ ab) / (ab @ ab), 0 if kind == rc.CAPSULE else -np.inf, 1 if kind == rc.CAPSULE else np.inf)
    dist = np.linalg.norm(P - (a + y[:, None] * ab), axis=1)
    if kind == rc.CAPSULE:
        return dist <= r
    y_raw = ((P - a) @ ab) / (ab @ ab)
    return (dist <= r) & (y_raw >= 0) & (y_raw <= 1)


def _checker(nx: int, ny: int, px: int) -> np.ndarray:
    yy, xx = np.mgrid[0:ny * px, 0:nx * px]
    sq = ((xx // px + yy // px) % 2).astype(np.uint8)
    return np.repeat((30 + 200 * sq)[:, :, None], 3, axis=2).astype(np.uint8)


def test_board_corners_and_depth(renderer):
    """A rendered checkerboard's inner corners are where the board pose projects them."""
    ren = renderer
    cam = ren.camera
    sq = 0.012
    nx, ny = 9, 7
    # board 0.3 m in front of the camera, tilted
    cTb = look_at([0.0, 0.0, 0.0], [0.2, -0.15, 1.0], up=(0, -1, 0))
    cTb[:3, 3] = [0.0, 0.0, 0.30]
    R = cTb[:3, :3].copy()
    cTb[:3, :3] = R[:, [0, 1, 2]]
    cTb[:3, 3] -= R[:, 0] * nx * sq / 2 + R[:, 1] * ny * sq / 2
    board = Board(_checker(nx, ny, 64), (nx * sq, ny * sq), cam.world_T_camera @ cTb)
    f = ren.render(np.zeros((0, rc.NCOL)), [board])
    gray = cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY)
    ok, corners = cv2.findChessboardCornersSB(gray, (nx - 1, ny - 1), flags=cv2.CALIB_CB_ACCURACY)
    assert ok
    grid = np.array([[i * sq, j * sq, 0.0] for j in range(1, ny) for i in range(1, nx)])
    truth = cam.project(transform(cTb, grid))
    found = corners.reshape(-1, 2)
    # the detector may start from either end of the grid
    err = min(np.abs(found - truth).max(), np.abs(found[::-1] - truth).max())
    assert err < 0.25
    assert (f.labels() == LABEL_BOARD).sum() > 1000
    # depth on the board is the plane's depth
    u, v = np.round(truth[len(truth) // 2] + 5).astype(int)
    n = cTb[:3, 2]
    d = np.array([ren.xn[v, u], ren.yn[v, u], 1.0])
    assert f.depth_m[v, u] == pytest.approx((n @ cTb[:3, 3]) / (n @ d), abs=1e-5)


def test_bad_render_input_is_named():
    with pytest.raises(RenderError, match="ss_marker"):
        RenderOptions(ss_marker=0)
    with pytest.raises(RenderError, match="board.texture"):
        Board(np.zeros((4, 4, 2), np.uint8), (0.1, 0.1))
    with pytest.raises(RenderError, match="board.size_m"):
        Board(np.zeros((4, 4, 3), np.uint8), (0.1, -0.1))
