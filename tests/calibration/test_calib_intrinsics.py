"""Intrinsics from a folder of chessboard photographs (as in OpenCV's tutorial: 9x6 inner
corners) and from ChArUco frames, against a camera the calibration did not see."""

import cv2
import numpy as np
import pytest

from calibration.boards import BoardSpec, Detection
from calibration.intrinsics import (
    IntrinsicsConfig, View, calibrate_views, detect_views, intrinsics_from_folder, intrinsics_from_frames,
)
from tdcr.calibration_file import CalibrationError
from calibration.synth import random_views, render_board
from fixtures.calib_truth import SIZE, TRUE_DIST, TRUE_K


def _check(cal, tol_rel=0.005):
    assert abs(cal.fx / TRUE_K[0, 0] - 1) < tol_rel
    assert abs(cal.fy / TRUE_K[1, 1] - 1) < tol_rel
    assert abs(cal.cx - TRUE_K[0, 2]) < 0.005 * TRUE_K[0, 0]
    assert abs(cal.cy - TRUE_K[1, 2]) < 0.005 * TRUE_K[1, 1]
    # the whole model judged where it matters: where it puts image points. Rays through a grid
    # over the image (true camera) are projected with the calibrated model.
    u, v = np.meshgrid(np.linspace(40, SIZE[0] - 40, 9), np.linspace(30, SIZE[1] - 30, 7))
    pix = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    xy = cv2.undistortPoints(pix, TRUE_K, TRUE_DIST, None, None, None, crit).reshape(-1, 2)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cal.K(), cal.dist())
    err = np.linalg.norm(back.reshape(-1, 2) - pix.reshape(-1, 2), axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 1.0 and err.max() < 2.0, (err.max(), cal)


def test_chessboard_folder_like_opencv_tutorial(chessboard_folder):
    cal = intrinsics_from_folder(chessboard_folder, BoardSpec("chessboard", 9, 6, 0.024), progress=False)
    assert cal.source == "chessboard" and cal.n_views >= 8
    assert cal.rms_px < 0.3 and len(cal.per_view_rms_px) == cal.n_views
    _check(cal)


def test_wrong_pattern_size_finds_nothing(chessboard_folder, tmp_path):
    for p in sorted(chessboard_folder.glob("*.jpg"))[:3]:
        (tmp_path / p.name).write_bytes(p.read_bytes())
    with pytest.raises(CalibrationError, match="usable board views"):
        intrinsics_from_folder(tmp_path, BoardSpec("chessboard", 8, 6, 0.024), progress=False)


def test_corrupt_image_is_named(tmp_path):
    (tmp_path / "a.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(CalibrationError, match="a.png"):
        intrinsics_from_folder(tmp_path, BoardSpec("chessboard", 9, 6, 0.024), progress=False)


@pytest.fixture(scope="module")
def charuco_views(rays, charuco):
    rng = np.random.default_rng(3)
    frames = [render_board(charuco, TRUE_K, TRUE_DIST, SIZE, T, rng=rng, rays=rays)[0]
              for T in random_views(charuco, 14, rng)]
    return frames


def test_charuco_frames(charuco_views, charuco):
    cal = intrinsics_from_frames(charuco_views, charuco, progress=False)
    assert cal.source == "charuco"
    _check(cal)


def test_outlier_view_rejected_and_bad_result_refused(charuco_views, charuco):
    views, size, _ = detect_views(((f"f{i}", f) for i, f in enumerate(charuco_views)), charuco, False)
    rng = np.random.default_rng(0)
    d = views[0].detection
    smeared = Detection(d.image_points + rng.normal(0, 2.0, d.image_points.shape), d.object_points, d.ids)
    cal = calibrate_views(views + [View("smeared", smeared)], size, "charuco")
    assert cal.rejected_views == ("smeared",)
    _check(cal)
    with pytest.raises(CalibrationError, match="RMS reprojection error"):
        calibrate_views(views, size, "charuco", IntrinsicsConfig(max_rms_px=0.005))
    with pytest.raises(CalibrationError, match="need at least"):
        calibrate_views(views[:3], size, "charuco")
