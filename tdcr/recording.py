"""Reading rig recordings (and their sidecars) back, including files cut short by a crash.

One sequential pass over the file (mcap's StreamReader), so a truncated recording yields every
message of its complete chunks and then reports where it stopped, instead of failing on the
missing summary section. Protobuf payloads are decoded with the schemas embedded in the file.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from mcap import records
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

log = logging.getLogger(__name__)


class RecordingError(Exception):
    """A file that is not a readable rig recording; the message names the file."""


@dataclass
class Message:
    topic: str
    log_time: int
    schema: str
    proto: Any


@dataclass
class Recording:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: dict[str, str] = field(default_factory=dict)        # topic -> schema name
    counts: dict[str, int] = field(default_factory=dict)
    truncated: bool = False
    stopped_at: int | None = None                                 # byte offset where reading stopped
    stop_reason: str = ""

    def attachment_json(self, name: str) -> Any:
        if name not in self.attachments:
            raise RecordingError(f"{self.path}: no attachment {name!r} (have: {sorted(self.attachments)})")
        try:
            return json.loads(self.attachments[name])
        except ValueError as exc:
            raise RecordingError(f"{self.path}: attachment {name!r} is not valid JSON: {exc}") from exc

    @property
    def session(self) -> dict[str, str]:
        return self.metadata.get("session", {})


def sidecar_path(path: str | Path) -> Path:
    """`x.mcap` -> `x.labels.mcap`."""
    p = Path(path)
    return p.with_name(p.name[: -len(".mcap")] + ".labels.mcap") if p.name.endswith(".mcap") else p.with_suffix(".labels.mcap")


def iter_messages(
    rec: Recording, topics: Iterable[str] | None = None, decode: bool = True
) -> Iterator[Message]:
    """Yield the messages of `rec.path` in file order; fills rec's metadata/attachments/topics.

    Stops quietly at a truncation, setting `rec.truncated` and `rec.stopped_at`.
    """
    wanted = set(topics) if topics is not None else None
    factory = DecoderFactory()
    schemas: dict[int, records.Schema] = {}
    channels: dict[int, records.Channel] = {}
    decoders: dict[int, Any] = {}
    path = rec.path
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc}") from exc
    with fh:
        head = fh.read(8)
        if head[:5] != b"\x89MCAP":
            raise RecordingError(f"{path}: not an MCAP file (bad magic at byte 0)")
        fh.seek(0)
        reader = StreamReader(fh, validate_crcs=True)
        it = reader.records
        while True:
            try:
                record = next(it)
            except StopIteration:
                break
            except Exception as exc:  # truncated or corrupt tail: keep what was read
                rec.truncated = True
                rec.stopped_at = fh.tell()
                rec.stop_reason = f"{type(exc).__name__}: {exc}"
                log.warning("%s: recording ends early near byte %d (%s); using what was read",
                            path, rec.stopped_at, rec.stop_reason)
                break
            if isinstance(record, records.Schema):
                schemas[record.id] = record
            elif isinstance(record, records.Channel):
                channels[record.id] = record
                schema = schemas.get(record.schema_id)
                rec.topics[record.topic] = schema.name if schema else ""
            elif isinstance(record, records.Metadata):
                rec.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, records.Attachment):
                rec.attachments[record.name] = bytes(record.data)
            elif isinstance(record, records.Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    continue
                rec.counts[channel.topic] = rec.counts.get(channel.topic, 0) + 1
                if wanted is not None and channel.topic not in wanted:
                    continue
                schema = schemas.get(channel.schema_id)
                proto: Any = record.data
                if decode:
                    dec = decoders.get(channel.id)
                    if dec is None:
                        dec = factory.decoder_for(channel.message_encoding, schema)
                        decoders[channel.id] = dec
                    if dec is not None:
                        proto = dec(record.data)
                yield Message(channel.topic, record.log_time, schema.name if schema else "", proto)
            elif isinstance(record, records.Footer):
                break


def scan(path: str | Path, topics: Iterable[str] | None = None) -> tuple[Recording, list[Message]]:
    """Read a whole recording into memory (messages of `topics`, or all)."""
    rec = Recording(Path(path))
    msgs = list(iter_messages(rec, topics))
    return rec, msgs


def read_info(path: str | Path) -> Recording:
    """Metadata, attachments, topics and counts, without decoding payloads."""
    rec = Recording(Path(path))
    for _ in iter_messages(rec, topics=(), decode=False):
        pass
    return rec
