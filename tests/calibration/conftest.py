"""Shared synthetic camera for the calibration tests (a D435-like colour camera with a lens)."""

import numpy as np
import pytest

from calibration.boards import BoardSpec
from calibration.synth import pixel_rays

TRUE_K = np.array([[611.3, 0.0, 318.7], [0.0, 610.2, 243.4], [0.0, 0.0, 1.0]])
TRUE_DIST = np.array([0.11, -0.23, 0.0008, -0.0006, 0.09])
SIZE = (640, 480)


@pytest.fixture(scope="session")
def rays():
    return pixel_rays(TRUE_K, TRUE_DIST, *SIZE, ss=3)


@pytest.fixture(scope="session")
def charuco():
    return BoardSpec("charuco", 7, 5, 0.03, 0.022, "5X5_100")
