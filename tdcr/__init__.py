"""TDCR shape-sensing toolkit, the ground floor: the contracts every package shares.

Clocks, message schemas and topics, the camera model, transforms, the robot and load
descriptions, the calibration file and the atomic file writer (and, one floor up, the recording
layer). Nothing here imports another package of the toolkit; see docs/design.md.
"""

__version__ = "0.1.0"
