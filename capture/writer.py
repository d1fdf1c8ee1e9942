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

import io
import json
import logging
import struct
import threading
import zlib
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
import mcap.writer as _mcap_writer
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import ChunkIndex, MessageIndex
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, IndexType
from mcap_protobuf.schema import register_schema
from mcap_protobuf.writer import Writer as ProtobufWriter

from capture.cameras.base import Intrinsics
from tdcr import messages as M
from tdcr.atomic import publish, sync_close
from tdcr import zstd_level

log = logging.getLogger(__name__)

PART_SUFFIX = ".part"
# an MCAP Message record's opcode, record length and fixed fields (channel, sequence, log and
# publish time): what mcap's Message.write writes before the data
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
# a Chunk record up to its compression name: opcode, record length, message start and end time,
# uncompressed size and CRC, the name's length (then the name and the records' u64 length)
_CHUNK_HEAD = struct.Struct("<BQQQQII")
_U64 = struct.Struct("<Q")
_RECORD_START = struct.Struct("<BQ")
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


def encoded_color_message(rgb: np.ndarray, t_ns: int, cfg: WriterConfig) -> Pieces:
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


class _ChunkRecords(RecordBuilder):
    """The records of the chunk being built, in one buffer kept for the whole session: mcap's
    RecordBuilder over a fresh BytesIO per chunk grew it by reallocation (the kernel zeroing
    every new page: ~2 MB a chunk) and copied each image into it holding the interpreter
    lock; here a write goes into the same bytearray every chunk, an image's through numpy
    (which copies large arrays without the lock). `end()` hands out a view of the records that
    stays valid until the next write (the chunk is compressed and checksummed at once)."""

    _BIG = 1 << 15                      # bytes from which numpy copies (off the lock)

    def __init__(self, capacity: int) -> None:
        self._pos = 0
        self._record_start_offset = 0
        self._buf = bytearray(max(1024, int(capacity)))
        self._arr = np.frombuffer(self._buf, np.uint8)

    def _grow(self, need: int) -> None:
        buf = bytearray(max(need, 2 * len(self._buf)))
        buf[:self._pos] = memoryview(self._buf)[:self._pos]
        self._buf, self._arr = buf, np.frombuffer(buf, np.uint8)

    @property
    def count(self) -> int:
        return self._pos

    def write(self, data: Any) -> None:
        pos = self._pos
        if type(data) is bytes and len(data) < self._BIG:     # most writes: headers, small messages
            end = pos + len(data)
            if end > len(self._buf):
                self._grow(end)
            self._buf[pos:end] = data
            self._pos = end
            return
        mv = memoryview(data)
        n = mv.nbytes
        end = pos + n
        if end > len(self._buf):
            self._grow(end)
        if n >= self._BIG:
            np.copyto(self._arr[pos:end], np.frombuffer(mv if mv.c_contiguous else mv.tobytes(), np.uint8))
        else:
            self._buf[pos:end] = mv.cast("B") if mv.format != "B" or mv.ndim != 1 else mv
        self._pos = end

    def start_record(self, opcode: int) -> None:
        self._record_start_offset = self._pos
        self.write(_RECORD_START.pack(opcode, 0))

    def finish_record(self) -> None:
        _U64.pack_into(self._buf, self._record_start_offset + 1, self._pos - self._record_start_offset - 9)

    def end(self) -> memoryview:
        view = memoryview(self._buf)[:self._pos]
        self._pos = 0
        return view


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
        self._fast: tuple | None = None                   # mcap's state for _add_message
        self._flush_ns = self.cfg.flush_interval_s * 1e9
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
        self._bind_fast()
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
        """One message: a protobuf message, an `Encoded` one (serialised already) or `Pieces`."""
        if self._w is None:
            raise WriterError(f"{self.path}: writer is not open")
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._level()
        tm = type(msg)
        if tm is Pieces:
            cls, data = msg.type, msg.parts
        elif tm is Encoded:
            cls, data = msg.type, (msg.data,)
        else:
            cls, data = tm, (msg.SerializeToString(),)
        t = int(t_ns)
        cid = self._channel(topic, cls)
        if self._fast is not None:
            self._add_message(cid, t, data, seq)
        else:
            self._w._writer.add_message(channel_id=cid, log_time=t, data=b"".join(data),
                                        publish_time=t, sequence=seq)
        self.messages += 1
        self._since_flush += 1
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self._last_flush_ns is None:
            self._last_flush_ns = t
        elif t - self._last_flush_ns >= self._flush_ns:
            self.flush(t)

    def _bind_fast(self) -> None:
        """The state mcap's Writer.add_message updates, for `_add_message`; None (the library's
        own add_message is used) if this mcap keeps it elsewhere than where this was written
        against (mcap 1.x: name-mangled attributes of Writer, a ChunkBuilder over a BytesIO)."""
        self._fast = None
        mw = self._w._writer if self._w is not None else None
        cb = getattr(mw, "_Writer__chunk_builder", None)
        st = getattr(mw, "_Writer__statistics", None)
        fin = getattr(mw, "_Writer__maybe_finalize_chunk", None)
        size = getattr(mw, "_Writer__chunk_size", None)
        rw = getattr(cb, "record_writer", None)
        if cb is None or st is None or fin is None or size is None \
                or not isinstance(getattr(rw, "_buffer", None), io.BytesIO) or rw.count \
                or not all(hasattr(cb, a) for a in ("message_indices", "num_messages",
                                                    "message_start_time", "message_end_time")):
            log.debug("mcap writer internals not as expected: messages go through add_message")
            return
        if type(rw) is RecordBuilder and rw.count == 0:
            cb.record_writer = _ChunkRecords(self.cfg.chunk_bytes + self.cfg.chunk_bytes // 2)
        self._fast = (mw, cb, st, fin)
        needed = ("_Writer__compression", "_Writer__enable_crcs", "_Writer__flush", "_Writer__stream",
                  "_Writer__record_builder", "_Writer__index_types", "_Writer__chunk_indices",
                  "_Writer__enable_data_crcs", "_Writer__finalize_chunk")
        if all(hasattr(mw, a) for a in needed) and not mw._Writer__enable_data_crcs:
            # the instance's attribute is what Writer's own calls (__maybe_finalize_chunk,
            # flush, finish) look up first
            mw._Writer__finalize_chunk = self._finalize_chunk

    def _add_message(self, cid: int, t: int, parts: tuple, seq: int) -> None:
        """mcap's Writer.add_message(channel_id=cid, log_time=t, publish_time=t, sequence=seq,
        data=b"".join(parts)), the same records and statistics, without its per-message
        dataclass and seven small writes (a third of the writer's Python per message), and
        with the parts copied straight into the chunk (no joined copy of an image first).
        tests/capture/test_capture_writer_paths.py checks the files byte for byte."""
        mw, cb, st, fin = self._fast
        if st.message_count == 0:
            st.message_start_time = t
        elif t < st.message_start_time:
            st.message_start_time = t
        if t > st.message_end_time:
            st.message_end_time = t
        st.channel_message_counts[cid] += 1
        st.message_count += 1
        if cb.num_messages == 0:
            cb.message_start_time = t
        elif t < cb.message_start_time:
            cb.message_start_time = t
        if t > cb.message_end_time:
            cb.message_end_time = t
        rw = cb.record_writer
        idx = cb.message_indices.get(cid)
        if idx is None:
            idx = cb.message_indices[cid] = MessageIndex(channel_id=cid, records=[])
        idx.records.append((t, rw.count))
        cb.num_messages += 1
        n = 22
        for p in parts:
            n += len(p) if type(p) is bytes else memoryview(p).nbytes
        rw.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, n, cid, seq, t, t))
        for p in parts:
            rw.write(p)
        fin()

    def _finalize_chunk(self) -> None:
        """mcap's Writer.__finalize_chunk, the same Chunk record, index and statistics, with the
        compressed chunk handed to the file as it is instead of first copied into the writer's
        record buffer (~0.4 MB a frame copied holding the interpreter lock)."""
        mw, cb, st, _ = self._fast
        if cb.num_messages == 0:
            return
        st.chunk_count += 1
        chunk_data = cb.end()
        comp = mw._Writer__compression
        if comp == CompressionType.LZ4:
            name, data = "lz4", _mcap_writer.lz4.frame.compress(chunk_data)
        elif comp == CompressionType.ZSTD:
            name, data = "zstd", _mcap_writer.zstandard.compress(chunk_data)   # tdcr.zstd_level's
        else:
            name, data = "", chunk_data
        crc = zlib.crc32(chunk_data) if mw._Writer__enable_crcs else 0
        mw._Writer__flush()
        stream = mw._Writer__stream
        start = stream.tell()
        nm = name.encode()
        head = _CHUNK_HEAD.pack(Opcode.CHUNK, 8 + 8 + 8 + 4 + 4 + len(nm) + 8 + len(data),
                                cb.message_start_time, cb.message_end_time, len(chunk_data), crc,
                                len(nm)) + nm + _U64.pack(len(data))
        stream.write(head)
        stream.write(data)
        index = ChunkIndex(message_start_time=cb.message_start_time, message_end_time=cb.message_end_time,
                           chunk_start_offset=start, chunk_length=len(head) + len(data),
                           message_index_offsets={}, message_index_length=0, compression=name,
                           compressed_size=len(data), uncompressed_size=len(chunk_data))
        rb = mw._Writer__record_builder
        offset = stream.tell()
        if mw._Writer__index_types & IndexType.MESSAGE:
            for cid, mi in cb.message_indices.items():
                index.message_index_offsets[cid] = offset + rb.count
                mi.write(rb)
        index.message_index_length = rb.count
        mw._Writer__flush()
        mw._Writer__chunk_indices.append(index)
        cb.reset()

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
