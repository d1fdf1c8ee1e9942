"""The renderer's shortcuts give the full model's answers: static-layer reuse in the sensor model,
the noise bank's frames independent, the tilted board's depth on its analytic plane."""

import dataclasses
import weakref

import numpy as np
import pytest

from sim import depth_noise as dn
from sim import raycast as rc
from sim.camera import SimCamera
from sim.checks import trajectory
from sim.render import LABEL_BOARD, Board, Renderer, RenderOptions
from sim.world import SimWorld, WorldConfig
from tdcr.clock import ManualClock
from tdcr.transforms import look_at


@pytest.mark.parametrize("load, side", [("fe1", "left"), ("fe3", "right")])
def test_sensor_static_reuse_equals_full_model(load, side):
    """Fattening, edges and the occlusion scan of the static layer are reused per frame; the
    result must equal the model run on the whole frame, bit for bit, boards included."""
    cam = SimCamera(depth_noise=dn.DepthNoiseConfig(shadow_side=side))
    world = SimWorld(WorldConfig(load=load, camera=cam, seed=3))
    tex = np.random.default_rng(0).integers(40, 220, (32, 48, 3)).astype(np.uint8)
    cTb = np.eye(4)
    cTb[:3, 3] = [0.02, 0.03, 0.30]
    board_frame = None
    for i, q in enumerate(trajectory(world.robot, 4)):
        if i == 3:                                       # a board over the robot's lower part
            world.set_boards([Board(tex, (0.06, 0.04), cam.world_T_camera @ cTb)])
        frame = world.snapshot(q).frame
        assert frame.dirty is not None
        fast = world.renderer.sensor(frame, np.random.default_rng(i))[1]
        full = world.renderer.sensor(dataclasses.replace(frame, dirty=None), np.random.default_rng(i))[1]
        assert np.array_equal(fast, full)
        assert (fast == 0).mean() < 0.5 and (fast > 0).mean() > 0.3   # a real depth image
        board_frame = frame
    assert (board_frame.labels() == LABEL_BOARD).sum() > 100


def test_noise_bank_frames_are_independent():
    """Frames' disparity errors come from windows of one bank: successive frames must still be
    uncorrelated pixel by pixel, and each frame's field zero-mean with the model's RMS."""
    z = np.full((120, 160), 0.5, np.float32)
    cfg = dn.DepthNoiseConfig(edge_dropout=0.0)
    rng = np.random.default_rng(11)
    err = np.stack([dn.decode(dn.apply(z, 612.0, 1e-4, 0.0, cfg, rng), 1e-4) - 0.5 for _ in range(30)])
    e = err.reshape(len(err), -1)
    e = e - e.mean(axis=1, keepdims=True)
    corr = (e[1:] * e[:-1]).sum(axis=1) / np.sqrt((e[1:] ** 2).sum(axis=1) * (e[:-1] ** 2).sum(axis=1))
    # 19200 px with ~50 px correlation area: ~400 independent samples, sigma(r) ~ 0.05
    assert np.abs(corr).max() < 0.25 and abs(corr.mean()) < 0.06
    model = float(dn.depth_rms(0.5, 612.0, cfg))
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(np.hypot(model, 1e-4 / np.sqrt(12)), rel=0.2)


@pytest.mark.parametrize("tilt_deg", [0.0, 60.0, 75.0])
def test_tilted_board_depth_is_the_plane(tilt_deg):
    """Depth on a board tilted steeply away from the camera is the plane's depth at each pixel
    centre (true depth to float precision, sensor depth within half a depth unit): the nearest
    of the sub-samples would read ~0.1 mm too close."""
    cam = SimCamera(color_noise_std=0.0)
    ren = Renderer(cam, RenderOptions(color_noise=False, background=False))
    a = np.radians(tilt_deg)
    cTb = np.eye(4)
    cTb[:3, :3] = look_at([0, 0, 0], [np.sin(a), 0.0, np.cos(a)], up=(0, -1, 0))[:3, :3]
    sx, sy = 0.08, 0.06
    cTb[:3, 3] = np.array([0.0, 0.0, 0.35]) - cTb[:3, 0] * sx / 2 - cTb[:3, 1] * sy / 2
    tex = np.full((60, 80, 3), 128, np.uint8)
    frame = ren.render(rc.empty_prims(0), [Board(tex, (sx, sy), cam.world_T_camera @ cTb)])
    on = frame.labels() == LABEL_BOARD
    assert on.sum() > 500
    n, o = cTb[:3, 2], cTb[:3, 3]
    plane = (n @ o) / (n[0] * ren.xn + n[1] * ren.yn + n[2])
    err = (frame.depth_m - plane)[on]
    assert np.abs(err).max() < 2e-6                       # float32 of ~0.35 m
    off = dataclasses.replace(cam.depth_noise, enabled=False)
    d = dn.apply(frame.depth_m, cam.fx, 1e-4, 0.0, off, np.random.default_rng(0))
    got = d[on].astype(float) * 1e-4
    assert np.abs(got - plane[on]).max() <= 0.5e-4 + 1e-6  # quantisation only
    assert abs(np.mean(got - plane[on])) < 1e-5           # no bias towards the camera


def _random_solids(rng, n: int) -> np.ndarray:
    """Camera-frame solids of every kind, random sizes and tilts, some thin, some cut by the
    image border."""
    rows = []
    for i in range(n):
        kind = i % 4
        c = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.22, 0.22), rng.uniform(0.15, 0.6)]) * [1, 1, 1]
        c[:2] *= c[2] / 0.35
        d = rng.normal(size=3)
        d *= rng.uniform(0.002, 0.04) / np.linalg.norm(d)
        r = rng.choice([0.0002, 0.0006, 0.003, 0.01])
        alb = rng.uniform(0.1, 0.9, 3)
        flags = rc.F_DEPTH | (rc.F_PRECISE if rng.random() < 0.3 else 0)
        if kind == 0:
            rows.append(rc.sphere(c, r, alb, 16 + i, flags=flags))
        elif kind == 1:
            rows.append(rc.capsule(c - d, c + d, r, alb, 4, flags=flags))
        elif kind == 2:
            rows.append(rc.cylinder(c - d / 4, c + d / 4, max(r, 0.002), alb, 5, flags=flags))
        else:
            q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            rows.append(rc.box(c, np.abs(d) + 0.001, q, alb, 3, flags=flags))
    return np.vstack(rows)


def _cast(ren, prims, ss_hi, ss_lo, reach, spans, bbox=None):
    rgb, z, zd, pid = ren.static_rgb.copy(), ren.static_z.copy(), ren.static_zdep.copy(), ren.static_pid.copy()
    stats = np.zeros((len(prims), 5))
    bbox = ren.bboxes(prims) if bbox is None else bbox
    rc.render_prims(prims, bbox, ren.xn, ren.yn, ren.lights, ren.ambient, ren.vig, rgb, z, zd, pid,
                    ren.static_rgb, ren.static_z, ss_hi, ss_lo, stats, reach, spans)
    return rgb, zd, pid, stats


def test_culling_never_drops_a_hit():
    """Stadium boxes, row spans and the grown-candidate test only skip work: the image, depth,
    winner and coverage equal those of casting every pixel of every projected-corner box against
    every candidate (a negative reach keeps every candidate)."""
    ren = Renderer(SimCamera(), RenderOptions(color_noise=False, depth_noise=False))
    rng = np.random.default_rng(2)
    for trial in range(3):
        prims = np.ascontiguousarray(ren._mark_thin(_random_solids(rng, 40)))
        boxes, spans = ren.boxes_and_spans(prims)
        assert (spans[:, 4] > 0).mean() > 0.9
        fast = _cast(ren, prims, 2, 2, ren.reach, spans, boxes)
        slow = _cast(ren, prims, 2, 2, -ren.reach, np.full_like(spans, -1.0))
        for a, b in zip(fast[:3], slow[:3]):
            assert np.array_equal(a, b)
        assert np.allclose(fast[3][:, :4], slow[3][:, :4], rtol=1e-12, atol=1e-9)
        assert (fast[2] >= 0).sum() > 2000


def test_cylinder_hulls_hold_every_hit_pixel():
    """The main pass visits a flat cylinder's rows only within its projected rim hull: every
    pixel whose centre ray hits the solid must lie inside the hull's row span (tilted, edge-on,
    face-on and near disks), and the spans must be much tighter than the stadium's."""
    ren = Renderer(SimCamera(), RenderOptions(color_noise=False, depth_noise=False))
    cam = ren.camera
    rng = np.random.default_rng(9)
    hx, hy = np.empty(4 * rc.HULL_SIDES + 1), np.empty(4 * rc.HULL_SIDES + 1)
    n_hit = span_px = box_px = 0
    for trial in range(60):
        c = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.12, 0.5)])
        ax = rng.normal(size=3)
        if trial % 4 == 0:
            ax = np.array([0.0, 1.0, 0.0])                     # edge-on from the camera's view
        elif trial % 4 == 1:
            ax = np.array([0.0, 0.0, 1.0])                     # face-on
        ax /= np.linalg.norm(ax)
        p = rc.cylinder(c - ax * 0.001, c + ax * 0.001, rng.uniform(0.003, 0.01), (0.5, 0.5, 0.5), 5)
        nh = rc._cylinder_hull_px(p, cam.fx, cam.fy, cam.cx, cam.cy, hx, hy)
        assert nh >= 3
        bb = ren.bboxes(p[None])[0]
        P = p[None]
        for v in range(bb[1], bb[3] + 1):
            lo, hi = rc._hull_band(hx, hy, nh, v - rc.HULL_PAD, v + rc.HULL_PAD)
            for u in range(bb[0], bb[2] + 1):
                inside = lo <= hi and np.floor(lo - rc.HULL_PAD) <= u <= np.ceil(hi + rc.HULL_PAD)
                box_px += 1
                span_px += inside
                if rc._hit(P, 0, ren.xn[v, u], ren.yn[v, u], 1.0)[0] < np.inf:
                    n_hit += 1
                    assert inside, (trial, u, v)
    assert n_hit > 5000 and span_px < 0.7 * box_px


def test_prepared_hits_equal_plain_hits():
    """`_hitq` on a primitive's prepared invariants gives `_hit`'s answer bit for bit (t and
    normal), for every kind, thin and tilted solids, hits, misses and grazing rays."""
    rng = np.random.default_rng(7)
    prims = _random_solids(rng, 60)
    grown = np.vstack([rc._inflated(p, 1e-3) for p in prims])
    for P in (prims, grown):
        Q = rc._prepare_all(P)
        centres = P[:, rc.C_A:rc.C_A + 3] / P[:, rc.C_A + 2:rc.C_A + 3]
        n_hit = 0
        for k in range(len(P)):
            # rays around the solid's centre: most hit or graze it, some miss
            for dx, dy in centres[k, :2] + rng.normal(0, 0.02, (40, 2)):
                a = rc._hit(P, k, dx, dy, 1.0)
                b = rc._hitq(Q, k, dx, dy)
                assert np.array_equal(np.array(a), np.array(b)), (k, int(P[k, 0]), a, b)
                n_hit += a[0] < np.inf
        assert n_hit > 300


def test_reused_frame_buffers_match_fresh_ones_and_kept_frames_stay():
    """A renderer reuses its frame buffers once nobody holds the last frame (restoring only the
    boxes it drew in); the images must equal those of a renderer whose frames are all kept (so
    it always starts from fresh copies), and a kept frame must not change under later frames."""
    def world():
        return SimWorld(WorldConfig(load="fe1", seed=4))

    reuse, keep = world(), world()
    tex = np.random.default_rng(1).integers(40, 220, (24, 32, 3)).astype(np.uint8)
    cTb = np.eye(4)
    cTb[:3, 3] = [0.0, 0.02, 0.30]
    kept, reused, prev = [], 0, None
    for i, q in enumerate(trajectory(reuse.robot, 8)):
        if i == 4:                                           # a board for one frame, then gone
            for w in (reuse, keep):
                w.set_boards([Board(tex, (0.05, 0.04), w.camera.world_T_camera @ cTb)])
        if i == 5:
            for w in (reuse, keep):
                w.set_boards([])
        o = keep.snapshot(q, t_ns=i)
        kept.append((o, o.color.copy(), o.depth.copy(), o.frame.color.copy(), o.frame.pid.copy()))
        a = reuse.snapshot(q, t_ns=i)
        for x, y in ((a.color, o.color), (a.depth, o.depth), (a.frame.color, o.frame.color),
                     (a.frame.depth_m, o.frame.depth_m), (a.frame.labels(), o.frame.labels()),
                     (a.frame.stats, o.frame.stats)):
            assert np.array_equal(x, y), i
        reused += prev is not None and prev() is a.frame.color
        prev = weakref.ref(a.frame.color)
        del a                                                # dropped, as the fake camera does
    assert reused >= 6                                       # the reuse path did run
    for o, c, d, fc, pid in kept:
        assert np.array_equal(o.color, c) and np.array_equal(o.depth, d)
        assert np.array_equal(o.frame.color, fc) and np.array_equal(o.frame.pid, pid)


def test_scene_at_rest_hands_out_the_last_frame_and_equals_a_render():
    """The same solids as the last frame (the rig at rest) give that frame's buffers again, not
    a new render, when nobody holds them, and the sensor reuses its fattening and edges; every
    image, stat and truth must equal those of a world whose frames are kept (so it renders each
    one), a kept frame must not change, and the reused depth must equal the full model's."""
    def world():
        clock = ManualClock(t0=10**18)
        w = SimWorld(WorldConfig(load="fe1", seed=4), clock)
        w.motors.command([0.004, -0.002, -0.004, 0.002])
        clock.sleep(1.0)                                     # the motors have arrived and stopped
        return w

    rest, keep = world(), world()
    kept, ids = [], []
    for i in range(5):
        if i == 3:                                           # held: the next one must render
            held = rest.observe(rest.clock.now_ns())
            kept.append(keep.observe(keep.clock.now_ns()))  # (the same frame count in both)
            held_img = (held.color.copy(), held.frame.color.copy(), held.frame.pid.copy())
        for w in (rest, keep):
            w.clock.sleep(1 / 30)
        o = keep.observe(keep.clock.now_ns())
        kept.append(o)
        a = rest.observe(rest.clock.now_ns())
        for x, y in ((a.color, o.color), (a.depth, o.depth), (a.frame.color, o.frame.color),
                     (a.frame.depth_m, o.frame.depth_m), (a.frame.pid, o.frame.pid),
                     (a.frame.labels(), o.frame.labels()), (a.frame.stats, o.frame.stats)):
            assert np.array_equal(x, y), i
        assert a.frame.dirty == o.frame.dirty
        assert a.truth.to_message().SerializeToString() == o.truth.to_message().SerializeToString()
        full = rest.renderer.sensor(dataclasses.replace(a.frame, dirty=None), np.random.default_rng(i))[1]
        assert np.array_equal(rest.renderer.sensor(a.frame, np.random.default_rng(i))[1], full)
        ids.append(a.frame.render_id)
        del a, o
    assert ids[0] == ids[1] == ids[2] and ids[3] != ids[2]   # reused at rest, rendered when held
    assert len({o.frame.render_id for o in kept}) == len(kept)
    assert np.array_equal(held.color, held_img[0]) and np.array_equal(held.frame.color, held_img[1])
    assert np.array_equal(held.frame.pid, held_img[2])


def test_compiled_stadium_boxes_equal_numpy_footprints():
    """`stadium_boxes` (one compiled pass) gives `footprints`' spans and the stadium boxes of
    the array formulation bit for bit, solids behind the camera or outside the view included."""
    ren = Renderer(SimCamera(), RenderOptions(color_noise=False, depth_noise=False))
    cam = ren.camera
    rng = np.random.default_rng(5)
    prims = ren._mark_thin(_random_solids(rng, 80))
    prims[::9, rc.C_A + 2] *= -1                               # behind the camera
    prims[1::11, rc.C_A:rc.C_A + 2] += 0.5                     # far outside the view
    prims = np.ascontiguousarray(prims)
    reach_px = ren.reach * max(cam.fx, cam.fy)
    want = rc.footprints(prims, cam.fx, cam.fy, cam.cx, cam.cy, reach_px=reach_px)
    sp, bb, ok = rc.stadium_boxes(prims, cam.fx, cam.fy, cam.cx, cam.cy, 1.0, reach_px, cam.width, cam.height)
    assert np.array_equal(sp, want) and np.array_equal(ok, want[:, 4] >= 0)
    assert 5 < (~ok).sum() < len(prims) - 40
    s = want[ok]
    r = s[:, 4] + 2.0
    lo_u, hi_u = np.floor(np.minimum(s[:, 0], s[:, 2]) - r), np.ceil(np.maximum(s[:, 0], s[:, 2]) + r)
    lo_v, hi_v = np.floor(np.minimum(s[:, 1], s[:, 3]) - r), np.ceil(np.maximum(s[:, 1], s[:, 3]) + r)
    out = (hi_u < 0) | (lo_u > cam.width - 1) | (hi_v < 0) | (lo_v > cam.height - 1)
    b = np.column_stack([np.clip(lo_u, 0, cam.width - 1), np.clip(lo_v, 0, cam.height - 1),
                         np.clip(hi_u, 0, cam.width - 1), np.clip(hi_v, 0, cam.height - 1)]).astype(np.int64)
    b[out] = [1, 1, 0, 0]
    assert out.any() and np.array_equal(bb[ok], b)
    boxes, spans = ren.boxes_and_spans(prims)
    assert np.array_equal(spans, want) and np.array_equal(boxes[ok], b)
    assert np.array_equal(boxes[~ok], ren.bboxes(prims[~ok]))


def _split_path(ren):
    """render_and_sense as the two calls it stands for."""
    def split(prims, boards, rng):
        f = ren.render(prims, boards)
        return (f,) + ren.sensor(f, rng)
    return split


@pytest.mark.parametrize("load, opts", [("fe1", {}), ("free", {"color_noise": False}),
                                        ("fe2", {"depth_noise": False, "ss_marker": 3})])
def test_one_call_frame_equals_render_then_sensor(load, opts):
    """`Renderer.render_and_sense` (one compiled call a frame: `render_kernels.frame_kernel`) gives what
    `render` then `sensor` give, bit for bit, and leaves the same state behind: moving frames,
    frames at rest (the last frame again, its depth work reused), frames held by the caller
    (the next one draws into fresh buffers), a board (the two-call path), and a solid behind
    the camera (the kernel declines it, the rng is handed back untouched)."""
    def world():
        clock = ManualClock(t0=10**18)
        return SimWorld(WorldConfig(load=load, seed=3, render=RenderOptions(**opts)), clock)

    one, two = world(), world()
    two.renderer.render_and_sense = _split_path(two.renderer)
    qs = list(trajectory(one.robot, 10))
    qs = qs[:4] + [qs[3]] * 3 + qs[4:7] + [qs[6]] * 2 + qs[7:]
    tex = np.random.default_rng(1).integers(40, 220, (24, 32, 3)).astype(np.uint8)
    cTb = np.eye(4)
    cTb[:3, 3] = [0.0, 0.02, 0.30]
    held, ids = [], []
    behind = rc.sphere(one.camera.world_T_camera[:3, 3] - 0.01 * one.camera.world_T_camera[:3, 2], 0.002,
                       (0.5, 0.5, 0.5), 20)
    for i, q in enumerate(qs):
        if i == 9:
            for w in (one, two):
                w.set_boards([Board(tex, (0.05, 0.04), w.camera.world_T_camera @ cTb)])
        if i == 10:
            for w in (one, two):
                w.set_boards([])
        if i == 12:                                  # a solid behind the camera: numpy boxes
            for w in (one, two):
                sp = w.scene_prims
                w.scene_prims = lambda shape, sp=sp: (np.vstack([sp(shape)[0], behind[None]]), sp(shape)[1])
        for w in (one, two):
            w.motors.command(q)
            w.clock.sleep(1 / 30)
        a, b = one.observe(one.clock.now_ns()), two.observe(two.clock.now_ns())
        for x, y in ((a.color, b.color), (a.depth, b.depth), (a.frame.color, b.frame.color),
                     (a.frame.depth_m, b.frame.depth_m), (a.frame.pid, b.frame.pid),
                     (a.frame.labels(), b.frame.labels()), (a.frame.stats, b.frame.stats)):
            assert x.dtype == y.dtype and np.array_equal(x, y), i
        assert a.frame.dirty == b.frame.dirty, i
        assert a.truth.to_message().SerializeToString() == b.truth.to_message().SerializeToString()
        ra, rb = one.renderer, two.renderer
        assert ra._drawn == rb._drawn and (ra._zwork is None) == (rb._zwork is None), i
        if ra._zwork is not None:
            assert ra._zwork[3] == rb._zwork[3] and ra._zwork[5] == rb._zwork[5], i
            assert np.array_equal(ra._zwork[1], rb._zwork[1]) and np.array_equal(ra._zwork[2], rb._zwork[2])
        ids.append(a.frame.render_id)
        if i in (5, 11):
            held.append((a, a.color.copy(), a.depth.copy(), a.frame.color.copy()))
        del a, b
    assert ids[4] == ids[3] and ids[6] != ids[5]          # reused at rest; rendered after a held frame
    assert sum(x == y for x, y in zip(ids, ids[1:])) >= 3
    for o, c, d, fc in held:
        assert np.array_equal(o.color, c) and np.array_equal(o.depth, d) and np.array_equal(o.frame.color, fc)


def _merge_reference(boxes, gap):
    """The merge as the renderer did it in Python before it was compiled: the first pair found
    (i < j) closer than gap merged, j taken out, until none merges."""
    out = [tuple(int(x) for x in b) for b in boxes]
    merged = True
    while merged and len(out) > 1:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if (a[0] - gap <= b[2] and b[0] - gap <= a[2] and a[1] - gap <= b[3] and b[1] - gap <= a[3]):
                    out[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return tuple(out)


def test_merge_boxes_compiled_equals_python():
    from sim.render import _merge_boxes
    from sim.render_kernels import merge_boxes as _merge_boxes_nb
    rng = np.random.default_rng(2)
    for n in (0, 1, 2, 5, 12, 30):
        for _ in range(20):
            lo = rng.integers(0, 600, (n, 2))
            b = np.column_stack([lo, lo + rng.integers(0, 60, (n, 2))]).astype(np.int64)
            want = _merge_reference(b, gap=8)
            assert tuple(map(tuple, _merge_boxes_nb(b, 8).tolist())) == want
            assert _merge_boxes([tuple(r) for r in b], gap=8) == want
