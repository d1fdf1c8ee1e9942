"""`tdcr recover X.mcap[.part]`: rewrite a recording cut short (SIGKILL, power loss) into a
valid MCAP beside it, never touching the original.

The daemon closes a chunk at least every flush_interval_s, so the file on disk is a valid prefix
of records followed by at most one partial record. This reads records in order, keeps every one
that is complete (chunks only if they decompress and pass their CRC), stops at the first broken
byte, and writes the kept schemas, channels, messages, metadata and attachments into a new file
with a proper summary, plus a `recovery` metadata record saying what was cut and where.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from mcap import records as R
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer
from tdcr.progress import bar as progress_bar

from capture.writer import PART_SUFFIX
from tdcr.atomic import publish, sync_close

log = logging.getLogger(__name__)


class RecoverError(RuntimeError):
    """The input cannot be recovered (not MCAP, unreadable header); names the file."""


@dataclass
class RecoverResult:
    source: str
    path: str
    messages: int
    chunks: int
    attachments: int
    metadata: int
    complete: bool                   # the source had its footer (nothing was cut)
    stopped_at: int                  # byte offset of the first byte not used
    source_bytes: int
    reason: str
    last_log_time: int               # newest message kept, host ns (0 if none)


def default_output(src: Path) -> Path:
    name = src.name
    if name.endswith(".mcap" + PART_SUFFIX):
        stem = name[: -len(".mcap" + PART_SUFFIX)]
    elif name.endswith(".mcap"):
        stem = name[: -len(".mcap")]
    else:
        stem = name
    return src.with_name(f"{stem}.recovered.mcap")


class _Counting:
    """File wrapper that knows how far the reader got (the offset after the last good record)."""

    def __init__(self, fh, progress=None) -> None:
        self.fh = fh
        self.progress = progress

    def read(self, n: int = -1) -> bytes:
        data = self.fh.read(n)
        if self.progress is not None:
            self.progress.update(len(data))
        if n is not None and n > 0 and len(data) < n:
            raise EOFError(f"file ends at byte {self.fh.tell()} inside a record")
        return data

    def tell(self) -> int:
        return self.fh.tell()


def recover(src: str | Path, dst: str | Path | None = None, force: bool = False,
            progress: bool = False) -> RecoverResult:
    src = Path(src)
    out = Path(dst) if dst is not None else default_output(src)
    if out.resolve() == src.resolve():
        raise RecoverError(f"{src}: the output must be a new file, not the recording itself")
    if out.exists() and not force:
        raise RecoverError(f"{out}: exists already (use --force to replace it)")
    try:
        fh = open(src, "rb")
    except OSError as exc:
        raise RecoverError(f"{src}: cannot open: {exc}") from exc
    size = src.stat().st_size
    with fh:
        if fh.read(8)[:5] != b"\x89MCAP":
            raise RecoverError(f"{src}: not an MCAP file (bad magic at byte 0)")
        fh.seek(0)
        bar = progress_bar(total=size, unit="B", unit_scale=True, desc="recover", enabled=progress)
        counted = _Counting(fh, bar)
        reader = StreamReader(counted, emit_chunks=True, validate_crcs=False)  # type: ignore[arg-type]
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
        try:
            ofh = os.fdopen(fd, "wb")
            try:
                res = _copy(reader, counted, ofh, str(src), size)
            finally:
                sync_close(ofh)
            publish(tmp, out)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        finally:
            bar.close()
    res.path = str(out)
    return res


def _copy(reader: StreamReader, counted: _Counting, ofh, src: str, size: int) -> RecoverResult:
    w = Writer(ofh, compression=CompressionType.ZSTD)
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    pending_schemas: dict[int, R.Schema] = {}
    n_msg = n_chunks = n_att = n_meta = 0
    last_t = 0
    complete = False
    reason = ""
    good_offset = 8
    header_seen = False

    def add_schema(s: R.Schema) -> None:
        if s.id not in schema_ids:
            schema_ids[s.id] = w.register_schema(s.name, s.encoding, s.data)

    def add_channel(c: R.Channel) -> None:
        if c.id in channel_ids:
            return
        sid = 0
        if c.schema_id:
            if c.schema_id not in schema_ids and c.schema_id in pending_schemas:
                add_schema(pending_schemas[c.schema_id])
            sid = schema_ids.get(c.schema_id, 0)
        channel_ids[c.id] = w.register_channel(c.topic, c.message_encoding, sid, dict(c.metadata))

    def add_message(m: R.Message) -> None:
        nonlocal n_msg, last_t
        cid = channel_ids.get(m.channel_id)
        if cid is None:
            return
        w.add_message(cid, m.log_time, m.data, m.publish_time, m.sequence)
        n_msg += 1
        last_t = max(last_t, m.log_time)

    def add_record(r) -> None:
        """Schemas, channels and messages alike, whether inside a chunk or between chunks."""
        if isinstance(r, R.Schema):
            pending_schemas[r.id] = r
            add_schema(r)
        elif isinstance(r, R.Channel):
            add_channel(r)
        elif isinstance(r, R.Message):
            add_message(r)

    it = reader.records
    while True:
        try:
            rec = next(it)
        except StopIteration:
            break
        except Exception as exc:
            reason = f"{type(exc).__name__}: {exc}"
            break
        if isinstance(rec, R.Header):
            header_seen = True
            w.start(rec.profile, rec.library)
        elif isinstance(rec, R.Chunk):
            try:
                inner = breakup_chunk(rec, validate_crc=True)
            except Exception as exc:
                reason = f"chunk ending near byte {counted.tell()} is damaged: {type(exc).__name__}: {exc}"
                break
            for r in inner:
                add_record(r)
            n_chunks += 1
        elif isinstance(rec, (R.Schema, R.Channel, R.Message)):
            add_record(rec)
        elif isinstance(rec, R.Attachment):
            w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            n_att += 1
        elif isinstance(rec, R.Metadata):
            w.add_metadata(rec.name, dict(rec.metadata))
            n_meta += 1
        elif isinstance(rec, (R.DataEnd, R.Footer)):
            complete = True
            break
        good_offset = counted.tell()
    if not header_seen:
        raise RecoverError(f"{src}: no complete MCAP header; nothing to recover")
    if not complete and not reason:
        reason = f"file ends at byte {size} without its summary"
    if complete:
        reason = "recording was complete; copied"
    w.add_metadata("recovery", {
        "source": os.path.basename(src), "source_bytes": str(size), "stopped_at_byte": str(good_offset),
        "complete": str(complete).lower(), "reason": reason, "messages": str(n_msg),
        "last_log_time_ns": str(last_t),
    })
    w.finish()
    return RecoverResult(source=src, path="", messages=n_msg, chunks=n_chunks, attachments=n_att,
                         metadata=n_meta, complete=complete, stopped_at=good_offset, source_bytes=size,
                         reason=reason, last_log_time=last_t)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr recover", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", help="a truncated recording (.mcap or .mcap.part)")
    ap.add_argument("-o", "--output", help="output path (default: <session>.recovered.mcap beside it)")
    ap.add_argument("--force", action="store_true", help="replace an existing output file")
    args = ap.parse_args(argv)
    try:
        res = recover(args.recording, args.output, force=args.force, progress=sys.stderr.isatty())
    except RecoverError as exc:
        print(f"tdcr recover: {exc}", file=sys.stderr)
        return 1
    lost = res.source_bytes - res.stopped_at
    print(res.path)
    print(f"{res.messages} messages in {res.chunks} chunks, {res.attachments} attachments, "
          f"{res.metadata} metadata; {lost} trailing bytes not used ({res.reason})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
