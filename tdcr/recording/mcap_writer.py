"""A small MCAP writer on the `mcap` library's public records (`mcap.records`, `mcap.opcode`,
`mcap.data_stream.RecordBuilder`): the same file, byte for byte, as `mcap.writer.Writer` with
chunking, CRCs and every index (what `mcap_protobuf`'s Writer makes), with three things that
library's writer cannot do: a zstd level per writer, messages handed over as the buffers they
are made of (an image's pixels are copied once, into the chunk), and the chunk's records kept in
one buffer for the whole file (tests/capture/test_capture_writer_paths.py checks the bytes).
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import IO, Any

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, ChunkIndex, DataEnd, Footer, Header,
                          MessageIndex, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("zstd", "lz4", "none")
ZSTD_DEFAULT_LEVEL = 3          # zstandard's (and so mcap's writer's) level
ZSTD_MIN_LEVEL, ZSTD_MAX_LEVEL = -7, 22


def _protobuf_library() -> str:
    from mcap_protobuf import __version__
    return f"{MCAP_LIBRARY} mcap-protobuf-support/{__version__}"


# what the header's `library` says: the records are the ones mcap_protobuf's writer writes
LIBRARY = _protobuf_library()

# a Message record's opcode, length and fixed fields (channel, sequence, log and publish time)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
# a Chunk record up to its compression name: opcode, length, message start and end time,
# uncompressed size and CRC, the name's length (then the name and the records' u64 length)
_CHUNK_HEAD = struct.Struct("<BQQQQII")
_U64 = struct.Struct("<Q")
_RECORD_START = struct.Struct("<BQ")


def check_zstd_level(level: Any) -> int:
    if int(level) != level or not ZSTD_MIN_LEVEL <= level <= ZSTD_MAX_LEVEL or level == 0:
        raise ValueError(f"zstd level must be an integer in {ZSTD_MIN_LEVEL}..{ZSTD_MAX_LEVEL} other "
                         f"than 0, got {level}")
    return int(level)


class _ChunkRecords(RecordBuilder):
    """The records of the chunk being built, in one buffer kept for the whole file: a fresh
    BytesIO per chunk grows by reallocation (the kernel zeroing every new page) and copies each
    image holding the interpreter lock; here a write goes into the same bytearray every chunk,
    a large one through numpy (which copies without the lock). `end()` hands out a view that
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


class McapWriter:
    """One MCAP file on an open binary stream: start(), schemas/channels/messages, metadata and
    attachments in any order, flush() to close the chunk in progress, finish() (the summary).
    Not thread safe: one thread at a time."""

    def __init__(self, stream: IO[bytes], chunk_size: int = 1024 * 1024, compression: str = "zstd",
                 zstd_level: int = ZSTD_DEFAULT_LEVEL) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        self._stream = stream
        self._chunk_size = int(chunk_size)
        self._compression = compression
        if compression == "zstd":
            import zstandard
            self._compress: Any = zstandard.ZstdCompressor(level=check_zstd_level(zstd_level)).compress
        elif compression == "lz4":
            import lz4.frame
            self._compress = lz4.frame.compress
        else:
            self._compress = None
        self._name = b"" if compression == "none" else compression.encode()
        self._records = RecordBuilder()                  # top-level records before they go out
        self._chunk = _ChunkRecords(self._chunk_size + self._chunk_size // 2)
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._stats = Statistics(attachment_count=0, channel_count=0, channel_message_counts=defaultdict(int),
                                 chunk_count=0, message_count=0, metadata_count=0, message_start_time=0,
                                 message_end_time=0, schema_count=0)
        self._topics: dict[str, tuple[int, Any]] = {}    # protobuf topic -> (channel id, class)

    # -- records ----------------------------------------------------------------------------

    def start(self, profile: str = "", library: str = LIBRARY) -> None:
        self._stream.write(MAGIC)
        Header(profile, library).write(self._records)
        self._out()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        schema = self._schemas[sid] = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._stats.schema_count += 1
        schema.write(self._chunk)
        self._maybe_close_chunk()
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        cid = len(self._channels) + 1
        channel = self._channels[cid] = Channel(id=cid, topic=topic, message_encoding=message_encoding,
                                                schema_id=schema_id, metadata=dict(metadata or {}))
        self._stats.channel_count += 1
        channel.write(self._chunk)
        self._maybe_close_chunk()
        return cid

    def protobuf_channel(self, topic: str, cls: Any) -> int:
        """The topic's channel for protobuf class `cls`, its schema and channel registered on
        first use as mcap_protobuf's Writer.write_message does (a schema per topic)."""
        known = self._topics.get(topic)
        if known is not None:
            cid, kcls = known
            if cls is not kcls and cls.DESCRIPTOR.full_name != kcls.DESCRIPTOR.full_name:
                raise TypeError(f"topic {topic!r} has type {kcls.DESCRIPTOR.full_name}, "
                                f"cannot write a {cls.DESCRIPTOR.full_name}")
            return cid
        from mcap_protobuf.schema import build_file_descriptor_set
        sid = self.register_schema(cls.DESCRIPTOR.full_name, SchemaEncoding.Protobuf,
                                   build_file_descriptor_set(cls).SerializeToString())
        cid = self.register_channel(topic, MessageEncoding.Protobuf, sid)
        self._topics[topic] = (cid, cls)
        return cid

    def write_message(self, topic: str, msg: Any, log_time: int, publish_time: int | None = None,
                      sequence: int = 0) -> None:
        """A protobuf message on a topic."""
        t = int(log_time)
        self.add_message(self.protobuf_channel(topic, type(msg)), t, (msg.SerializeToString(),),
                         t if publish_time is None else int(publish_time), sequence)

    def add_message(self, channel_id: int, log_time: int, parts: Any, publish_time: int,
                    sequence: int = 0) -> None:
        """A message whose data is `parts`: bytes, or a tuple of buffers written one after the
        other (no joined copy is made)."""
        if not isinstance(parts, tuple):
            parts = (parts,)
        t = log_time
        st = self._stats
        if st.message_count == 0 or t < st.message_start_time:
            st.message_start_time = t
        if t > st.message_end_time:
            st.message_end_time = t
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if self._chunk_messages == 0 or t < self._chunk_start:
            self._chunk_start = t
        if t > self._chunk_end:
            self._chunk_end = t
        rw = self._chunk
        idx = self._chunk_index.get(channel_id)
        if idx is None:
            idx = self._chunk_index[channel_id] = []
        idx.append((t, rw.count))
        self._chunk_messages += 1
        n = 22
        for p in parts:
            n += len(p) if type(p) is bytes else memoryview(p).nbytes
        rw.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, n, channel_id, sequence, t, publish_time))
        for p in parts:
            rw.write(p)
        self._maybe_close_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._out()
        offset = self._stream.tell()
        self._stats.metadata_count += 1
        Metadata(name=name, metadata=data).write(self._records)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._records.count, name=name))
        self._out()

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        self._out()
        offset = self._stream.tell()
        self._stats.attachment_count += 1
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=data).write(self._records)
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=self._records.count, create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))
        self._out()

    def flush(self) -> None:
        """Close the chunk in progress (if it has messages) and hand everything to the OS."""
        self._close_chunk()
        self._out()
        self._stream.flush()

    def finish(self) -> None:
        """The data end, the summary (schemas, channels, statistics, indexes, offsets), the
        footer and the closing magic; the stream stays open."""
        self._close_chunk()
        DataEnd(0).write(self._records)
        self._out()
        start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, items) -> None:
            g = summary.count
            for item in items:
                item.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=start + g,
                                         group_length=summary.count - g))

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, (self._stats,))
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = start + summary.count
        for o in offsets:
            o.write(summary)
        data = summary.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, start if data else 0, offset_start),
                         zlib.crc32(data))
        self._stream.write(data)
        Footer(summary_start=start if data else 0, summary_offset_start=offset_start,
               summary_crc=crc).write(self._records)
        self._out()
        self._stream.write(MAGIC)

    # -- chunks -----------------------------------------------------------------------------

    def _out(self) -> None:
        self._stream.write(self._records.end())

    def _maybe_close_chunk(self) -> None:
        if self._chunk.count > self._chunk_size:
            self._close_chunk()

    def _close_chunk(self) -> None:
        """The Chunk record, its message indexes and its chunk index; the compressed data goes
        to the stream as it is (not copied into a record buffer first)."""
        if self._chunk_messages == 0:
            return
        self._stats.chunk_count += 1
        records = self._chunk.end()
        data = self._compress(records) if self._compress is not None else records
        crc = zlib.crc32(records)
        self._out()
        stream = self._stream
        start = stream.tell()
        nm = self._name
        head = _CHUNK_HEAD.pack(Opcode.CHUNK, 8 + 8 + 8 + 4 + 4 + len(nm) + 8 + len(data),
                                self._chunk_start, self._chunk_end, len(records), crc, len(nm)) \
            + nm + _U64.pack(len(data))
        stream.write(head)
        stream.write(data)
        index = ChunkIndex(message_start_time=self._chunk_start, message_end_time=self._chunk_end,
                           chunk_start_offset=start, chunk_length=len(head) + len(data),
                           message_index_offsets={}, message_index_length=0,
                           compression=nm.decode(), compressed_size=len(data),
                           uncompressed_size=len(records))
        offset = stream.tell()
        rb = self._records
        for cid, entries in self._chunk_index.items():
            index.message_index_offsets[cid] = offset + rb.count
            MessageIndex(channel_id=cid, records=entries).write(rb)
        index.message_index_length = rb.count
        self._out()
        self._chunk_indexes.append(index)
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0
        self._chunk_index = {}
