"""Frames from a live camera (a stand-in Camera here): new views only when the board moved."""

import numpy as np
import pytest

from fixtures.calib_truth import SIZE, TRUE_DIST, TRUE_K
from calibration.intrinsics import factory_intrinsics
from calibration.live import collect_frames
from calibration.synth import look_at_pose, render_board
from capture.cameras.base import RGBDFrame
from tdcr.calibration_file import CalibrationError
from tdcr.camera import Intrinsics


class StandInCamera:
    """The Camera interface over a fixed list of frames."""

    def __init__(self, images):
        self.images = list(images)
        self.n = 0

    def read(self, timeout_s=1.0):
        if self.n >= len(self.images):
            return None
        img = self.images[self.n]
        self.n += 1
        rgb = np.repeat(img[:, :, None], 3, axis=2)
        return RGBDFrame(self.n, self.n * 33_000_000, self.n * 33_000_000, rgb,
                         np.zeros(img.shape, np.uint16), 1e-4)

    def intrinsics(self):
        return Intrinsics(SIZE[0], SIZE[1], *TRUE_K[[0, 1, 0, 1], [0, 1, 2, 2]], coeffs=tuple(TRUE_DIST))


def test_only_moved_board_views_are_kept(rays, charuco):
    rng = np.random.default_rng(0)
    a = look_at_pose(charuco, 0.3, 10, 5)
    b = look_at_pose(charuco, 0.3, -15, 10, offset_m=(0.03, 0.0))
    imgs = [render_board(charuco, TRUE_K, TRUE_DIST, SIZE, T, rng=rng, rays=rays)[0]
            for T in (a, a, a, b, b)]
    imgs.insert(1, np.full_like(imgs[0], 90))          # a frame without the board
    got = collect_frames(StandInCamera(imgs), 2, charuco, progress=False)
    assert [f.frame_number for f, _ in got] == [1, 5]
    static = collect_frames(StandInCamera(imgs), 2, charuco, static=True, every=1, progress=False)
    assert [f.frame_number for f, _ in static] == [1, 3]
    with pytest.raises(CalibrationError, match="only 2 of 3"):
        collect_frames(StandInCamera(imgs), 3, charuco, progress=False, timeout_s=0.2)


def test_factory_intrinsics_are_the_devices():
    intr = factory_intrinsics(StandInCamera([]))
    assert intr.source == "factory" and intr.fx == TRUE_K[0, 0] and intr.cy == TRUE_K[1, 2]
