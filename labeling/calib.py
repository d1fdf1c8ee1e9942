"""What the labeller takes from a recording's calibration and robot description.

The calibration file is the calibration engineer's `tdcr.calibration_file.Calibration` (attachment
`calibration.json`); the robot description is `tdcr.robot.RobotConfig.to_dict()` (attachment
`robot.json`). Missing sections fail here with the section named, before any frame is read.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from labeling.camera import CameraModel
from labeling.colour import build_lut, swap_order
from labeling.errors import LabelError

CALIBRATION_ATTACHMENT = "calibration.json"
ROBOT_ATTACHMENT = "robot.json"


@dataclass
class LabelCalibration:
    camera: CameraModel
    depth_scale_m: float
    depth_bias_m: float
    base_T_camera: np.ndarray
    colour_model: Any
    lut_rgb: np.ndarray
    lut_bgr: np.ndarray
    calibration_id: str = ""

    def lut(self, order: str) -> np.ndarray:
        return self.lut_bgr if order == "bgr" else self.lut_rgb


class _Swapped:
    """A colour model seen through BGR images (so JPEG frames need no conversion)."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def mask(self, bgr: np.ndarray) -> np.ndarray:
        return self.model.mask(np.ascontiguousarray(np.asarray(bgr)[..., ::-1]))


_LUTS: dict[str, np.ndarray] = {}


def _lut_for(model: Any) -> np.ndarray:
    """Colour tables are built once per colour model per process (sessions of one rig share it)."""
    key = repr(model)
    if key not in _LUTS:
        if len(_LUTS) > 8:
            _LUTS.clear()
        _LUTS[key] = build_lut(model)
    return _LUTS[key]


def label_calibration(cal: Any, source: str) -> LabelCalibration:
    """From a tdcr.calibration_file.Calibration (or anything with the same sections)."""
    from tdcr.calibration_file import CalibrationError

    try:
        intr = cal.require("intrinsics")
        depth = cal.require("depth")
        ext = cal.require("extrinsics")
        markers = cal.require("markers")
    except CalibrationError as exc:
        raise LabelError(f"{source}: {exc}") from None
    cam = CameraModel(int(intr.width), int(intr.height), intr.K(), intr.dist())
    lut = _lut_for(markers)
    return LabelCalibration(
        camera=cam, depth_scale_m=float(depth.depth_scale_m), depth_bias_m=float(depth.depth_bias_m),
        base_T_camera=np.asarray(ext.matrix(), dtype=float), colour_model=markers,
        lut_rgb=lut, lut_bgr=swap_order(lut), calibration_id=cal.id)


def calibration_from_bytes(data: bytes, source: str) -> LabelCalibration:
    from tdcr.calibration_file import Calibration, CalibrationError

    try:
        cal = Calibration.from_json(data, source=source)
    except CalibrationError as exc:
        raise LabelError(str(exc)) from None
    return label_calibration(cal, source)


@dataclass(frozen=True)
class RobotGeometry:
    marker_s: tuple[float, ...]
    marker_radius: float
    length: float
    disk_radius: float = 0.0

    @classmethod
    def from_dict(cls, d: Any, source: str) -> "RobotGeometry":
        if not isinstance(d, dict):
            raise LabelError(f"{source}: robot description must be a JSON object")
        for key in ("marker_s", "marker_radius", "length"):
            if key not in d:
                raise LabelError(f"{source}: robot description has no field {key!r}")
        try:
            ms = tuple(float(v) for v in d["marker_s"])
            r, L = float(d["marker_radius"]), float(d["length"])
            disk = float(d.get("disk_radius", 0.0))
        except (TypeError, ValueError) as exc:
            raise LabelError(f"{source}: robot description: bad number ({exc})") from None
        if not ms or any(b <= a for a, b in zip(ms, ms[1:])):
            raise LabelError(f"{source}: field 'marker_s' must be increasing arc lengths, got {list(ms)}")
        if not (0 < r < 0.05) or not (0 < L < 5):
            raise LabelError(f"{source}: fields 'marker_radius' ({r}) / 'length' ({L}) out of range (metres?)")
        return cls(ms, r, L, disk)

    @classmethod
    def from_bytes(cls, data: bytes, source: str) -> "RobotGeometry":
        try:
            doc = json.loads(data)
        except (ValueError, UnicodeDecodeError) as exc:
            raise LabelError(f"{source}: not valid JSON ({exc})") from None
        return cls.from_dict(doc, source)
