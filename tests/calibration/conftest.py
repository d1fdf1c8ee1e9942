"""Shared fixtures of the calibration tests: a D435-like colour camera with a lens, boards."""

import cv2
import numpy as np
import pytest

from fixtures.calib_truth import SIZE, TRUE_DIST, TRUE_K
from calibration.boards import BoardSpec
from calibration.synth import PhotoStyle, pixel_rays, random_views, render_board


@pytest.fixture(scope="session")
def rays():
    return pixel_rays(TRUE_K, TRUE_DIST, *SIZE, ss=3)


@pytest.fixture(scope="session")
def charuco():
    return BoardSpec("charuco", 7, 5, 0.03, 0.022, "5X5_100")


@pytest.fixture(scope="session")
def chessboard_folder(tmp_path_factory, rays):
    """Photographs as a phone or webcam gives them: JPEG, perspective, blur, noise, uneven light."""
    spec = BoardSpec("chessboard", 9, 6, 0.024)
    rng = np.random.default_rng(7)
    folder = tmp_path_factory.mktemp("chessboard_photos")
    for i, T in enumerate(random_views(spec, 14, rng, distance_m=(0.38, 0.6), max_tilt_deg=35,
                                         spread=(0.2, 0.12))):
        style = PhotoStyle(blur_sigma_px=rng.uniform(0.5, 1.1), noise_sigma=rng.uniform(1.0, 3.0),
                           gradient=rng.uniform(0.1, 0.4))
        img, _ = render_board(spec, TRUE_K, TRUE_DIST, SIZE, T, style, rng, rays=rays)
        cv2.imwrite(str(folder / f"left{i:02d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    (folder / "notes.txt").write_text("not an image")
    return folder
