"""tdcr.camera.Intrinsics: the one camera model, checked against OpenCV's."""

import cv2
import numpy as np
import pytest

from tdcr.camera import CameraModelError, Intrinsics

D435ISH = Intrinsics(640, 480, 612.0, 611.0, 314.0, 238.0, coeffs=(0.09, -0.2, 0.0006, -0.0004, 0.06))


def _points(n=500, seed=0):
    """Points inside the field of view (|x/z| < 0.5, |y/z| < 0.38), 0.2-0.6 m away."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.2, 0.6, n)
    return np.stack([rng.uniform(-0.5, 0.5, n) * z, rng.uniform(-0.38, 0.38, n) * z, z], axis=1)


def test_projection_matches_opencv():
    P = _points()
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), D435ISH.K(), D435ISH.dist())
    np.testing.assert_allclose(D435ISH.project(P), ref.reshape(-1, 2), atol=1e-9)


def test_back_projection_inverts_projection_and_matches_opencv():
    P = _points(seed=1)
    uv = D435ISH.project(P)
    xy = D435ISH.pixel_to_xy(uv)
    np.testing.assert_allclose(xy, P[:, :2] / P[:, 2:], atol=1e-10)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), D435ISH.K(), D435ISH.dist(), None, None, None, crit)
    np.testing.assert_allclose(xy, ref.reshape(-1, 2), atol=1e-10)


def test_ray_grid_is_the_back_projection_of_every_pixel():
    small = Intrinsics(8, 6, 5.0, 5.5, 3.7, 2.4, coeffs=(0.05, -0.01, 0.001, 0.0, 0.0))
    xn, yn = small.ray_grid()
    assert xn.shape == (6, 8) and xn.dtype == np.float64
    u, v = 5, 2
    np.testing.assert_allclose([xn[v, u], yn[v, u]], small.pixel_to_xy([[u, v]])[0])
    np.testing.assert_allclose(small.project(np.array([[xn[v, u], yn[v, u], 1.0]]))[0], [u, v], atol=1e-9)


def test_no_distortion_is_the_pinhole_and_short_coefficient_sets_are_padded():
    pin = Intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0, coeffs=())
    np.testing.assert_allclose(pin.project([[0.1, -0.05, 0.5]]), [[440.0, 180.0]])
    four = Intrinsics.from_K(640, 480, D435ISH.K(), D435ISH.coeffs[:4])
    five = Intrinsics.from_K(640, 480, D435ISH.K(), D435ISH.coeffs[:4] + (0.0,))
    P = _points(20, seed=2)
    np.testing.assert_array_equal(four.project(P), five.project(P))


def test_models_it_cannot_represent_are_refused():
    rational = Intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0, coeffs=(0.1, 0, 0, 0, 0, 0.2, 0, 0))
    with pytest.raises(CameraModelError, match="4 or 5 coefficients"):
        rational.project(_points(3))
    with pytest.raises(CameraModelError, match="fx, fy"):
        Intrinsics(640, 480, 0.0, 600.0, 320.0, 240.0).validate()
