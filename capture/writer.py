"""MCAP writer of rig sessions: Foxglove schemas for images/calibration/transforms/logs, tdcr
messages for the rest, session metadata and attachments (docs/recording-format.md).

Chunks are zstd-compressed (level 1 by default: half the CPU of zstd's usual 3 for ~12 % more
bytes; `tdcr.zstd_level` explains how the level reaches mcap's writer) and closed at least every
`flush_interval_s` of recording time (and at `chunk_bytes`), then flushed to the OS, so a SIGKILL
loses at most that much: everything before the last closed chunk is read back by `tdcr recover`. The file is written as `<name>.mcap.part`
and renamed to `<name>.mcap` only once complete, so a `.mcap` is always a finished recording.

Only one thread may call a RecordingWriter (the daemon's writer thread); the message builders
below are free functions so the encoding thread can do the expensive part (JPEG). The daemon's
per-frame images go as `Encoded` messages (serialised with the pixels copied once, the same bytes
as the library's) and every message goes to mcap's add_message on a cached channel.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType
from mcap_protobuf.schema import register_schema
from mcap_protobuf.writer import Writer as ProtobufWriter

from capture.cameras.base import Intrinsics
from tdcr import messages as M
from tdcr.atomic import publish, sync_close
from tdcr import zstd_level

log = logging.getLogger(__name__)

PART_SUFFIX = ".part"
LOG_LEVELS = {"debug": Log.DEBUG, "info": Log.INFO, "warning": Log.WARNING, "error": Log.ERROR,
              "fatal": Log.FATAL}


class WriterError(RuntimeError):
    """Recording cannot be written (path, disk, bad message); names the file."""


@dataclass(frozen=True)
class WriterConfig:
    color_format: str = "jpeg"        # "jpeg" (foxglove.CompressedImage) | "raw" (RawImage rgb8)
    jpeg_quality: int = 90
    compression: str = "zstd"         # "zstd" | "lz4" | "none"
    zstd_level: int = 1               # 1: ~270 MB/s a core here, 3 (zstd's default): ~140 MB/s, 12 % smaller
    # upper bound of one chunk before compression. 2 MiB (~3 frames): a chunk is still in the
    # CPU's caches when mcap checksums and compresses it, which at 8 MiB it no longer was
    # (writer thread ~14 % less CPU a frame, files 0.25 % bigger; flush_interval_s bounds it too)
    chunk_bytes: int = 2 * 1024 * 1024
    flush_interval_s: float = 0.5     # close a chunk at least this often (recording time)

    def __post_init__(self) -> None:
        if self.color_format not in ("jpeg", "raw"):
            raise WriterError(f"color_format must be 'jpeg' or 'raw', got {self.color_format!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise WriterError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if self.compression not in ("zstd", "lz4", "none"):
            raise WriterError(f"compression must be zstd, lz4 or none, got {self.compression!r}")
        try:
            zstd_level.check_level(self.zstd_level)
        except ValueError as exc:
            raise WriterError(str(exc)) from None
        if not self.flush_interval_s > 0:
            raise WriterError(f"flush_interval_s must be > 0, got {self.flush_interval_s}")


def _stamp(t_ns: int) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(t_ns))
    return ts


# ---------------------------------------------------------------- message builders

def color_message(rgb: np.ndarray, t_ns: int, cfg: WriterConfig) -> Any:
    """/camera/color: JPEG CompressedImage or rgb8 RawImage of an HxWx3 uint8 RGB image."""
    _check_color(rgb)
    if cfg.color_format == "jpeg":
        return CompressedImage(timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA,
                               data=_jpeg(rgb, cfg.jpeg_quality).tobytes(), format="jpeg")
    h, w, _ = rgb.shape
    return RawImage(timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA, width=w, height=h,
                    encoding="rgb8", step=3 * w, data=np.ascontiguousarray(rgb).tobytes())


def encoded_color_message(rgb: np.ndarray, t_ns: int, cfg: WriterConfig) -> Encoded:
    """color_message, serialised with the image bytes copied once (the daemon's path)."""
    _check_color(rgb)
    if cfg.color_format == "jpeg":
        return _with_bytes_field(CompressedImage, "data", _jpeg(rgb, cfg.jpeg_quality),
                                 timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA, format="jpeg")
    h, w, _ = rgb.shape
    return _with_bytes_field(RawImage, "data", np.ascontiguousarray(rgb), timestamp=_stamp(t_ns),
                             frame_id=M.FRAME_CAMERA, width=w, height=h, encoding="rgb8", step=3 * w)


def _check_color(rgb: np.ndarray) -> None:
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise WriterError(f"colour image must be HxWx3 uint8, got {rgb.shape} {rgb.dtype}")


_scratch = threading.local()


def _jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    """JPEG bytes (a uint8 array) of an RGB image. OpenCV encodes BGR: the swapped copy goes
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


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _with_bytes_field(cls: Any, field: str, payload: Any, **fields: Any) -> Encoded:
    """cls(field=payload, **fields) serialised, the payload (any buffer) copied once.

    Protobuf writes fields in field-number order; the fields numbered below the payload's are
    serialised by the library before it and those above after it, so the bytes are the
    library's own (tests/capture/test_capture_writer_paths.py checks them)."""
    number = cls.DESCRIPTOR.fields_by_name[field].number
    nums = {k: cls.DESCRIPTOR.fields_by_name[k].number for k in fields}
    head = cls(**{k: v for k, v in fields.items() if nums[k] < number}).SerializeToString()
    tail = cls(**{k: v for k, v in fields.items() if nums[k] > number}).SerializeToString()
    body = memoryview(payload)
    if not body.nbytes:                      # proto3 leaves an empty bytes field out
        return Encoded(cls, head + tail)
    body = body.cast("B")
    return Encoded(cls, b"".join((head, _varint(number << 3 | 2), _varint(body.nbytes), body, tail)))


def encoded_depth_message(depth: np.ndarray, t_ns: int) -> Encoded:
    """depth_message, serialised with the pixels copied once (the daemon's per-frame path)."""
    _check_depth(depth)
    h, w = depth.shape
    return _with_bytes_field(RawImage, "data", np.ascontiguousarray(depth, dtype="<u2"),
                             timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA, width=w, height=h,
                             encoding="16UC1", step=2 * w)


def calibration_message(intr: Intrinsics, t_ns: int) -> CameraCalibration:
    """/camera/calibration: colour intrinsics; distortion as plumb_bob (k1 k2 p1 p2 k3)."""
    K = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
    P = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    D = list(intr.coeffs)
    model = "plumb_bob" if intr.model in ("brown_conrady", "inverse_brown_conrady", "plumb_bob", "none") else intr.model
    return CameraCalibration(timestamp=_stamp(t_ns), frame_id=M.FRAME_CAMERA, width=intr.width,
                             height=intr.height, distortion_model=model, D=D, K=K,
                             R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=P)


def rotation_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix; robust for all angles (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return tuple(float(v) for v in q)  # type: ignore[return-value]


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


# ---------------------------------------------------------------- the file

class RecordingWriter:
    """One session file. Call order: open(), attachments/metadata, write()..., close()."""

    def __init__(self, path: str | Path, cfg: WriterConfig | None = None) -> None:
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            raise WriterError(f"{self.path}: a recording's name must end in .mcap")
        self.part_path = self.path.with_name(self.path.name + PART_SUFFIX)
        self.cfg = cfg or WriterConfig()
        self._fh: Any = None
        self._w: ProtobufWriter | None = None
        self._seq: dict[str, int] = {}
        self._channels: dict[str, tuple[int, Any]] = {}   # topic -> (channel id, message class)
        self._last_flush_ns: int | None = None
        self._since_flush = 0
        self.bytes_written = 0
        self.messages = 0
        self.chunks_flushed = 0
        self.counts: dict[str, int] = {}

    def open(self) -> None:
        if self.path.exists():
            raise WriterError(f"{self.path}: exists already; recordings are never overwritten")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._fh = open(self.part_path, "xb")
        except OSError as exc:
            raise WriterError(f"{self.part_path}: cannot create: {exc}") from exc
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self._level()
        self._w = ProtobufWriter(self._fh, chunk_size=self.cfg.chunk_bytes,
                                 compression=comp[self.cfg.compression])
        self._hard_flush()

    def _level(self) -> None:
        # per thread: the caller's thread is the one mcap compresses on
        if zstd_level.thread_level() != self.cfg.zstd_level:
            zstd_level.set_level(self.cfg.zstd_level)

    @property
    def _mcap(self) -> Any:
        if self._w is None:
            raise WriterError(f"{self.path}: writer is not open")
        self._level()
        return self._w._writer  # the plain mcap Writer underneath: attachments, flush

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """Values are stringified (MCAP metadata is str -> str); dicts/lists become JSON."""
        flat = {str(k): (v if isinstance(v, str) else json.dumps(v, sort_keys=True)) for k, v in data.items()}
        self._mcap.add_metadata(name, flat)
        self._hard_flush()

    def add_attachment(self, name: str, data: bytes, media_type: str, t_ns: int) -> None:
        self._mcap.add_attachment(create_time=int(t_ns), log_time=int(t_ns), name=name,
                                  media_type=media_type, data=bytes(data))
        self._hard_flush()

    def write(self, topic: str, msg: Any, t_ns: int) -> None:
        """One message: a protobuf message or an `Encoded` one (serialised already)."""
        if self._w is None:
            raise WriterError(f"{self.path}: writer is not open")
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._level()
        if type(msg) is Encoded:
            cls, data = msg.type, msg.data
        else:
            cls, data = type(msg), msg.SerializeToString()
        t = int(t_ns)
        self._w._writer.add_message(channel_id=self._channel(topic, cls), log_time=t, data=data,
                                    publish_time=t, sequence=seq)
        self.messages += 1
        self._since_flush += 1
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self._last_flush_ns is None:
            self._last_flush_ns = int(t_ns)
        elif t_ns - self._last_flush_ns >= self.cfg.flush_interval_s * 1e9:
            self.flush(int(t_ns))

    def _channel(self, topic: str, cls: Any) -> int:
        """The topic's channel id; its schema and channel are registered on its first message
        as mcap_protobuf's Writer.write_message does (same records, same order), whose
        per-message work (type name, two lookups) this skips."""
        known = self._channels.get(topic)
        if known is not None:
            cid, kcls = known
            if cls is not kcls and cls.DESCRIPTOR.full_name != kcls.DESCRIPTOR.full_name:
                raise WriterError(f"{self.path}: topic {topic!r} has type {kcls.DESCRIPTOR.full_name}, "
                                  f"cannot write a {cls.DESCRIPTOR.full_name}")
            return cid
        mw = self._w._writer
        schema_id = register_schema(mw, cls)
        cid = mw.register_channel(topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id)
        self._channels[topic] = (cid, cls)
        return cid

    def flush(self, t_ns: int | None = None) -> None:
        """Close the chunk in progress and hand it to the OS (survives a SIGKILL from here on)."""
        if self._w is None or self._since_flush == 0:
            return
        self._mcap.flush()
        self._since_flush = 0
        self.chunks_flushed += 1
        if t_ns is not None:
            self._last_flush_ns = t_ns
        self.bytes_written = self._fh.tell()

    def _hard_flush(self) -> None:
        self._fh.flush()
        self.bytes_written = self._fh.tell()

    def close(self) -> Path:
        """Finish the summary and rename `.mcap.part` -> `.mcap`; returns the final path."""
        if self._w is None:
            raise WriterError(f"{self.path}: writer is not open")
        self._level()
        try:
            self._w.finish()
        finally:
            self._w = None
            sync_close(self._fh)
        self.bytes_written = self.part_path.stat().st_size
        return publish(self.part_path, self.path)

    def abandon(self) -> Path:
        """Close the handle without finishing (tests simulate crashes with this)."""
        if self._fh is not None:
            self._fh.close()
        self._w = None
        return self.part_path
