"""Rig calibration: intrinsics, camera-to-base extrinsics, depth, encoders, clock, marker colours.

The procedures live here; the file they write is `tdcr.calibration_file`; `tdcr calibrate ...` is
`calibration.cli`.
"""
