"""Identity ordering/tracking, QC flags and smoothing, on small hand-made inputs."""

import numpy as np

from labeling.identity import IdentityTracker
from labeling.qc import JUMP, OUT_OF_WORKSPACE, JumpDetector, QCParams, confidence, workspace_flags
from labeling.smooth import smooth_points

S = np.array([0.0, 0.025, 0.05, 0.075, 0.1])
DT = 33_333_333


def _chain(theta):
    """Marker pixels (a fake projection) and distances from the base of a bent robot."""
    k = theta / 0.1
    r = (1 - np.cos(k * S)) / k if abs(k) > 1e-9 else np.zeros_like(S)
    z = np.sin(k * S) / k if abs(k) > 1e-9 else S
    uv = np.stack([320 + 1800 * r, 400 - 1800 * z], axis=1)
    return uv, np.hypot(r, z)


def test_orders_from_the_base_without_history():
    tr = IdentityTracker(S)
    uv, dist = _chain(0.8)
    perm = np.array([3, 0, 4, 1, 2])          # detections arrive in any order
    assign, unc = tr.assign(0, uv[perm], dist[perm])
    np.testing.assert_array_equal(perm[assign], np.arange(5))
    assert not unc.any()


def test_tracks_through_motion_and_a_missing_marker():
    tr = IdentityTracker(S)
    for i, th in enumerate(np.linspace(-1.0, 1.0, 30)):
        uv, dist = _chain(th)
        keep = np.arange(5) if i != 12 else np.array([0, 1, 3, 4])
        rng = np.random.default_rng(i)
        perm = rng.permutation(keep)
        assign, unc = tr.assign(i * DT, uv[perm] + rng.normal(0, 0.3, (len(perm), 2)), dist[perm])
        got = np.where(assign >= 0, perm[np.maximum(assign, 0)], -1)
        expect = np.where(np.isin(np.arange(5), keep), np.arange(5), -1)
        np.testing.assert_array_equal(got, expect)
        assert not unc.any()


def test_swapped_geometry_is_flagged_not_silently_accepted():
    tr = IdentityTracker(S)
    uv, dist = _chain(0.3)
    tr.assign(0, uv, dist)
    uv2, dist2 = _chain(0.32)
    # the depth of detections 3 and 4 disagrees with where tracking puts them: one cue is wrong
    d_bad = dist2.copy()
    d_bad[[3, 4]] = d_bad[[4, 3]]
    assign, unc = tr.assign(DT, uv2, d_bad)
    assert unc[3] and unc[4]


def test_two_equidistant_candidates_are_uncertain():
    tr = IdentityTracker(S[:2])
    uv = np.array([[100.0, 100.0], [100.0, 140.0]])
    a0, _ = tr.assign(0, uv, np.array([0.0, 0.025]))
    np.testing.assert_array_equal(a0, [0, 1])
    # both markers jump to halfway positions: no cue separates the two assignments
    mid = np.array([[100.0, 120.0], [100.0, 120.0]])
    _, unc = tr.assign(DT, mid + [[0.0, 0.0], [0.0, 0.01]], np.array([np.nan, np.nan]))
    assert unc.all()


def test_workspace_and_jump_flags():
    p = QCParams()
    pts = np.stack([np.zeros(5), np.zeros(5), S], axis=1)
    valid = np.ones(5, bool)
    assert not workspace_flags(pts, valid, S, p).any()
    far = pts.copy()
    far[4] = [0.0, 0.0, 0.13]                   # farther from the base than the backbone is long
    f = workspace_flags(far, valid, S, p)
    assert f[4] & OUT_OF_WORKSPACE and f[3] & OUT_OF_WORKSPACE and not f[0]
    jd = JumpDetector(5, p)
    assert not jd(0, pts, valid).any()
    moved = pts.copy()
    moved[2, 0] += 0.001                        # 1 mm in one frame: plausible
    moved[3, 0] += 0.03                         # 30 mm in one frame: not
    f = jd(DT, moved, valid)
    assert f[3] & JUMP and not f[2] & JUMP
    c = confidence(f, np.ones(5), np.full(5, 1e-4), np.full(5, 0.3))
    assert c[3] < 0.5 * c[2] and np.all((0 <= c) & (c <= 1))


def test_smoothing_reduces_noise_but_keeps_a_step():
    rng = np.random.default_rng(0)
    t = np.arange(60) * DT
    truth = np.zeros((60, 3))
    truth[:, 0] = np.linspace(0, 0.01, 60)
    truth[30:, 1] += 0.008                      # a real 8 mm step at frame 30
    noisy = truth + rng.normal(0, 0.0003, truth.shape)
    ok = np.ones(60, bool)
    sm = smooth_points(t, noisy, ok, half_window=4)
    err_raw = np.linalg.norm(noisy - truth, axis=1)
    err_sm = np.linalg.norm(sm - truth, axis=1)
    away = np.r_[5:25, 35:55]
    assert np.sqrt(np.mean(err_sm[away] ** 2)) < 0.7 * np.sqrt(np.mean(err_raw[away] ** 2))
    # at the step no point is pulled towards the other side by more than the noise
    assert err_sm[28:33].max() < 0.0015
    np.testing.assert_array_equal(smooth_points(t, noisy, ok, 0), noisy)
