"""Depth bias against the board plane, and refusal of a wrong depth unit."""

import numpy as np
import pytest

from fixtures.calib_truth import SIZE, TRUE_DIST, TRUE_K
from calibration.depth import calibrate_depth
from calibration.extrinsics import board_pose
from calibration.synth import look_at_pose, render_board
from tdcr.calibration_file import CalibrationError, IntrinsicsCal

INTR = IntrinsicsCal(SIZE[0], SIZE[1], TRUE_K[0, 0], TRUE_K[1, 1], TRUE_K[0, 2], TRUE_K[1, 2],
                     coeffs=tuple(TRUE_DIST))


def _views(charuco, rays, bias, unit, distances):
    rng = np.random.default_rng(9)
    out = []
    for d in distances:
        T = look_at_pose(charuco, d, 15.0, -10.0)
        img, z = render_board(charuco, TRUE_K, TRUE_DIST, SIZE, T, rng=rng, rays=rays)
        det = charuco.detector().detect(img)
        meas = z + bias + rng.normal(0, 2.5e-3 * d * d, z.shape)   # D435-like: grows with z^2
        raw = np.where(np.isfinite(meas), np.round(meas / unit), 0).astype(np.uint16)
        out.append((raw, board_pose(det, INTR).camera_T_board, det.image_points))
    return out


def test_bias_recovered_and_scale_checked(charuco, rays):
    views = _views(charuco, rays, -0.0018, 1e-4, (0.3, 0.36, 0.42))
    cal, fig = calibrate_depth(views, 1e-4, charuco, INTR)
    assert cal.depth_bias_m == pytest.approx(-0.0018, abs=3e-4)
    assert fig["depth_scale_ratio"] == pytest.approx(1.0, abs=0.01)
    assert cal.depth_bias_err_m is not None and cal.plane_rms_m < 1e-3


def test_wrong_depth_unit_refused(charuco, rays):
    views = _views(charuco, rays, 0.0, 1e-4, (0.3, 0.42))
    with pytest.raises(CalibrationError, match="depth unit"):
        calibrate_depth(views, 1.1e-4, charuco, INTR)      # claims 0.11 mm units for 0.1 mm data
    with pytest.raises(CalibrationError, match="depth unit"):
        calibrate_depth(views[:1], 1e-3, charuco, INTR)    # one view, 1 mm units claimed
