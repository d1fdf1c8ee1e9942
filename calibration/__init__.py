"""Rig calibration: intrinsics, camera-to-base extrinsics, depth, encoders, clock, marker colours.

The file format is `calibration.model`; `tdcr calibrate ...` is `calibration.cli`.
"""

from calibration.model import (  # noqa: F401
    SCHEMA_VERSION, Calibration, CalibrationError, ClockCal, DepthCal, EncoderCal, ExtrinsicsCal,
    IntrinsicsCal, MarkerColourModel, load_calibration, new_calibration, save_calibration,
)
