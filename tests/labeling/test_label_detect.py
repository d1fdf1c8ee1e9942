"""Detection and depth back-projection on synthetic frames with known sphere centres."""

import numpy as np
import pytest

from labeling.backproject import DepthParams, naive_point, sphere_centre
from labeling.colour import apply_lut, build_lut
from labeling.detect import DetectParams, detect
from labeling.synthetic import HsvBox, Scene


@pytest.fixture(scope="module")
def scene():
    return Scene()


@pytest.fixture(scope="module")
def lut():
    return build_lut(HsvBox())


def _measure(scene, lut, frame):
    R = scene.robot.marker_radius

    def exp_tan(xs, ys):
        z = frame.depth[ys, xs]
        z = z[z > 0]
        if z.size == 0:
            return None
        return np.tan(np.arcsin(R / (np.median(z) * scene.depth_unit_m + R)))

    out = []
    for b in detect(frame.color, lut, scene.camera, DetectParams(), exp_tan):
        fit = sphere_centre(scene.camera, frame.depth, scene.depth_unit_m, 0.0, b.xs, b.ys,
                            b.direction, b.tan_alpha, R, DepthParams())
        out.append((b, b.direction * fit.range_m, fit))
    return out


def _match(found, truth):
    """For each true centre the nearest found point (None if nothing within 5 mm)."""
    res = []
    for c in truth:
        if not found:
            res.append(None)
            continue
        j = int(np.argmin([np.linalg.norm(p - c) for _, p, _ in found]))
        res.append(found[j] if np.linalg.norm(found[j][1] - c) < 0.005 else None)
    return res


def test_lut_agrees_with_colour_model(lut):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (200, 200, 3), dtype=np.uint8)
    rgb[:100, :, 0] = rng.integers(120, 256, (100, 200))       # plenty of reddish pixels too
    rgb[:100, :, 1:] = rng.integers(0, 60, (100, 200, 2))
    a = apply_lut(lut, rgb).astype(bool)
    b = HsvBox().mask(rgb)
    assert b.sum() > 5000
    assert np.mean(a == b) > 0.99          # 7-bit quantisation only flips boundary colours


def test_centres_accurate_and_beat_naive(scene, lut):
    rng = np.random.default_rng(3)
    errs, naive = [], []
    for theta, phi in [(0.0, 0.0), (0.7, 0.4), (-0.9, 1.3), (0.5, 2.8)]:
        frame = scene.render(theta, phi, rng)
        found = _measure(scene, lut, frame)
        assert len(found) == 5
        for m, c in zip(_match(found, frame.markers_camera), frame.markers_camera):
            assert m is not None and m[2].ok
            errs.append(np.linalg.norm(m[1] - c))
            naive.append(np.linalg.norm(naive_point(scene.camera, frame.depth, scene.depth_unit_m,
                                                    0.0, m[0].mean_uv) - c))
    errs = np.array(errs)
    assert np.sqrt(np.mean(errs ** 2)) < 0.35e-3
    assert errs.max() < 0.7e-3
    assert np.sqrt(np.nanmean(np.square(naive))) > 3 * np.sqrt(np.mean(errs ** 2))


def test_partial_occlusion_uses_the_outline(scene, lut):
    rng = np.random.default_rng(5)
    base = scene.render(0.3, 0.2, rng)
    c = base.markers_camera[2]
    # a grey ball between camera and marker 2, hiding about a third of its outline
    occ = c * (1 - 0.025 / np.linalg.norm(c)) + np.array([0.0042, 0.0, 0.0])
    frame = scene.render(0.3, 0.2, rng, extra=(("sphere", occ, 0.003, (0.4, 0.4, 0.4), -1),))
    assert 0.4 < frame.visible_fraction[2] < 0.85
    m = _match(_measure(scene, lut, frame), frame.markers_camera)[2]
    assert m is not None
    blob, p, fit = m
    assert blob.coverage < 0.9
    err = np.linalg.norm(p - c)
    # the blob mean is dragged away from the hidden side; the outline fit is not
    mean_ray = scene.camera.pixel_to_xy(blob.mean_uv[None])[0]
    mean_lat = np.linalg.norm(mean_ray * c[2] - c[:2])
    assert err < 0.6e-3
    assert mean_lat > 2 * err


def test_wire_across_marker(scene, lut):
    rng = np.random.default_rng(6)
    base = scene.render(0.0, 0.0, rng)
    c = base.markers_camera[1]
    a = c + np.array([-0.02, -0.01, -0.006])
    b = c + np.array([0.02, 0.01, -0.006])
    frame = scene.render(0.0, 0.0, rng, extra=(("capsule", a, 0.0004, (0.1, 0.1, 0.1), b),))
    found = _measure(scene, lut, frame)
    assert len(found) == 5                       # not split into two blobs
    m = _match(found, frame.markers_camera)[1]
    assert m is not None and np.linalg.norm(m[1] - c) < 0.6e-3


def test_zero_depth_patch_is_invalid(scene, lut):
    rng = np.random.default_rng(7)
    frame = scene.render(0.2, 0.0, rng)
    blobs = detect(frame.color, lut, scene.camera, DetectParams())
    b = blobs[0]
    x0, y0, x1, y1 = b.bbox
    frame.depth[y0 - 3:y1 + 3, x0 - 3:x1 + 3] = 0
    fit = sphere_centre(scene.camera, frame.depth, scene.depth_unit_m, 0.0, b.xs, b.ys,
                        b.direction, b.tan_alpha, scene.robot.marker_radius, DepthParams())
    assert not fit.ok and fit.n_valid == 0
    assert np.all(np.isnan(naive_point(scene.camera, frame.depth, scene.depth_unit_m, 0.0, b.mean_uv)))


def test_bgr_table_is_the_rgb_table_permuted(lut):
    from labeling.calib import _Swapped
    from labeling.colour import swap_order

    np.testing.assert_array_equal(swap_order(lut), build_lut(_Swapped(HsvBox())))
