"""The synthetic camera the calibration tests calibrate (its truth is only read by the checks)."""

import numpy as np

TRUE_K = np.array([[611.3, 0.0, 318.7], [0.0, 610.2, 243.4], [0.0, 0.0, 1.0]])
TRUE_DIST = np.array([0.11, -0.23, 0.0008, -0.0006, 0.09])
SIZE = (640, 480)
