"""The labels sidecar `<session>.labels.mcap`: /labels/markers_2d, /labels/markers_3d, /labels/qc.

Written to a temporary file beside the target and renamed over it only when finished, so a
sidecar is always complete and the raw recording is never opened for writing. Points of markers
that are not valid are NaN (a consumer that ignores `valid` gets NaN, not a plausible zero).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CircleAnnotation_pb2 import CircleAnnotation
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from google.protobuf.timestamp_pb2 import Timestamp

from labeling.errors import LabelError
from labeling.frame import FrameLabel
from labeling.qc import reasons
from tdcr import messages as M
from tdcr.recording import WriterError
from tdcr.recording import writer as RW

_OK = Color(r=0.1, g=0.9, b=0.2, a=1.0)
_FLAGGED = Color(r=1.0, g=0.6, b=0.0, a=1.0)
_INVALID = Color(r=1.0, g=0.1, b=0.1, a=1.0)
_SHORT = {"MISSING": "miss", "OCCLUDED": "occ", "DEPTH_INVALID": "depth", "JUMP": "jump",
          "IDENTITY_UNCERTAIN": "id?", "OUT_OF_WORKSPACE": "ws"}


def _stamp(t: int) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(t))
    return ts


def annotations(lab: FrameLabel) -> ImageAnnotations:
    msg = ImageAnnotations()
    ts = _stamp(lab.timestamp)
    strip = PointsAnnotation(timestamp=ts, type=PointsAnnotation.LINE_STRIP, thickness=1.0,
                             outline_color=Color(r=0.2, g=0.8, b=1.0, a=0.8))
    for k in range(len(lab.flags)):
        if np.isnan(lab.pixels[k, 0]):
            continue
        u, v = float(lab.pixels[k, 0]), float(lab.pixels[k, 1])
        col = _INVALID if not lab.valid[k] else (_FLAGGED if lab.flags[k] else _OK)
        r = float(lab.radius_px[k])
        msg.circles.append(CircleAnnotation(
            timestamp=ts, position=Point2(x=u, y=v), diameter=2 * (4.0 if math.isnan(r) else r),
            thickness=1.5, outline_color=col))
        text = str(k) + "".join(" " + _SHORT.get(n, n) for n in reasons(int(lab.flags[k])))
        msg.texts.append(TextAnnotation(timestamp=ts, position=Point2(x=u + 8, y=v - 8), text=text,
                                        font_size=12.0, text_color=col,
                                        background_color=Color(r=0, g=0, b=0, a=0.5)))
        if lab.valid[k]:
            strip.points.append(Point2(x=u, y=v))
    if len(strip.points) >= 2:
        msg.points.append(strip)
    return msg


def markers3d(lab: FrameLabel) -> Any:
    return M.Markers3D(
        timestamp=lab.timestamp, frame_number=lab.frame_number,
        points_base=lab.points_base.ravel().tolist(), points_camera=lab.points_camera.ravel().tolist(),
        pixels=lab.pixels.ravel().tolist(), valid=[bool(v) for v in lab.valid],
        confidence=[float(c) for c in lab.confidence], flags=[int(f) for f in lab.flags])


def label_qc(lab: FrameLabel) -> Any:
    ff = lab.frame_flags
    return M.LabelQC(timestamp=lab.timestamp, frame_number=lab.frame_number, flags=ff,
                     n_valid=int(lab.valid.sum()), reasons=reasons(ff))


class SidecarWriter:
    """The labels of one session, through the recording layer's atomic sidecar writer."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._w = RW.SidecarWriter(self.path)
        except WriterError as exc:
            raise LabelError(f"{self.path}: cannot create the sidecar: {exc}") from None
        self.tmp = self._w.tmp
        self.frames = 0

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        self._w.metadata(name, data)

    def write(self, lab: FrameLabel) -> None:
        t = lab.timestamp
        self._w.write_message(M.TOPIC_LABELS_2D, annotations(lab), t)
        self._w.write_message(M.TOPIC_LABELS_3D, markers3d(lab), t)
        self._w.write_message(M.TOPIC_LABELS_QC, label_qc(lab), t)
        self.frames += 1

    def close(self) -> Path:
        return self._w.close()

    def abort(self) -> None:
        self._w.abort()
