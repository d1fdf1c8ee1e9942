"""The records of an MCAP file in file order, read so that damage costs only what it touches.

One sequential pass over the top-level records (no reliance on the summary for reading, so a
file cut short by a crash reads up to its last complete record). Chunks are handed out unopened;
`chunk_records` decompresses one (CRC checked) and parses its messages in place.

Damage: a record that does not parse, a chunk that does not decompress or fails its CRC, is
skipped and noted as a `Damage` (byte range, the time range it held where known), and reading
goes on at the next record that is whole:
- in a complete file (footer and summary intact, summary CRC checked), by the summary's chunk
  index: the damaged chunk's end, or the next indexed chunk after an unparseable record (and
  the summary's schemas and channels are handed out right after the header, so a damaged chunk
  does not take the channel definitions later chunks need with it);
- in a truncated one, right after a damaged chunk whose own header is consistent, else by
  scanning forward to the next chunk that parses, decompresses and passes its CRC.
Where nothing whole follows, the file is taken as ending there (`Scan.stopped_at`).
"""

from __future__ import annotations

import mmap
import struct
import threading
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO, Iterator

from mcap import records as R
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode

from tdcr.recording.errors import RecordingError

MAGIC = b"\x89MCAP0\r\n"
_OP_LEN = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")      # channel id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQII")   # start, end, uncompressed size, crc, compression length
_FOOTER = struct.Struct("<BQQQI")       # opcode, length, summary start, summary offset start, crc
_FOOTER_SIZE = _FOOTER.size             # 29
_COMPRESSIONS = ("zstd", "lz4", "")
_TOP_LEVEL = {Opcode.HEADER: R.Header, Opcode.FOOTER: R.Footer, Opcode.SCHEMA: R.Schema,
              Opcode.CHANNEL: R.Channel, Opcode.ATTACHMENT: R.Attachment, Opcode.METADATA: R.Metadata,
              Opcode.DATA_END: R.DataEnd}
_SKIPPED = {Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX,
            Opcode.STATISTICS, Opcode.SUMMARY_OFFSET}
# a chunk's compression name with its length before it (at byte 37 of the record)
_PATTERNS = {"zstd": b"\x04\x00\x00\x00zstd", "lz4": b"\x03\x00\x00\x00lz4", "": b"\x00\x00\x00\x00"}
_KNOWN = set(_TOP_LEVEL) | _SKIPPED | {Opcode.CHUNK, Opcode.MESSAGE}


class RawMessage:
    """A message record without a copy of its payload (`data` is a view of the chunk)."""

    __slots__ = ("channel_id", "sequence", "log_time", "publish_time", "data")

    def __init__(self, channel_id: int, sequence: int, log_time: int, publish_time: int, data: Any) -> None:
        self.channel_id, self.sequence, self.log_time = channel_id, sequence, log_time
        self.publish_time, self.data = publish_time, data


@dataclass
class ChunkRef:
    """A chunk record, not yet decompressed."""

    offset: int                      # byte offset of the record
    length: int                      # whole record, opcode and length included
    compression: str
    start_ns: int
    end_ns: int
    uncompressed_size: int
    crc: int
    data: Any                        # the compressed records (a view of the record's bytes)


@dataclass
class Damage:
    """A byte range skipped as unreadable, and the message times it held (None: not known)."""

    offset: int
    end: int                         # first byte read again (the file's size: nothing after)
    reason: str
    start_ns: int | None = None
    end_ns: int | None = None

    def describe(self) -> str:
        if self.start_ns is not None and self.end_ns is not None:
            span = f"messages {self.start_ns}..{self.end_ns} ns ({(self.end_ns - self.start_ns) / 1e9:.3f} s)"
        elif self.start_ns is not None:
            span = f"messages from {self.start_ns} ns on"
        else:
            span = "messages of unknown time"
        return f"bytes {self.offset}..{self.end}: {span} lost ({self.reason})"

    def as_dict(self) -> dict:
        return {"offset": self.offset, "end": self.end, "start_ns": self.start_ns, "end_ns": self.end_ns,
                "reason": self.reason}


@dataclass
class Summary:
    """What a complete file's summary says (CRC checked)."""

    chunks: list[R.ChunkIndex]
    start: int = 0                   # byte offset of the summary section
    schemas: dict[int, R.Schema] = field(default_factory=dict)
    channels: dict[int, R.Channel] = field(default_factory=dict)
    statistics: R.Statistics | None = None


def check_magic(path: Path) -> int:
    """The file's size; RecordingError if it cannot be opened or does not start as MCAP."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            fh.seek(0, 2)
            size = fh.tell()
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc.strerror or exc}") from None
    if head != MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (bad magic at byte 0)")
    return size


def read_summary(fh: BinaryIO, size: int) -> Summary | None:
    """The summary of a file that ends with a valid footer and summary, else None."""
    if size < 8 + _FOOTER_SIZE + 8:
        return None
    fh.seek(size - 8 - _FOOTER_SIZE)
    tail = fh.read(_FOOTER_SIZE + 8)
    if tail[-8:] != MAGIC:
        return None
    op, length, start, offsets_start, crc = _FOOTER.unpack_from(tail)
    if op != Opcode.FOOTER or length != 20 or not 8 < start <= size - 8 - _FOOTER_SIZE:
        return None
    fh.seek(start)
    data = fh.read(size - 8 - _FOOTER_SIZE - start)
    if crc and zlib.crc32(tail[:_FOOTER_SIZE - 4], zlib.crc32(data)) != crc:
        return None
    out = Summary(chunks=[], start=start)
    off = 0
    try:
        while off + 9 <= len(data):
            op, length = _OP_LEN.unpack_from(data, off)
            body = data[off + 9:off + 9 + length]
            if len(body) != length:
                return None
            stream = ReadDataStream(BytesIO(body))
            if op == Opcode.CHUNK_INDEX:
                out.chunks.append(R.ChunkIndex.read(stream))
            elif op == Opcode.SCHEMA:
                s = R.Schema.read(stream)
                out.schemas[s.id] = s
            elif op == Opcode.CHANNEL:
                c = R.Channel.read(stream)
                out.channels[c.id] = c
            elif op == Opcode.STATISTICS:
                out.statistics = R.Statistics.read(stream)
            off += 9 + length
    except Exception:        # a summary that checks out but does not parse: do without it
        return None
    out.chunks.sort(key=lambda c: c.chunk_start_offset)
    return out


def _parse_chunk(buf: bytes, offset: int, length: int) -> ChunkRef:
    """A chunk record's body (`buf` holds the body only; the chunk's data stays a view of it);
    ValueError where it is inconsistent."""
    t0, t1, usize, crc, clen = _CHUNK_HEAD.unpack_from(buf, 0)
    if clen > 8:
        raise ValueError(f"compression name of {clen} bytes")
    comp = bytes(buf[32:32 + clen]).decode("ascii")
    if comp not in _COMPRESSIONS:
        raise ValueError(f"unknown compression {comp!r}")
    (dlen,) = struct.unpack_from("<Q", buf, 32 + clen)
    if 40 + clen + dlen != length:
        raise ValueError(f"chunk of {length} bytes says it holds {dlen} bytes of records")
    return ChunkRef(offset, 9 + length, comp, t0, t1, usize, crc, memoryview(buf)[40 + clen:40 + clen + dlen])


_local = threading.local()


def _zstd() -> Any:
    """This thread's zstd decompressor: a fresh one a chunk costs more than the decompression
    of a small chunk (its window is new memory each time); one object is not for two threads."""
    d = getattr(_local, "zstd", None)
    if d is None:
        import zstandard
        d = _local.zstd = zstandard.ZstdDecompressor()
    return d


def decompress(chunk: ChunkRef) -> bytes:
    """The chunk's records, decompressed and checked against its CRC; ValueError if damaged."""
    if chunk.compression == "zstd":
        import zstandard
        try:
            data = _zstd().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        except zstandard.ZstdError as exc:
            _local.zstd = None            # start the next chunk with a clean one
            raise ValueError(f"zstd: {exc}") from None
    elif chunk.compression == "lz4":
        import lz4.frame
        try:
            data = lz4.frame.decompress(chunk.data)
        except RuntimeError as exc:
            raise ValueError(f"lz4: {exc}") from None
    else:
        data = chunk.data
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"decompresses to {len(data)} bytes, the header says {chunk.uncompressed_size}")
    if chunk.crc and zlib.crc32(data) != chunk.crc:
        raise ValueError("CRC mismatch")
    return data


def chunk_records(data: bytes) -> list:
    """Records of a decompressed chunk: messages as RawMessage (payload not copied), schemas and
    channels parsed by mcap; ValueError where a record runs past the chunk or does not parse."""
    out: list = []
    mv = memoryview(data)
    off, n = 0, len(data)
    while off + 9 <= n:
        op, length = _OP_LEN.unpack_from(data, off)
        body = off + 9
        end = body + length
        if end > n:
            raise ValueError(f"record at chunk offset {off} runs past the chunk")
        if op == Opcode.MESSAGE:
            if length < 22:
                raise ValueError(f"message record at chunk offset {off} of {length} bytes")
            ch, seq, log_time, pub = _MSG_HEAD.unpack_from(data, body)
            out.append(RawMessage(ch, seq, log_time, pub, mv[body + 22:end]))
        elif op == Opcode.SCHEMA:
            out.append(R.Schema.read(ReadDataStream(BytesIO(data[body:end]))))
        elif op == Opcode.CHANNEL:
            out.append(R.Channel.read(ReadDataStream(BytesIO(data[body:end]))))
        off = end
    if off != n:
        raise ValueError(f"{n - off} stray bytes at the end of the chunk")
    return out


class Scan:
    """The top-level records of one file, in order, with damage skipped (module docstring).

    After iterating: `complete` (the footer was reached), `stopped_at`/`stop_reason` (where the
    readable part ends, when it ends before the footer), `damage` (ranges skipped on the way).
    Chunks found damaged while being decompressed are reported back with `chunk_damaged`.
    """

    def __init__(self, path: str | Path, size: int | None = None) -> None:
        self.path = Path(path)
        self.size = check_magic(self.path) if size is None else size
        self.complete = False
        self.stopped_at: int | None = None
        self.stop_reason = ""
        self.damage: list[Damage] = []
        self.summary: Summary | None = None
        self._resume: int | None = None        # where to go on after a chunk found damaged
        self._last_end_ns: int | None = None   # newest message time of the chunks read so far
        self._compressions: set[str] = set()    # of the chunks that parsed: what a scan looks for

    # -- damage -----------------------------------------------------------------------------

    def _indexed(self, offset: int) -> R.ChunkIndex | None:
        if self.summary is None:
            return None
        for c in self.summary.chunks:
            if c.chunk_start_offset == offset:
                return c
        return None

    def _next_indexed(self, offset: int) -> R.ChunkIndex | None:
        if self.summary is None:
            return None
        for c in self.summary.chunks:
            if c.chunk_start_offset > offset:
                return c
        return None

    def _find_chunk(self, fh: BinaryIO, start: int) -> ChunkRef | None:
        """The first chunk at or after byte `start` that is whole: its header consistent, its
        data decompressing to what the header says and passing the CRC."""
        if start >= self.size:
            return None
        fh.seek(0)
        try:
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        except (ValueError, OSError):
            return None
        try:
            patterns = {k: p for k, p in _PATTERNS.items() if not self._compressions or k in self._compressions}
            nxt = {k: mm.find(p, start + 37) for k, p in patterns.items()}
            while True:
                live = {k: v for k, v in nxt.items() if v >= 0}
                if not live:
                    return None
                kind = min(live, key=live.get)
                hit = live[kind]
                nxt[kind] = mm.find(patterns[kind], hit + 1)
                c = hit - 37                       # the compression name's length is at byte 37
                if mm[c] != Opcode.CHUNK:
                    continue
                (length,) = struct.unpack_from("<Q", mm, c + 1)
                if length < 40 or c + 9 + length > self.size:
                    continue
                try:
                    ref = _parse_chunk(mm[c + 9:c + 9 + length], c, length)
                    if ref.start_ns > ref.end_ns:
                        continue
                    decompress(ref)
                except (ValueError, UnicodeDecodeError, struct.error):
                    continue
                return ref
        finally:
            mm.close()

    def _damaged(self, fh: BinaryIO, offset: int, reason: str, whole_end: int | None) -> int | None:
        """Note the damage at `offset`; the offset to go on at, None if nothing whole follows.
        `whole_end`: where the damaged record ends by its own (consistent) header, if it does."""
        idx = self._indexed(offset)
        if idx is not None:            # a chunk of the index: its extent and times are known
            end = idx.chunk_start_offset + idx.chunk_length
            self.damage.append(Damage(offset, end, reason, idx.message_start_time, idx.message_end_time))
            return end
        if self.summary is not None:
            nxt = self._next_indexed(offset)
            end = nxt.chunk_start_offset if nxt is not None else None
            if end is None and whole_end is not None:
                end = whole_end
            self.damage.append(Damage(offset, end if end is not None else self.size, reason,
                                      self._last_end_ns, nxt.message_start_time if nxt is not None else None))
            return end
        if whole_end is not None and self._plausible(fh, whole_end):
            end = whole_end
            after = self._find_chunk(fh, end)
            self.damage.append(Damage(offset, end, reason, self._last_end_ns,
                                      after.start_ns if after is not None else None))
            return end
        after = self._find_chunk(fh, offset + 1)
        end = after.offset if after is not None else self.size
        self.damage.append(Damage(offset, end, reason, self._last_end_ns,
                                  after.start_ns if after is not None else None))
        return after.offset if after is not None else None

    def _plausible(self, fh: BinaryIO, offset: int) -> bool:
        """Whether a whole record seems to start at `offset` (a known opcode whose length fits)."""
        if offset + 9 > self.size:
            return False
        fh.seek(offset)
        op, length = _OP_LEN.unpack(fh.read(9))
        return op in _KNOWN and offset + 9 + length <= self.size

    def chunk_damaged(self, chunk: ChunkRef, reason: str) -> None:
        """A chunk handed out by records() did not decode: note it, and go on after it."""
        with open(self.path, "rb") as fh:
            self._resume = self._damaged(fh, chunk.offset, f"chunk does not decode: {reason}",
                                         chunk.offset + chunk.length)
        if self._resume is None:
            self._resume = self.size

    def chunk_read(self, chunk: ChunkRef) -> None:
        """A chunk handed out by records() decoded: its times bound the next damage."""
        if self._last_end_ns is None or chunk.end_ns > self._last_end_ns:
            self._last_end_ns = chunk.end_ns

    # -- records ----------------------------------------------------------------------------

    def records(self, skip_chunks: bool = False) -> Iterator[tuple[int, Any]]:
        """(offset, record): Header, Schema, Channel, Message (outside chunks), Metadata,
        Attachment, DataEnd, Footer as mcap.records, chunks as ChunkRef (None with skip_chunks)."""
        with open(self.path, "rb") as fh:
            self.summary = read_summary(fh, self.size)
            pos = 8
            while True:
                if self._resume is not None:
                    pos, self._resume = self._resume, None
                fh.seek(pos)
                start = pos
                hdr = fh.read(9)
                if len(hdr) < 9:
                    self._stop(start, "file ends without a footer" if not hdr else "file ends inside a record header")
                    return
                op, length = _OP_LEN.unpack(hdr)
                pos = start + 9 + length
                if op not in _KNOWN or length > self.size - start - 9:
                    why = (f"record (opcode {op}) of {length} bytes runs past the end of the file"
                           if op in _KNOWN else f"no record starts here (opcode {op})")
                    if self.summary is None and op in _KNOWN and self._find_chunk(fh, start + 1) is None:
                        self._stop(start, why)          # a record cut short: the file's end
                        return
                    pos = self._skip(fh, start, why)
                    if pos is None:
                        return
                    continue
                if op in _SKIPPED:
                    continue
                if op == Opcode.CHUNK:
                    if skip_chunks:
                        yield start, None
                        continue
                    body = fh.read(length)
                    try:
                        ref = _parse_chunk(body, start, length)
                    except (ValueError, UnicodeDecodeError, struct.error) as exc:
                        pos = self._skip(fh, start, f"chunk does not parse: {exc}")
                        if pos is None:
                            return
                        continue
                    self._compressions.add(ref.compression)
                    yield start, ref
                    continue
                body = fh.read(length)
                try:
                    stream = ReadDataStream(BytesIO(body))
                    record = R.Message.read(stream, length) if op == Opcode.MESSAGE else _TOP_LEVEL[op].read(stream)
                except Exception as exc:   # a record garbled
                    pos = self._skip(fh, start, f"record (opcode {op}) does not parse: {type(exc).__name__}: {exc}")
                    if pos is None:
                        return
                    continue
                yield start, record
                if op == Opcode.HEADER and self.summary is not None:
                    # the summary's schemas and channels up front: a damaged chunk that held the
                    # first definition of a channel does not cost the messages of later chunks
                    for r in (*self.summary.schemas.values(), *self.summary.channels.values()):
                        yield self.summary.start, r
                if op == Opcode.DATA_END:
                    if self.summary is None:                # no summary that checks out follows
                        self._stop(pos, "the summary after the data end is missing or damaged "
                                        "(every data record before it was read)")
                        return
                    pos = self.size - 8 - _FOOTER_SIZE      # the summary was read already
                if op == Opcode.FOOTER:
                    self.complete = True
                    return

    def _skip(self, fh: BinaryIO, at: int, why: str) -> int | None:
        """Where to read on after an unreadable record at `at`; None (and the file ends there)
        when nothing whole follows."""
        nxt = self._damaged(fh, at, why, None)
        if nxt is None:
            self._stop(at, why)
        return nxt

    def _stop(self, at: int, why: str) -> None:
        self.stopped_at, self.stop_reason = at, why
