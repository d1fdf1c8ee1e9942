"""Reading a raw rig recording for labelling: its description, then its frames in time order.

Two sequential passes over the records (no reliance on the summary section's offsets, so a
recording cut short by a crash is still read): the first collects metadata, attachments and,
when the file is complete, the channel list of its summary, skipping chunk bodies by seeking;
the second decompresses chunks one at a time (CRC checked), parses their messages in place, and
yields
colour+depth frames (with /sim/truth and /rig/frame_sync when present), paired on log_time, which
the capture writer sets to the frame's mid-exposure time for every per-frame message. Where the
file stops being readable, the reader stops, and `Recording.stopped_at` says at which byte.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap import records as R

from labeling.errors import LabelError
from tdcr import messages as M

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_FRAME_TOPICS = (M.TOPIC_COLOR, M.TOPIC_DEPTH, M.TOPIC_SIM_TRUTH, M.TOPIC_FRAME_SYNC)
_PARSERS: dict[str, Any] = {
    "foxglove.CompressedImage": CompressedImage, "foxglove.RawImage": RawImage,
    "foxglove.CameraCalibration": CameraCalibration, "foxglove.FrameTransform": FrameTransform,
    "tdcr.SimTruth": M.SimTruth, "tdcr.FrameSync": M.FrameSync,
}
_EXPECTED = {
    M.TOPIC_COLOR: ("foxglove.CompressedImage", "foxglove.RawImage"),
    M.TOPIC_DEPTH: ("foxglove.RawImage",),
    M.TOPIC_SIM_TRUTH: ("tdcr.SimTruth",),
    M.TOPIC_FRAME_SYNC: ("tdcr.FrameSync",),
    M.TOPIC_CAMERA_CALIBRATION: ("foxglove.CameraCalibration",),
    M.TOPIC_TF: ("foxglove.FrameTransform",),
}


@dataclass
class Recording:
    path: Path
    size: int = 0
    complete: bool = False                        # footer reached
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: dict[str, str] = field(default_factory=dict)          # topic -> schema name
    channel_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    camera_calibration: Any = None                # first /camera/calibration message
    tf: Any = None                                # first /tf message
    truncated: bool = False
    stopped_at: int | None = None                 # byte offset of the first unreadable record
    stop_reason: str = ""
    frames_read: int = 0
    incomplete_frames: int = 0                    # colour without depth or the reverse


@dataclass
class RawFrame:
    timestamp: int
    color_format: str                 # "jpeg" | "png" | "rgb8" | "bgr8"
    color_data: Any                   # bytes (compressed) or HxWx3 uint8 array
    depth: np.ndarray                 # HxW uint16
    frame_number: int | None = None
    truth: Any = None                 # tdcr.SimTruth
    sync: Any = None                  # tdcr.FrameSync
    offset: int = 0                   # byte offset of the chunk it came from

    def decode_color(self) -> tuple[np.ndarray, str]:
        """(HxWx3 uint8 image, channel order 'bgr' or 'rgb'); JPEG stays BGR (no conversion)."""
        if isinstance(self.color_data, np.ndarray):
            return self.color_data, "bgr" if self.color_format == "bgr8" else "rgb"
        img = cv2.imdecode(np.frombuffer(self.color_data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise LabelError(f"/camera/color at t={self.timestamp}: {self.color_format} image "
                             "does not decode")
        return img, "bgr"


_MSG_HEAD = struct.Struct("<HIQQ")      # channel id, sequence, log_time, publish_time
_OP_LEN = struct.Struct("<BQ")


class _Msg:
    """A chunked message without a copy of its payload (protobuf parses the memoryview)."""

    __slots__ = ("channel_id", "log_time", "data")

    def __init__(self, channel_id: int, log_time: int, data: memoryview) -> None:
        self.channel_id, self.log_time, self.data = channel_id, log_time, data


def _chunk_bytes(chunk: R.Chunk) -> bytes:
    import zlib

    if chunk.compression == "zstd":
        import zstandard
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = bytes(chunk.data)
    else:
        raise LabelError(f"unsupported chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    return data


def _chunk_records(data: bytes) -> list:
    """Records of a decompressed chunk: messages parsed in place, the rare schema/channel by mcap."""
    from io import BytesIO

    from mcap.data_stream import ReadDataStream

    out: list = []
    mv = memoryview(data)
    off, n = 0, len(data)
    while off + 9 <= n:
        op, length = _OP_LEN.unpack_from(data, off)
        body = off + 9
        end = body + length
        if end > n:
            raise ValueError(f"record at chunk offset {off} runs past the chunk")
        if op == 0x05:
            ch, _, log_time, _ = _MSG_HEAD.unpack_from(data, body)
            out.append(_Msg(ch, log_time, mv[body + 22:end]))
        elif op == 0x03:
            out.append(R.Schema.read(ReadDataStream(BytesIO(data[body:end]))))
        elif op == 0x04:
            out.append(R.Channel.read(ReadDataStream(BytesIO(data[body:end]))))
        off = end
    return out


def _check_magic(path: Path) -> int:
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            fh.seek(0, 2)
            size = fh.tell()
    except OSError as exc:
        raise LabelError(f"{path}: cannot open: {exc.strerror}") from None
    if head != MAGIC:
        raise LabelError(f"{path}: not an MCAP file (bad magic at byte offset 0)")
    return size


_PARSED = {0x01: R.Header, 0x02: R.Footer, 0x03: R.Schema, 0x04: R.Channel, 0x09: R.Attachment,
           0x0C: R.Metadata, 0x0F: R.DataEnd}
_CHUNK_HEAD = struct.Struct("<QQQII")   # start, end, uncompressed size, crc, compression length


def _records(fh, rec: Recording, skip_chunks: bool = False) -> Iterator[tuple[int, Any]]:
    """(start offset, record) of the top-level records the labeller needs; index records are
    skipped unread (and chunk bodies too with skip_chunks). Stops at the first record that
    does not fit in the file or does not parse, noting where in `rec`."""
    from io import BytesIO

    from mcap.data_stream import ReadDataStream

    size = rec.size
    fh.seek(8)

    def stop(at: int, why: str) -> None:
        rec.truncated, rec.stopped_at, rec.stop_reason = True, at, why

    while True:
        start = fh.tell()
        hdr = fh.read(9)
        if len(hdr) < 9:
            stop(start, "file ends without a footer" if not hdr else "file ends inside a record header")
            return
        op, length = _OP_LEN.unpack(hdr)
        if length > size - start - 9:
            stop(start, f"record (opcode {op}) of {length} bytes runs past the end of the file")
            return
        if op == 0x06:
            if skip_chunks:
                fh.seek(length, 1)
                continue
            body = fh.read(length)
            try:
                t0, t1, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
                comp = body[32:32 + clen].decode()
                (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
                data = body[40 + clen:40 + clen + dlen]
                if len(data) != dlen:
                    raise ValueError("chunk data shorter than its header says")
            except (struct.error, ValueError, UnicodeDecodeError) as exc:
                stop(start, f"chunk does not parse: {exc}")
                return
            yield start, R.Chunk(compression=comp, data=data, message_start_time=t0,
                                 message_end_time=t1, uncompressed_crc=crc, uncompressed_size=usize)
            continue
        cls = _PARSED.get(op)
        if cls is None and op != 0x05:
            fh.seek(length, 1)
            continue
        body = fh.read(length)
        try:
            stream = ReadDataStream(BytesIO(body))
            record = R.Message.read(stream, length) if op == 0x05 else cls.read(stream)
        except Exception as exc:  # a record cut or garbled: stop here
            stop(start, f"record (opcode {op}) does not parse: {type(exc).__name__}: {exc}")
            return
        yield start, record
        if op == 0x02:
            rec.complete = True
            return


def open_recording(path: str | Path) -> Recording:
    """Pass 1: description of the recording (no chunk is decompressed)."""
    path = Path(path)
    rec = Recording(path, size=_check_magic(path))
    schemas: dict[int, str] = {}
    with open(path, "rb") as fh:
        for _, r in _records(fh, rec, skip_chunks=True):
            if isinstance(r, R.Metadata):
                rec.metadata[r.name] = dict(r.metadata)
            elif isinstance(r, R.Attachment):
                rec.attachments[r.name] = bytes(r.data)
            elif isinstance(r, R.Schema):
                schemas[r.id] = r.name
            elif isinstance(r, R.Channel):
                rec.topics[r.topic] = schemas.get(r.schema_id, "")
                rec.channel_metadata[r.topic] = dict(r.metadata)
    if rec.truncated:
        log.warning("%s: unreadable from byte %d on (%s)", path, rec.stopped_at, rec.stop_reason)
    # pass 1 of a truncated file has no summary: its truncation is reported by pass 2 as well
    rec.truncated, rec.stopped_at, rec.stop_reason = False, None, ""
    if "labels" in rec.metadata and M.TOPIC_COLOR not in rec.topics:
        raise LabelError(f"{path}: is a labels sidecar, not a raw rig recording")
    if rec.complete:
        missing = [t for t in (M.TOPIC_COLOR, M.TOPIC_DEPTH) if t not in rec.topics]
        if missing:
            raise LabelError(f"{path}: not a rig recording: no {' or '.join(missing)} topic "
                             f"(topics: {sorted(rec.topics) or 'none'})")
        for topic, allowed in _EXPECTED.items():
            if topic in rec.topics and rec.topics[topic] not in allowed:
                raise LabelError(f"{path}: topic {topic} has schema {rec.topics[topic]!r}, "
                                 f"expected {' or '.join(allowed)}")
    return rec


def _depth_array(msg: RawImage, where: str) -> np.ndarray:
    if msg.encoding not in ("16UC1", "mono16"):
        raise LabelError(f"{where}: depth encoding {msg.encoding!r}, expected 16UC1")
    h, w, step = msg.height, msg.width, msg.step or 2 * msg.width
    if len(msg.data) < h * step or step < 2 * w:
        raise LabelError(f"{where}: depth image {w}x{h} step {step} needs {h * step} bytes, "
                         f"has {len(msg.data)}")
    a = np.frombuffer(msg.data, dtype="<u2", count=h * step // 2).reshape(h, step // 2)
    return a[:, :w]


def _color_payload(msg: Any, schema: str, where: str) -> tuple[str, Any]:
    if schema == "foxglove.CompressedImage":
        fmt = (msg.format or "jpeg").lower()
        if fmt not in ("jpeg", "jpg", "png"):
            raise LabelError(f"{where}: colour format {msg.format!r} not supported (jpeg, png)")
        return fmt, msg.data
    if msg.encoding not in ("rgb8", "bgr8"):
        raise LabelError(f"{where}: colour encoding {msg.encoding!r}, expected rgb8 or bgr8")
    h, w, step = msg.height, msg.width, msg.step or 3 * msg.width
    if len(msg.data) < h * step:
        raise LabelError(f"{where}: colour image {w}x{h} needs {h * step} bytes, has {len(msg.data)}")
    a = np.frombuffer(msg.data, np.uint8, count=h * step).reshape(h, step)[:, : 3 * w]
    return msg.encoding, a.reshape(h, w, 3)


def iter_frames(rec: Recording, max_pending: int = 6) -> Iterator[RawFrame]:
    """Pass 2: frames in log_time order. Sets rec.truncated/stopped_at when the file ends early."""
    path = rec.path
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    pending: dict[int, dict[str, Any]] = {}
    seen_truth = M.TOPIC_SIM_TRUTH in rec.topics      # known up front when pass 1 saw the summary
    seen_sync = M.TOPIC_FRAME_SYNC in rec.topics

    def complete(parts: dict) -> bool:
        return ("color" in parts and "depth" in parts and (not seen_truth or "truth" in parts)
                and (not seen_sync or "sync" in parts))

    def emit(t: int) -> RawFrame:
        parts = pending.pop(t)
        fmt, data = parts["color"]
        truth, sync = parts.get("truth"), parts.get("sync")
        fn = sync.frame_number if sync is not None else (truth.frame_number if truth is not None else None)
        rec.frames_read += 1
        return RawFrame(t, fmt, data, parts["depth"], fn, truth, sync, parts["offset"])

    def handle(records, offset: int) -> Iterator[RawFrame]:
        nonlocal seen_truth, seen_sync
        for r in records:
            if isinstance(r, R.Schema):
                schemas[r.id] = r.name
            elif isinstance(r, R.Channel):
                schema = schemas.get(r.schema_id, "")
                channels[r.id] = (r.topic, schema)
                rec.topics.setdefault(r.topic, schema)
                rec.channel_metadata.setdefault(r.topic, dict(r.metadata))
                allowed = _EXPECTED.get(r.topic)
                if allowed and schema not in allowed:
                    raise LabelError(f"{path}: topic {r.topic} has schema {schema!r}, expected "
                                     f"{' or '.join(allowed)} (byte offset {offset})")
            elif isinstance(r, (_Msg, R.Message)):
                ch = channels.get(r.channel_id)
                if ch is None:
                    continue
                topic, schema = ch
                if topic in (M.TOPIC_CAMERA_CALIBRATION, M.TOPIC_TF):
                    if getattr(rec, "camera_calibration" if topic == M.TOPIC_CAMERA_CALIBRATION else "tf") is None:
                        msg = _PARSERS[schema]()
                        msg.ParseFromString(r.data)
                        setattr(rec, "camera_calibration" if topic == M.TOPIC_CAMERA_CALIBRATION else "tf", msg)
                    continue
                if topic not in _FRAME_TOPICS:
                    continue
                where = f"{path}: {topic} message at byte offset {offset}, log_time {r.log_time}"
                msg = _PARSERS[schema]()
                try:
                    msg.ParseFromString(r.data)
                except Exception as exc:
                    raise LabelError(f"{where}: does not parse as {schema}: {exc}") from None
                parts = pending.setdefault(r.log_time, {"offset": offset})
                if topic == M.TOPIC_COLOR:
                    parts["color"] = _color_payload(msg, schema, where)
                elif topic == M.TOPIC_DEPTH:
                    parts["depth"] = _depth_array(msg, where)
                elif topic == M.TOPIC_SIM_TRUTH:
                    parts["truth"] = msg
                    seen_truth = True
                else:
                    parts["sync"] = msg
                    seen_sync = True
        # emit what is complete, and what has fallen too far behind the newest timestamp
        if pending:
            times = sorted(pending)
            for t in times:
                if complete(pending[t]) or len(pending) > max_pending:
                    if "color" in pending[t] and "depth" in pending[t]:
                        yield emit(t)
                    else:
                        rec.incomplete_frames += 1
                        pending.pop(t)
                else:
                    break

    with open(path, "rb") as fh:
        for offset, r in _records(fh, rec):
            if isinstance(r, R.Chunk):
                try:
                    inner = _chunk_records(_chunk_bytes(r))
                except Exception as exc:
                    rec.truncated = True
                    rec.stopped_at = offset
                    rec.stop_reason = f"chunk does not decode: {type(exc).__name__}: {exc}"
                    break
                yield from handle(inner, offset)
            elif isinstance(r, (R.Schema, R.Channel, R.Message)):
                yield from handle([r], offset)
            elif isinstance(r, R.DataEnd):
                break
    for t in sorted(pending):
        if "color" in pending[t] and "depth" in pending[t]:
            yield emit(t)
        else:
            rec.incomplete_frames += 1
    pending.clear()
    if rec.truncated:
        log.warning("%s: recording ends early: unreadable from byte offset %d of %d (%s); "
                    "labelled the %d frames before it", path, rec.stopped_at, rec.size,
                    rec.stop_reason, rec.frames_read)
