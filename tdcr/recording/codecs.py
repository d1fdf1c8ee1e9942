"""The codecs between recorded messages and numpy: colour and depth images, camera calibration,
/tf transforms and quaternions, events, message times. Every stage encodes and decodes through
these (the writer's builders, the reader's decoders), so a colour image is decoded in one place
and a quaternion converted in one.

Builders take numpy arrays in SI units and return protobuf messages (or `Pieces`, a message
serialised with an image's pixels kept as their own buffer so the writer copies them once).
Decoders take a parsed message and a `where` (file, topic, time) for their error messages.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp

from tdcr import messages as M
from tdcr.camera import Intrinsics
from tdcr.transforms import quaternion_to_rotation, rotation_to_quaternion  # noqa: F401 (re-exported)
from tdcr.recording.errors import RecordingError, WriterError

LOG_LEVELS = {"debug": Log.DEBUG, "info": Log.INFO, "warning": Log.WARNING, "error": Log.ERROR,
              "fatal": Log.FATAL}


# ---------------------------------------------------------------- builders

def _stamp(t_ns: int) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(t_ns))
    return ts


# ---------------------------------------------------------------- message builders

def color_message(rgb: np.ndarray, t_ns: int, cfg: Any) -> Any:
    """/camera/color: JPEG CompressedImage or rgb8 RawImage of an HxWx3 uint8 RGB image
    (`cfg.color_format` "jpeg" or "raw", `cfg.jpeg_quality`)."""
    _check_color(rgb)
    if cfg.color_format == "jpeg":
        return CompressedImage(timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA,
                               data=encode_jpeg(rgb, cfg.jpeg_quality).tobytes(), format="jpeg")
    h, w, _ = rgb.shape
    return RawImage(timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA, width=w, height=h,
                    encoding="rgb8", step=3 * w, data=np.ascontiguousarray(rgb).tobytes())


def encoded_color_message(rgb: np.ndarray, t_ns: int, cfg: Any) -> Pieces:
    """color_message, serialised with the image bytes copied once (the daemon's path)."""
    _check_color(rgb)
    if cfg.color_format == "jpeg":
        return _with_bytes_field(CompressedImage, "data", encode_jpeg(rgb, cfg.jpeg_quality),
                                 timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA, format="jpeg")
    h, w, _ = rgb.shape
    return _with_bytes_field(RawImage, "data", np.ascontiguousarray(rgb), timestamp=_stamp(t_ns),
                             frame_id=M.FRAME_CAMERA, width=w, height=h, encoding="rgb8", step=3 * w)


def _check_color(rgb: np.ndarray) -> None:
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise WriterError(f"colour image must be HxWx3 uint8, got {rgb.shape} {rgb.dtype}")


_scratch = threading.local()


def encode_jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    """JPEG bytes (a uint8 array) of an RGB image, as a recording holds them. OpenCV encodes BGR: the swapped copy goes
    into this thread's scratch image, reused while the size stays (a fresh 0.9 MB array a
    frame is most of what the swap costs)."""
    bgr = getattr(_scratch, "bgr", None)
    if bgr is None or bgr.shape != rgb.shape:
        bgr = _scratch.bgr = np.empty(rgb.shape, np.uint8)
    cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR, dst=bgr)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise WriterError("JPEG encoding failed")
    return buf


def depth_message(depth: np.ndarray, t_ns: int) -> RawImage:
    """/camera/depth: 16UC1 RawImage in depth units (scale in /camera/depth channel metadata)."""
    _check_depth(depth)
    h, w = depth.shape
    return RawImage(timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA, width=w, height=h,
                    encoding="16UC1", step=2 * w,
                    data=np.ascontiguousarray(depth, dtype="<u2").tobytes())


def _check_depth(depth: np.ndarray) -> None:
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise WriterError(f"depth image must be HxW uint16, got {depth.shape} {depth.dtype}")


@dataclass(frozen=True)
class Encoded:
    """A protobuf message already serialised (`data`), of class `type`: what RecordingWriter
    writes as is, so an image's pixels are copied once into the message bytes."""

    type: Any
    data: bytes


class Pieces:
    """A serialised protobuf message kept as the buffers it is made of (head, field key and
    length, the pixels, tail), of class `type`: RecordingWriter copies each straight into the
    chunk it writes, so a frame's pixels are copied once in all (a joined `Encoded` was copied
    twice, both times holding the interpreter lock: 614 KB of depth a frame). `data` joins
    them, for anyone who wants the bytes; the pixels' buffer must not change until written."""

    __slots__ = ("type", "parts", "size")

    def __init__(self, type_: Any, parts: tuple, size: int) -> None:
        self.type, self.parts, self.size = type_, parts, size

    @property
    def data(self) -> bytes:
        return b"".join(self.parts)


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


# (class, field name) -> (field number, {other field: number}); the descriptors' lookups once
_FIELD_NUMBERS: dict[tuple[Any, str], tuple[int, dict[str, int]]] = {}


def _field_numbers(cls: Any, field: str) -> tuple[int, dict[str, int]]:
    known = _FIELD_NUMBERS.get((cls, field))
    if known is None:
        by_name = cls.DESCRIPTOR.fields_by_name
        known = _FIELD_NUMBERS[(cls, field)] = (by_name[field].number,
                                                 {k: f.number for k, f in by_name.items()})
    return known


def _with_bytes_field(cls: Any, field: str, payload: Any, **fields: Any) -> Pieces:
    """cls(field=payload, **fields) serialised, as pieces: the payload (any buffer) is not
    copied here but where the writer puts the message into its chunk.

    Protobuf writes fields in field-number order; the fields numbered below the payload's are
    serialised by the library before it and those above after it, so the bytes are the
    library's own (tests/capture/test_capture_writer_paths.py checks them)."""
    number, nums = _field_numbers(cls, field)
    head = cls(**{k: v for k, v in fields.items() if nums[k] < number}).SerializeToString()
    tail = cls(**{k: v for k, v in fields.items() if nums[k] > number}).SerializeToString()
    body = memoryview(payload)
    if not body.nbytes:                      # proto3 leaves an empty bytes field out
        return Pieces(cls, (head, tail), len(head) + len(tail))
    body = body.cast("B")
    key = _varint(number << 3 | 2) + _varint(body.nbytes)
    return Pieces(cls, (head, key, body, tail), len(head) + len(key) + body.nbytes + len(tail))


def encoded_depth_message(depth: np.ndarray, t_ns: int) -> Pieces:
    """depth_message, serialised with the pixels copied once (the daemon's per-frame path)."""
    _check_depth(depth)
    h, w = depth.shape
    return _with_bytes_field(RawImage, "data", np.ascontiguousarray(depth, dtype="<u2"),
                             timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA, width=w, height=h,
                             encoding="16UC1", step=2 * w)


def calibration_message(intr: Any, t_ns: int) -> CameraCalibration:
    """/camera/calibration of colour intrinsics (width, height, fx, fy, cx, cy, model, coeffs);
    distortion as plumb_bob (k1 k2 p1 p2 k3)."""
    K = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
    P = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    D = list(intr.coeffs)
    model = "plumb_bob" if intr.model in ("brown_conrady", "inverse_brown_conrady", "plumb_bob", "none") else intr.model
    return CameraCalibration(timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA, width=intr.width,
                             height=intr.height, distortion_model=model, D=D, K=K,
                             R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=P)


def tf_message(base_T_camera: np.ndarray, t_ns: int) -> FrameTransform:
    """/tf: parent camera_color, child robot_base; the pose of robot_base in camera_color
    (camera_T_base, the inverse of the calibration's base_T_camera), Foxglove's convention."""
    T = np.asarray(base_T_camera, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise WriterError(f"base_T_camera must be a finite 4x4 matrix, got shape {T.shape}")
    cam_T_base = np.linalg.inv(T)
    x, y, z, w = rotation_to_quaternion(cam_T_base[:3, :3])
    tf = FrameTransform(timestamp=_stamp(t_ns), parent_frame_id=M.FRAME_CAMERA, child_frame_id=M.FRAME_BASE)
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in cam_T_base[:3, 3])
    tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = x, y, z, w
    return tf


def event_message(t_ns: int, level: str, name: str, text: str) -> Log:
    """/rig/events: foxglove.Log; `name` is the event kind (frame_drop, serial_gap, ...)."""
    return Log(timestamp=_stamp(t_ns), level=LOG_LEVELS.get(level, Log.INFO), message=text, name=name)




# ---------------------------------------------------------------- decoders

_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)     # OpenCV >= 4.10 decodes JPEG to RGB


def stamp_ns(msg: Any, log_time: int) -> int:
    """A message's own time (a protobuf Timestamp or int ns field `timestamp`), else its log time."""
    ts = getattr(msg, "timestamp", None)
    if ts is not None and hasattr(ts, "seconds"):
        v = int(ts.seconds) * 1_000_000_000 + int(ts.nanos)
        return v if v else int(log_time)
    return int(ts) if ts else int(log_time)


def color_payload(msg: Any, where: str) -> tuple[str, Any]:
    """(format, payload) of a /camera/color message without decoding it: ("jpeg"|"png", bytes)
    of a CompressedImage, ("rgb8"|"bgr8", HxWx3 uint8 view) of a RawImage."""
    if hasattr(msg, "format"):                           # foxglove.CompressedImage
        fmt = (msg.format or "jpeg").lower()
        if fmt not in ("jpeg", "jpg", "png"):
            raise RecordingError(f"{where}: colour format {msg.format!r} not supported (jpeg, png)")
        return fmt, msg.data
    rows = _raw_rows(msg, ("rgb8", "bgr8"), 3, "colour", "rgb8 or bgr8 (or jpeg)", where)
    return msg.encoding, rows.reshape(msg.height, msg.width, 3)


def _raw_rows(msg: Any, encodings: tuple[str, ...], px_bytes: int, what: str, expected: str,
              where: str) -> np.ndarray:
    """The pixel rows of a RawImage, uint8 [height, width * px_bytes] (a view of its bytes),
    after checking its encoding and that its data holds `height` rows of `step` bytes."""
    if msg.encoding not in encodings:
        raise RecordingError(f"{where}: {what} encoding {msg.encoding!r}, expected {expected}")
    h, w, step = msg.height, msg.width, msg.step or px_bytes * msg.width
    data = msg.data                   # each read of a bytes field is a fresh copy of it
    if len(data) < h * step or step < px_bytes * w:
        raise RecordingError(f"{where}: {what} image {w}x{h} step {step} needs {h * step} bytes, "
                             f"has {len(data)}")
    return np.frombuffer(data, np.uint8, count=h * step).reshape(h, step)[:, : px_bytes * w]


def decode_color_payload(fmt: str, data: Any, where: str, order: str | None = None) -> tuple[np.ndarray, str]:
    """(HxWx3 uint8 image, its channel order "rgb" or "bgr") of a color_payload. With `order`
    None the image stays as stored (JPEG/PNG decode to BGR, no conversion); "rgb" or "bgr" asks
    for that order. A raw image is a view of the message's bytes."""
    if isinstance(data, np.ndarray):
        img, have = data, ("bgr" if fmt == "bgr8" else "rgb")
    else:
        buf = np.frombuffer(data, np.uint8)
        if order == "rgb" and _IMREAD_RGB is not None:
            img = cv2.imdecode(buf, _IMREAD_RGB) if buf.size else None
            have = "rgb"
        else:
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
            have = "bgr"
        if img is None or img.ndim != 3:
            raise RecordingError(f"{where}: {fmt} image does not decode")
    if order is None or order == have:
        return img, have
    if img is data:
        return img[..., ::-1], order
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB if order == "rgb" else cv2.COLOR_RGB2BGR), order


def decode_color(msg: Any, where: str, order: str | None = "rgb") -> np.ndarray:
    """The HxWx3 uint8 image of a /camera/color message, in channel order `order`."""
    fmt, data = color_payload(msg, where)
    return decode_color_payload(fmt, data, where, order)[0]


def decode_depth(msg: Any, where: str) -> np.ndarray:
    """The HxW uint16 image (depth units) of a /camera/depth RawImage: a view of its bytes."""
    return _raw_rows(msg, ("16UC1", "mono16"), 2, "depth", "16UC1", where).view("<u2")


def transform_matrix(tf: Any) -> np.ndarray:
    """parent_T_child (4x4) of a foxglove.FrameTransform: the pose of the child in the parent."""
    q = tf.rotation
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(q.x, q.y, q.z, q.w)
    T[:3, 3] = (tf.translation.x, tf.translation.y, tf.translation.z)
    return T


def camera_T_base(tf: Any) -> np.ndarray | None:
    """camera_color_T_robot_base of a /tf message between those two frames (either way round),
    None for a transform between other frames."""
    if tf.parent_frame_id == M.FRAME_CAMERA and tf.child_frame_id == M.FRAME_BASE:
        return transform_matrix(tf)
    if tf.parent_frame_id == M.FRAME_BASE and tf.child_frame_id == M.FRAME_CAMERA:
        return np.linalg.inv(transform_matrix(tf))
    return None


def _intrinsics(width: int, height: int, K: np.ndarray, D, model: str) -> Intrinsics:
    """The recorded figures as the one camera model (OpenCV's plumb_bob is Brown-Conrady)."""
    model = "brown_conrady" if model in ("plumb_bob", "brown_conrady", "") else model
    D = tuple(float(d) for d in np.asarray(D, np.float64).ravel()) or (0.0,) * 5
    return Intrinsics.from_K(int(width), int(height), K, D, model)


def decode_calibration(cal: Any, where: str) -> Intrinsics:
    """The intrinsics of a /camera/calibration message (foxglove.CameraCalibration)."""
    if len(cal.K) != 9:
        raise RecordingError(f"{where}: K has {len(cal.K)} values, want 9")
    return _intrinsics(cal.width, cal.height, np.asarray(cal.K, np.float64).reshape(3, 3), cal.D,
                       cal.distortion_model)


def attachment_json(attachments: dict[str, bytes], name: str, where: str) -> Any:
    """An attachment parsed as JSON (calibration.json, robot.json, program.yaml's JSON twin)."""
    if name not in attachments:
        raise RecordingError(f"{where}: no attachment {name!r} (have: {sorted(attachments)})")
    try:
        return json.loads(attachments[name])
    except ValueError as exc:
        raise RecordingError(f"{where}: attachment {name!r} is not valid JSON: {exc}") from exc


def calibration_doc_intrinsics(doc: dict, where: str) -> Intrinsics | None:
    """The colour intrinsics of a calibration.json attachment (field `intrinsics`), if any."""
    intr = doc.get("intrinsics") if isinstance(doc, dict) else None
    if not isinstance(intr, dict):
        return None
    try:
        K = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1]], float)
        return _intrinsics(intr["width"], intr["height"], K, intr.get("coeffs", ()), str(intr.get("model", "")))
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{where}: attachment calibration.json field 'intrinsics' is incomplete: {exc}") from exc


def calibration_doc_camera_T_base(doc: dict, where: str) -> np.ndarray | None:
    """camera_T_base of a calibration.json attachment (inverse of `extrinsics.base_T_camera`)."""
    ext = doc.get("extrinsics") if isinstance(doc, dict) else None
    if not isinstance(ext, dict):
        return None
    try:
        base_T_cam = np.asarray(ext["base_T_camera"], dtype=np.float64).reshape(4, 4)
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{where}: attachment calibration.json field 'extrinsics.base_T_camera' "
                             f"is not a 4x4 matrix: {exc}") from exc
    return np.linalg.inv(base_T_cam)
