"""A readable copy of a recording cut short (SIGKILL, power loss) or damaged, never touching it.

The daemon closes a chunk at least every flush_interval_s, so a crashed session on disk is a
valid prefix of records followed by at most one partial record. The one reader keeps every
record that is whole, skips damaged chunks (reading on after them) and stops where the file
does; what it read is written into a new file with a proper summary, plus a `recovery`
metadata record saying what was cut and lost, and where. The output is written whole or not at
all: any failure to write it (a full disk, a read-only folder) leaves nothing behind.
"""

from __future__ import annotations

import errno
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap import records as R

from tdcr.recording.errors import RecordingError, WriterError
from tdcr.recording.naming import recovered_path
from tdcr.recording.reader import Recording, iter_records
from tdcr.recording.scan import Damage, RawMessage
from tdcr.recording.writer import SidecarWriter


class RecoverError(RuntimeError):
    """The input cannot be recovered, or the output cannot be written; names the file."""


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
    lost: list[Damage] = field(default_factory=list)   # damaged ranges skipped


def _write_error(out: Path, exc: OSError) -> RecoverError:
    name = errno.errorcode.get(exc.errno or 0, "")
    why = exc.strerror or str(exc)
    return RecoverError(f"{out}: cannot write the recovered recording: {why}" + (f" ({name})" if name else "")
                        + "; nothing was written")


def recover(src: str | Path, dst: str | Path | None = None, force: bool = False,
            progress: bool = False) -> RecoverResult:
    src = Path(src)
    out = Path(dst) if dst is not None else recovered_path(src)
    if out.exists() and out.resolve() == src.resolve():
        raise RecoverError(f"{src}: the output must be a new file, not the recording itself")
    if out.exists() and not force:
        raise RecoverError(f"{out}: exists already (use --force to replace it)")
    rec = Recording(src)
    try:
        records = iter_records(rec)
        first = next(records, None)
    except RecordingError as exc:
        raise RecoverError(str(exc)) from None
    if first is None or not isinstance(first[1], R.Header):
        raise RecoverError(f"{src}: no complete MCAP header; nothing to recover")
    made = [p for p in [out.parent, *out.parent.parents] if not p.exists()]   # folders -o creates
    try:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            w = SidecarWriter(out, profile=first[1].profile, library=first[1].library)
        except WriterError as exc:
            cause = exc.__context__ if isinstance(exc.__context__, OSError) else None
            raise (_write_error(out, cause) if cause else RecoverError(str(exc))) from None
        except OSError as exc:
            raise _write_error(out, exc) from None
        try:
            res = _copy(rec, records, w, progress)
            path = w.close()
        except OSError as exc:
            w.abort()
            raise _write_error(out, exc) from None
        except BaseException:
            w.abort()
            raise
    except BaseException:
        for p in made:                  # nothing left behind: not even the folders made for it
            try:
                p.rmdir()
            except OSError:
                break
        raise
    res.path = str(path)
    return res


def _copy(rec: Recording, records: Any, w: SidecarWriter, progress: bool) -> RecoverResult:
    from tdcr.progress import bar as progress_bar

    m = w.mcap
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    schemas: dict[int, R.Schema] = {}
    n_msg = n_att = n_meta = 0
    chunk_offsets: set[int] = set()
    last_t = 0
    bar = progress_bar(total=rec.size or None, unit="B", unit_scale=True, desc="recover", enabled=progress)
    done = 0
    try:
        for offset, r in records:
            if offset > done:
                bar.update(offset - done)
                done = offset
            if type(r) is RawMessage:
                cid = channel_ids.get(r.channel_id)
                if cid is None:
                    continue
                m.add_message(cid, r.log_time, bytes(r.data), r.publish_time, r.sequence)
                chunk_offsets.add(offset)
                n_msg += 1
                last_t = max(last_t, r.log_time)
            elif isinstance(r, R.Schema):
                schemas[r.id] = r
                if r.id not in schema_ids:
                    schema_ids[r.id] = m.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, R.Channel):
                if r.id in channel_ids:
                    continue
                sid = 0
                if r.schema_id:
                    if r.schema_id not in schema_ids and r.schema_id in schemas:
                        s = schemas[r.schema_id]
                        schema_ids[s.id] = m.register_schema(s.name, s.encoding, s.data)
                    sid = schema_ids.get(r.schema_id, 0)
                channel_ids[r.id] = m.register_channel(r.topic, r.message_encoding, sid, dict(r.metadata))
            elif isinstance(r, R.Attachment):
                m.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
                n_att += 1
            elif isinstance(r, R.Metadata):
                m.add_metadata(r.name, dict(r.metadata))
                n_meta += 1
    finally:
        bar.close()
    complete = rec.complete and not rec.truncated
    stopped = rec.stopped_at if rec.stopped_at is not None else rec.size
    if rec.truncated:
        reason = rec.stop_reason
    elif rec.damaged:
        reason = f"recording was complete; {len(rec.damaged)} damaged range(s) skipped"
    else:
        reason = "recording was complete; copied"
    lost = list(rec.damaged)
    m.add_metadata("recovery", {
        "source": os.path.basename(rec.path), "source_bytes": str(rec.size), "stopped_at_byte": str(stopped),
        "complete": str(complete).lower(), "reason": reason, "messages": str(n_msg),
        "last_log_time_ns": str(last_t), "damaged": json.dumps([d.as_dict() for d in lost]),
    })
    return RecoverResult(source=str(rec.path), path="", messages=n_msg, chunks=len(chunk_offsets),
                         attachments=n_att, metadata=n_meta, complete=complete, stopped_at=stopped,
                         source_bytes=rec.size, reason=reason, last_log_time=last_t, lost=lost)
