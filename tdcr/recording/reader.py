"""Reading rig recordings and their sidecars: the one reader every stage goes through.

Built on `tdcr.recording.scan` (one pass over the records in file order), so a recording cut
short by a crash gives every message of its whole chunks and says where it stops, and a damaged
chunk costs only its own messages (`Recording.damaged` says which bytes and times). Payloads are
protobuf, parsed with the classes of the schemas the toolkit writes, or else with the schema
embedded in the file.

- `open_recording(path)`: the description (metadata, attachments, topics) without decompressing
  a chunk;
- `iter_messages(rec, topics)`: the messages, decoded, in file order;
- `iter_frames(rec)`: colour+depth frames (with /sim/truth and /rig/frame_sync when present),
  paired on log_time, which the capture writer sets to the frame's mid-exposure time;
- `iter_records(rec)`: schemas, channels and raw messages as they are (recovery copies them).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap import records as R

from tdcr import messages as M
from tdcr.recording import codecs
from tdcr.recording.errors import RecordingError
from tdcr.recording.scan import ChunkRef, Damage, RawMessage, Scan, chunk_records, decompress

log = logging.getLogger(__name__)

# schema name -> protobuf class: the schemas the toolkit writes
CLASSES: dict[str, Any] = {c.DESCRIPTOR.full_name: c for c in (
    CompressedImage, RawImage, CameraCalibration, FrameTransform, Log, ImageAnnotations)}
CLASSES.update({f"tdcr.{n}": getattr(M, n) for n in M.SCHEMAS if hasattr(M, n)})

FRAME_TOPICS = (M.TOPIC_COLOR, M.TOPIC_DEPTH, M.TOPIC_SIM_TRUTH, M.TOPIC_FRAME_SYNC)
EXPECTED_SCHEMAS = {
    M.TOPIC_COLOR: ("foxglove.CompressedImage", "foxglove.RawImage"),
    M.TOPIC_DEPTH: ("foxglove.RawImage",),
    M.TOPIC_SIM_TRUTH: ("tdcr.SimTruth",),
    M.TOPIC_FRAME_SYNC: ("tdcr.FrameSync",),
    M.TOPIC_CAMERA_CALIBRATION: ("foxglove.CameraCalibration",),
    M.TOPIC_TF: ("foxglove.FrameTransform",),
}


@dataclass
class Message:
    topic: str
    log_time: int
    schema: str
    proto: Any
    sequence: int = 0


@dataclass
class Recording:
    """One recording or sidecar file, and what reading it found. Filled by the functions below."""

    path: Path
    size: int = 0
    complete: bool = False                        # footer reached
    profile: str = ""
    library: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: dict[str, str] = field(default_factory=dict)          # topic -> schema name
    channel_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)          # messages read per topic
    camera_calibration: Any = None                # first /camera/calibration message (iter_frames)
    tf: Any = None                                # first /tf message (iter_frames)
    truncated: bool = False                       # the file ends before its footer
    stopped_at: int | None = None                 # byte offset where the readable part ends
    stop_reason: str = ""
    damaged: list[Damage] = field(default_factory=list)           # ranges skipped as unreadable
    orphans: int = 0                              # messages whose channel was defined in a damaged chunk
    frames_read: int = 0
    incomplete_frames: int = 0                    # colour without depth or the reverse

    def attachment_json(self, name: str) -> Any:
        return codecs.attachment_json(self.attachments, name, str(self.path))

    @property
    def session(self) -> dict[str, str]:
        return self.metadata.get("session", {})


def open_recording(path: str | Path) -> Recording:
    """The description of a recording: metadata, attachments, and its topics when the file is
    complete (its summary) or keeps its channels outside chunks; no chunk is decompressed."""
    rec = Recording(Path(path))
    sc = Scan(rec.path)
    rec.size = sc.size
    schemas: dict[int, str] = {}
    for _, r in sc.records(skip_chunks=True):
        _describe(rec, r, schemas)
    rec.complete = sc.complete
    if sc.summary is not None:
        names = {s.id: s.name for s in sc.summary.schemas.values()}
        for c in sc.summary.channels.values():
            rec.topics.setdefault(c.topic, names.get(c.schema_id, ""))
            rec.channel_metadata.setdefault(c.topic, dict(c.metadata))
    if sc.stopped_at is not None:
        log.info("%s: unreadable from byte %d on (%s)", rec.path, sc.stopped_at, sc.stop_reason)
    return rec


def _describe(rec: Recording, r: Any, schemas: dict[int, str]) -> None:
    if isinstance(r, R.Metadata):
        rec.metadata[r.name] = dict(r.metadata)
    elif isinstance(r, R.Attachment):
        rec.attachments[r.name] = bytes(r.data)
    elif isinstance(r, R.Schema):
        schemas[r.id] = r.name
    elif isinstance(r, R.Channel):
        rec.topics.setdefault(r.topic, schemas.get(r.schema_id, ""))
        rec.channel_metadata.setdefault(r.topic, dict(r.metadata))
    elif isinstance(r, R.Header):
        rec.profile, rec.library = r.profile, r.library


def _batches(rec: Recording) -> Iterator[tuple[int, list]]:
    """(byte offset, records): the records of one chunk, or one top-level record, at a time.
    Fills rec's description, counts and damage as reading goes."""
    sc = Scan(rec.path)
    rec.size = sc.size
    schemas: dict[int, str] = {}
    topics: dict[int, str] = {}
    counts: dict[int, int] = {}          # channel id -> messages
    try:
        for offset, r in sc.records():
            if isinstance(r, ChunkRef):
                try:
                    inner = chunk_records(decompress(r))
                except Exception as exc:       # zstd/lz4/struct errors, a record cut: damage
                    sc.chunk_damaged(r, f"{type(exc).__name__}: {exc}")
                    _note_damage(rec, sc)
                    continue
                sc.chunk_read(r)
                for x in inner:
                    if type(x) is RawMessage:
                        counts[x.channel_id] = counts.get(x.channel_id, 0) + 1
                    else:
                        _track(rec, x, schemas, topics)
                yield offset, inner
                continue
            if isinstance(r, (R.DataEnd, R.Footer)):
                continue
            if isinstance(r, R.Message):
                r = RawMessage(r.channel_id, r.sequence, r.log_time, r.publish_time, r.data)
                counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
            else:
                _track(rec, r, schemas, topics)
            yield offset, [r]
    finally:
        for cid, n in counts.items():
            if cid in topics:
                rec.counts[topics[cid]] = rec.counts.get(topics[cid], 0) + n
            else:
                rec.orphans += n
        if rec.orphans:
            log.warning("%s: %d messages of channels defined only in damaged chunks cannot be read",
                        rec.path, rec.orphans)
    rec.complete = sc.complete
    _note_damage(rec, sc)
    if sc.stopped_at is not None:
        rec.truncated, rec.stopped_at, rec.stop_reason = True, sc.stopped_at, sc.stop_reason
        log.warning("%s: recording ends early near byte %d of %d (%s); using what was read",
                    rec.path, sc.stopped_at, sc.size, sc.stop_reason)


def iter_records(rec: Recording) -> Iterator[tuple[int, Any]]:
    """(byte offset, record) in file order, chunks opened (the offset is the chunk's):
    mcap.records Schema/Channel/Metadata/Attachment/Header and RawMessage (payload a view;
    copy it to keep it past the next chunk). Fills rec's description, counts, and
    rec.truncated/stopped_at/damaged as reading goes."""
    for offset, batch in _batches(rec):
        for r in batch:
            yield offset, r


def _track(rec: Recording, r: Any, schemas: dict[int, str], topics: dict[int, str]) -> None:
    if isinstance(r, R.Channel):
        topics[r.id] = r.topic
    _describe(rec, r, schemas)


def _note_damage(rec: Recording, sc: Scan) -> None:
    for d in sc.damage[len(rec.damaged):]:
        rec.damaged.append(d)
        log.debug("%s: %s; reading on after it", rec.path, d.describe())   # the stages report it


class _Decoders:
    """Protobuf parsing per channel: the toolkit's classes by schema name, else the schema
    embedded in the file (mcap_protobuf's decoder)."""

    def __init__(self) -> None:
        self.schemas: dict[int, R.Schema] = {}
        self.channels: dict[int, tuple[str, str, Any]] = {}   # id -> (topic, schema name, parse)

    def add(self, r: Any) -> None:
        if isinstance(r, R.Schema):
            self.schemas[r.id] = r
        elif isinstance(r, R.Channel):
            schema = self.schemas.get(r.schema_id)
            name = schema.name if schema is not None else ""
            self.channels[r.id] = (r.topic, name, self._parser(r, schema))

    @staticmethod
    def _parser(channel: R.Channel, schema: R.Schema | None) -> Any:
        if channel.message_encoding != "protobuf" or schema is None:
            return None
        cls = CLASSES.get(schema.name)
        if cls is not None:
            return cls.FromString
        from mcap_protobuf.decoder import DecoderFactory
        return DecoderFactory().decoder_for(channel.message_encoding, schema)


def iter_messages(rec: Recording, topics: Iterable[str] | None = None, decode: bool = True) -> Iterator[Message]:
    """The messages of `topics` (all: None) in file order, payloads parsed unless decode=False
    (then `proto` is the payload's bytes). Fills rec as iter_records does; a message that does
    not parse is an error naming the file, topic and time."""
    wanted = set(topics) if topics is not None else None
    dec = _Decoders()
    for _, batch in _batches(rec):
        for r in batch:
            if type(r) is not RawMessage:
                dec.add(r)
                continue
            ch = dec.channels.get(r.channel_id)
            if ch is None:
                continue
            topic, schema, parse = ch
            if wanted is not None and topic not in wanted:
                continue
            payload: Any = r.data
            if decode and parse is not None:
                try:
                    payload = parse(payload)
                except Exception as exc:
                    raise RecordingError(f"{rec.path}: {topic} message at log_time {r.log_time} does not "
                                         f"parse as {schema}: {exc}") from None
            else:
                payload = bytes(payload)
            yield Message(topic, r.log_time, schema, payload, r.sequence)


def scan(path: str | Path, topics: Iterable[str] | None = None) -> tuple[Recording, list[Message]]:
    """Read a whole recording into memory (messages of `topics`, or all)."""
    rec = Recording(Path(path))
    msgs = list(iter_messages(rec, topics))
    return rec, msgs


def read_info(path: str | Path) -> Recording:
    """Metadata, attachments, topics and message counts, without parsing payloads."""
    rec = Recording(Path(path))
    for _ in iter_records(rec):
        pass
    return rec


# ---------------------------------------------------------------- frames

@dataclass
class RawFrame:
    timestamp: int
    color_format: str                 # "jpeg" | "png" | "rgb8" | "bgr8"
    color_data: Any                   # bytes (compressed) or HxWx3 uint8 array
    depth: np.ndarray                 # HxW uint16 (a view of the chunk's bytes)
    frame_number: int | None = None
    truth: Any = None                 # tdcr.SimTruth
    sync: Any = None                  # tdcr.FrameSync
    offset: int = 0                   # byte offset of the chunk it came from

    def decode_color(self, order: str | None = None) -> tuple[np.ndarray, str]:
        """(HxWx3 uint8 image, channel order 'bgr' or 'rgb'); with order None JPEG stays BGR."""
        return codecs.decode_color_payload(self.color_format, self.color_data,
                                           f"/camera/color at t={self.timestamp}", order)


def check_rig_recording(rec: Recording) -> None:
    """Refuse a sidecar, and (when the topics are known) a file without colour and depth or
    with unexpected schemas on the rig's topics."""
    path = rec.path
    if "labels" in rec.metadata and M.TOPIC_COLOR not in rec.topics:
        raise RecordingError(f"{path}: is a labels sidecar, not a raw rig recording")
    if rec.complete:
        missing = [t for t in (M.TOPIC_COLOR, M.TOPIC_DEPTH) if t not in rec.topics]
        if missing:
            raise RecordingError(f"{path}: not a rig recording: no {' or '.join(missing)} topic "
                                 f"(topics: {sorted(rec.topics) or 'none'})")
        for topic, allowed in EXPECTED_SCHEMAS.items():
            if topic in rec.topics and rec.topics[topic] not in allowed:
                raise RecordingError(f"{path}: topic {topic} has schema {rec.topics[topic]!r}, "
                                     f"expected {' or '.join(allowed)}")


def iter_frames(rec: Recording, max_pending: int = 6) -> Iterator[RawFrame]:
    """Frames in log_time order (a frame is complete when colour, depth and, once the file has
    shown them, truth and sync have come; one that falls `max_pending` frames behind goes out
    as it is). Also keeps the first /camera/calibration and /tf in rec."""
    path = rec.path
    pending: dict[int, dict[str, Any]] = {}
    seen_truth = M.TOPIC_SIM_TRUTH in rec.topics      # known up front when the summary was read
    seen_sync = M.TOPIC_FRAME_SYNC in rec.topics
    channels: dict[int, tuple[str, str]] = {}
    schemas: dict[int, str] = {}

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

    def ready() -> Iterator[RawFrame]:
        for t in sorted(pending):
            if complete(pending[t]) or len(pending) > max_pending:
                if "color" in pending[t] and "depth" in pending[t]:
                    yield emit(t)
                else:
                    rec.incomplete_frames += 1
                    pending.pop(t)
            else:
                break

    for offset, batch in _batches(rec):
        for r in batch:
            if type(r) is not RawMessage:
                if isinstance(r, R.Schema):
                    schemas[r.id] = r.name
                elif isinstance(r, R.Channel):
                    schema = schemas.get(r.schema_id, "")
                    channels[r.id] = (r.topic, schema)
                    allowed = EXPECTED_SCHEMAS.get(r.topic)
                    if allowed and schema not in allowed:
                        raise RecordingError(f"{path}: topic {r.topic} has schema {schema!r}, expected "
                                             f"{' or '.join(allowed)} (byte offset {offset})")
                continue
            ch = channels.get(r.channel_id)
            if ch is None:
                continue
            topic, schema = ch
            if topic == M.TOPIC_CAMERA_CALIBRATION or topic == M.TOPIC_TF:
                attr = "camera_calibration" if topic == M.TOPIC_CAMERA_CALIBRATION else "tf"
                if getattr(rec, attr) is None:
                    setattr(rec, attr, CLASSES[schema].FromString(r.data))
                continue
            if topic not in FRAME_TOPICS:
                continue
            where = f"{path}: {topic} message at byte offset {offset}, log_time {r.log_time}"
            try:
                msg = CLASSES[schema].FromString(r.data)
            except Exception as exc:
                raise RecordingError(f"{where}: does not parse as {schema}: {exc}") from None
            parts = pending.setdefault(r.log_time, {"offset": offset})
            if topic == M.TOPIC_COLOR:
                parts["color"] = codecs.color_payload(msg, where)
            elif topic == M.TOPIC_DEPTH:
                parts["depth"] = codecs.decode_depth(msg, where)
            elif topic == M.TOPIC_SIM_TRUTH:
                parts["truth"] = msg
                seen_truth = True
            else:
                parts["sync"] = msg
                seen_sync = True
        if pending:                       # the chunk's messages are all in: emit what is complete
            yield from ready()
    for t in sorted(pending):
        if "color" in pending[t] and "depth" in pending[t]:
            yield emit(t)
        else:
            rec.incomplete_frames += 1
    pending.clear()
