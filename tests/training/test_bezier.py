"""Bezier shape (paper II-C): fits recover curves with known control points; backbone errors."""

from __future__ import annotations

import numpy as np
import pytest

from training import bezier as B


def _controls(n: int, seed: int = 0) -> np.ndarray:
    """Random smooth 4th-order curves from the origin, ~0.1 m long, as the robot's shapes are."""
    rng = np.random.default_rng(seed)
    c = np.zeros((n, 5, 3))
    c[:, 1:, 2] = np.array([0.025, 0.05, 0.075, 0.1])
    c[:, 2:, :2] += rng.normal(0, 0.012, (n, 3, 2)) * np.array([1, 2, 3])[None, :, None]
    c[:, 1:, :] += rng.normal(0, 0.002, (n, 4, 3))
    return c


def test_bernstein_is_a_partition_of_unity_and_ends_at_the_end_points():
    t = np.linspace(0, 1, 11)
    b = B.bernstein(t)
    np.testing.assert_allclose(b.sum(-1), 1.0)
    c = _controls(3)
    pts = B.evaluate(c, np.array([0.0, 1.0]))
    np.testing.assert_allclose(pts[:, 0], c[:, 0])
    np.testing.assert_allclose(pts[:, 1], c[:, -1])


def test_fit_recovers_known_controls_from_enough_points():
    c = _controls(20, seed=1)
    t = np.array([0.05, 0.25, 0.45, 0.65, 0.85, 1.0])
    pts = B.evaluate(c, t)
    fitted = B.fit(pts, t, smoothing=0.0)
    np.testing.assert_allclose(fitted, c, atol=1e-9)
    # the default (tiny) smoothing changes nothing measurable when the points determine the curve
    np.testing.assert_allclose(B.fit(pts, t), c, atol=2e-6)
    assert np.all(fitted[:, 0] == 0.0)                     # the base stays at the robot_base origin


def test_fit_with_per_frame_parameters_and_a_moved_base():
    c = _controls(5, seed=2)
    c += np.array([0.01, -0.02, 0.003])
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0.1, 1.0, (5, 5)), axis=1)
    fitted = B.fit(B.evaluate(c, t), t, base=c[:, 0], smoothing=0.0)
    np.testing.assert_allclose(fitted, c, atol=1e-9)


def test_three_points_give_a_curve_through_them():
    """The paper's markers 3-5: the curve interpolates them and the base, and bends least."""
    c = _controls(10, seed=4)
    t = B.parameters(np.array([0.045, 0.065, 0.085]), 0.1)
    pts = B.evaluate(c, t)
    fitted = B.fit(pts, t)
    np.testing.assert_allclose(B.evaluate(fitted, t), pts, atol=1e-6)
    # a constant-curvature-like arc sampled at 3 points is recovered closely along its whole length
    s = np.linspace(0, 0.1, 41)
    theta = 0.8
    arc = np.stack([(1 - np.cos(theta * s / 0.1)) / (theta / 0.1), 0 * s, np.sin(theta * s / 0.1) / (theta / 0.1)], -1)
    ka = np.array([0.045, 0.065, 0.085])
    kp = np.stack([(1 - np.cos(theta * ka / 0.1)) / (theta / 0.1), 0 * ka, np.sin(theta * ka / 0.1) / (theta / 0.1)], -1)
    arc_fit = B.fit(kp[None], B.parameters(ka, 0.1))
    err = B.backbone_errors(arc_fit, s, arc[None], 0.1)
    assert err.max() < 0.3e-3                                # ~0.1 mm from 3 points and the base


def test_base_tangent_pins_the_first_control_point():
    c = _controls(6, seed=5)
    c[:, 1, :2] = 0.0                                         # curves that leave the base along z
    t = np.array([0.2, 0.4, 0.6, 0.8, 1.0])
    fitted = B.fit(B.evaluate(c, t), t, base_tangent=np.array([0.0, 0.0, 1.0]), smoothing=0.0)
    np.testing.assert_allclose(fitted, c, atol=1e-9)
    free = B.fit(B.evaluate(c, t)[:, 2:], t[2:], base_tangent=np.array([0.0, 0.0, 1.0]))
    assert np.allclose(free[:, 1, :2], 0.0)


def test_closest_point_reparameterisation_reduces_the_residual():
    """Points whose arc-length parameters are off: re-parameterising fits them better."""
    c = _controls(8, seed=6)
    t_true = np.array([0.1, 0.3, 0.5, 0.7, 0.9, 1.0])
    pts = B.evaluate(c, t_true)
    t_guess = np.clip(t_true + np.array([0.04, -0.03, 0.03, -0.04, 0.02, 0.0]), 0, 1)
    r0 = np.linalg.norm(B.evaluate(B.fit(pts, t_guess), t_guess) - pts, axis=-1).mean()
    fitted = B.fit(pts, t_guess, iterations=5)
    tc = B.closest_parameters(fitted, pts, t_guess)
    r5 = np.linalg.norm(B.evaluate(fitted, tc) - pts, axis=-1).mean()
    assert r5 < 0.5 * r0


def test_backbone_error_of_the_exact_curve_is_zero_and_of_a_shifted_one_is_the_shift():
    c = _controls(4, seed=7)
    s = np.linspace(0, 0.1, 25)
    truth = B.evaluate(c, s / 0.1)
    e = B.backbone_errors(c, s, truth, 0.1)
    assert e.shape == (4, 25) and e.max() < 1e-12
    shifted = c + np.array([0.0, 0.001, 0.0])
    summ = B.error_summary(B.backbone_errors(shifted, s, truth, 0.1))
    assert summ["mean"] == pytest.approx(0.001) and summ["max"] == pytest.approx(0.001)
    assert summ["tip_mean"] == pytest.approx(0.001)
    prof = B.error_profile(B.backbone_errors(shifted, s, truth, 0.1))
    np.testing.assert_allclose(prof["mean"], 0.001)
    np.testing.assert_allclose(prof["p95"], 0.001)


def test_bad_inputs():
    with pytest.raises(ValueError, match="outside"):
        B.parameters(np.array([0.05, 0.12]), 0.1)
    with pytest.raises(ValueError, match="length"):
        B.parameters(np.array([0.05]), 0.0)
    with pytest.raises(ValueError, match="points"):
        B.fit(np.zeros((3, 3)), np.zeros(3))
