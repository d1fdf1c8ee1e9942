"""Regressions from the paper's protocol (programs/cycles.yaml sessions of the demo): a marker
reappearing beside a tracked neighbour, the marker-coloured loading mass, shading-biased
centres, and OCCLUDED on markers that are mostly visible."""

import numpy as np
import pytest

from labeling.colour import build_lut
from labeling.detect import DetectParams, detect
from labeling.identity import IdentityParams, IdentityTracker
from labeling.synthetic import HsvBox, Scene

S = np.array([0.005, 0.025, 0.045, 0.065, 0.085])     # the simulated rig's marker arc lengths
DT = 33_333_333
# demo fe3 cycles session, frames 405-417: the robot bends towards the camera, markers 3 and 4
# are hidden behind the disks for a while; then marker 3 comes back as a small cap without
# valid depth, 31 px beyond marker 2 along the chain
UV = np.array([[313.9, 318.4], [312.3, 283.6], [309.6, 251.1], [304.6, 220.1], [296.5, 192.1]])


def _assign(tr, i, keep, depthless=()):
    dist = S.copy()
    dist[list(depthless)] = np.nan
    return tr.assign(i * DT, UV[keep], dist[keep])


@pytest.mark.parametrize("params", [IdentityParams()])
def test_reappearing_marker_does_not_take_its_tracked_neighbours_blob(params):
    tr = IdentityTracker(S, params)
    for i in range(8):                                   # all five seen: tracks everywhere
        _assign(tr, i, np.arange(5))
    for i in range(8, 20):                               # 3 and 4 hidden long enough to expire
        a, _ = _assign(tr, i, np.arange(3))
        np.testing.assert_array_equal(a, [0, 1, 2, -1, -1])
    keep = np.arange(4)
    a, unc = _assign(tr, 20, keep, depthless=(3,))
    # marker 2 keeps its blob; marker 3 gets the new cap (by its place in the chain) or nothing
    assert a[2] == 2, a
    assert a[3] in (3, -1), a
    # and were a label on the wrong blob ever produced, it would not be silent
    for k in range(5):
        if a[k] >= 0 and a[k] != k:
            assert unc[k]


def test_the_old_soft_geometry_swapped_here():
    """The same frames with the former soft chord hinge: proves the test above can fail."""
    old = IdentityParams(chord_min_ratio=0.80, chord_tol_m=0.006, chord_veto_m=1e9,
                         sigma_hinge_m=0.004)
    tr = IdentityTracker(S, old)
    for i in range(8):
        _assign(tr, i, np.arange(5))
    for i in range(8, 20):
        _assign(tr, i, np.arange(3))
    a, unc = _assign(tr, 20, np.arange(4), depthless=(3,))
    assert a[2] == 3 and a[3] == 2 and not unc[3]       # the silent swap the demo showed


def test_depth_outside_every_markers_range_is_not_a_marker():
    tr = IdentityTracker(S)
    dist = np.array([S[0], S[1], 0.150, S[2], S[3], S[4]])   # a far blob among the markers
    uv = np.vstack([UV[:2], [[420.0, 30.0]], UV[2:]])
    a, unc = tr.assign(0, uv, dist)
    np.testing.assert_array_equal(a, [0, 1, 3, 4, 5])
    assert not unc.any()


@pytest.fixture(scope="module")
def scene():
    return Scene()


def test_loading_mass_is_not_a_marker_candidate(scene):
    rng = np.random.default_rng(11)
    base = scene.render(0.3, 0.5, rng)
    R = scene.robot.marker_radius
    # a marker-coloured mass beside the robot, four times a marker's radius
    c = base.markers_camera[4] + np.array([0.03, -0.01, 0.01])
    frame = scene.render(0.3, 0.5, rng, extra=(("sphere", c, 4 * R, scene.marker_rgb, -1),))
    lut = build_lut(HsvBox())
    blobs = detect(frame.color, lut, scene.camera, DetectParams(), None, None,
                   (frame.depth, scene.depth_unit_m, 0.0), R)
    assert len(blobs) == 5
    uvm = scene.camera.project(c[None])[0]
    assert min(np.linalg.norm(b.uv - uvm) for b in blobs) > 10


def _shaded_disc(cx, cy, r, S=4):
    """A marker-coloured disc lit from above (brightness 1.0 at the top rim down to 0.2 at the
    bottom), area-sampled, on a dark background."""
    import cv2
    H, W = 480, 640
    yy, xx = np.mgrid[0:H * S, 0:W * S]
    x, y = (xx + 0.5) / S - 0.5, (yy + 0.5) / S - 0.5
    inside = (x - cx) ** 2 + (y - cy) ** 2 <= r * r
    shade = np.clip(0.2 + 0.8 * (1 - (y - (cy - r)) / (2 * r)), 0.2, 1.0)
    img = np.full((H * S, W * S, 3), 40.0)
    img[inside] = np.array([230, 90, 30.0]) * shade[inside][:, None]
    return cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA).round().astype(np.uint8)


def test_subpixel_edges_remove_the_shading_bias():
    """A colour model whose value floor cuts into the shaded side: the binary mask's edge moves
    in there and drags the centre towards the light; the chroma half-way crossing does not."""
    from labeling.synthetic import default_camera

    cam = default_camera(distortion=False)
    lut = build_lut(HsvBox(val_min=0.3))
    errs = {True: [], False: []}
    for cx, cy in [(320.3, 240.7), (200.6, 300.2), (450.1, 120.9)]:
        img = _shaded_disc(cx, cy, 6.0)
        for sub in (True, False):
            blobs = detect(img, lut, cam, DetectParams(subpixel_edges=sub))
            assert len(blobs) == 1
            errs[sub].append(np.linalg.norm(blobs[0].uv - [cx, cy]))
    worst = {k: max(v) for k, v in errs.items()}
    assert worst[True] < 0.3, errs
    assert worst[True] < 0.6 * min(errs[False]), errs


@pytest.mark.parametrize("offset, hidden", [(0.0025, False), (0.0015, True)])
def test_occluded_means_the_centre_is_not_located(offset, hidden):
    """OCCLUDED is for a marker whose outline is too short to locate its centre. At 45 % outline
    support (the former threshold) markers 60-90 % visible on the simulated rig, measured as
    well as unoccluded ones, were flagged; a half-hidden marker measured to 0.2 mm is not
    flagged now, one mostly hidden still is (or is not valid at all)."""
    from labeling.calib import LabelCalibration, RobotGeometry, _Swapped
    from labeling.frame import FrameLabeller
    from labeling.qc import OCCLUDED

    sc = Scene(wire=False)
    box = HsvBox()
    cal = LabelCalibration(sc.camera, sc.depth_unit_m, 0.0, sc.base_T_camera, box, build_lut(box),
                           build_lut(_Swapped(box)))
    lab = FrameLabeller(cal, RobotGeometry(sc.robot.marker_s, sc.robot.marker_radius, sc.robot.length))
    rng = np.random.default_rng(13)
    c = sc.render(0.0, 0.0, rng).markers_camera
    occ = c[2] * (1 - 0.02 / np.linalg.norm(c[2])) + np.array([offset, 0.0, 0.0])
    frame = sc.render(0.0, 0.0, rng, extra=(("sphere", occ, 0.004, (0.4, 0.4, 0.4), -1),))
    fl = lab.label(0, frame.color, "rgb", frame.depth)
    if hidden:
        assert frame.visible_fraction[2] < 0.25
        assert (fl.flags[2] & OCCLUDED) or not fl.valid[2], (fl.coverage, fl.flags)
    else:
        assert 0.3 < fl.coverage[2] < 0.45            # OCCLUDED under the former rule
        assert fl.valid[2] and fl.flags[2] == 0, (fl.coverage, fl.flags)
        assert np.linalg.norm(fl.points_camera[2] - c[2]) < 0.3e-3
