"""Writing sessions and sidecars (docs/recording-format.md).

`RecordingWriter`: a rig session. Chunks are zstd-compressed (level 1 by default: half the CPU
of zstd's usual 3 for ~12 % more bytes) and closed at least every `flush_interval_s` of
recording time (and at `chunk_bytes`), then flushed to the OS, so a SIGKILL loses at most that
much: everything before the last closed chunk is read back (`tdcr recover`). The file is
written as `<name>.mcap.part` and renamed to `<name>.mcap` only once complete, so a `.mcap` is
always a finished recording. Only one thread at a time may call it (the daemon's writer
thread); the message builders of `tdcr.recording.codecs` are free functions so the encoding
thread can do the expensive part (JPEG). Per-frame images come as `Pieces` (serialised with the
pixels as their own buffer), copied once, into the chunk.

`SidecarWriter`: a labels or estimate sidecar, or a recovered recording: written to a
temporary file beside the target and renamed over it only when finished.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tdcr.atomic import publish, sync_close, temp_beside
from tdcr.recording.codecs import Encoded, Pieces
from tdcr.recording.errors import WriterError
from tdcr.recording.mcap_writer import COMPRESSIONS, LIBRARY, McapWriter, check_zstd_level
from tdcr.recording.naming import PART_SUFFIX, RECORDING_SUFFIX, part_path


@dataclass(frozen=True)
class WriterConfig:
    color_format: str = "jpeg"        # "jpeg" (foxglove.CompressedImage) | "raw" (RawImage rgb8)
    jpeg_quality: int = 90
    compression: str = "zstd"         # "zstd" | "lz4" | "none"
    zstd_level: int = 1               # 1: ~270 MB/s a core, 3 (zstd's default): ~140 MB/s, 12 % smaller
    # upper bound of one chunk before compression. 2 MiB (~3 frames): a chunk is still in the
    # CPU's caches when it is checksummed and compressed, which at 8 MiB it is not
    chunk_bytes: int = 2 * 1024 * 1024
    flush_interval_s: float = 0.5     # close a chunk at least this often (recording time)

    def __post_init__(self) -> None:
        if self.color_format not in ("jpeg", "raw"):
            raise WriterError(f"color_format must be 'jpeg' or 'raw', got {self.color_format!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise WriterError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if self.compression not in COMPRESSIONS:
            raise WriterError(f"compression must be zstd, lz4 or none, got {self.compression!r}")
        try:
            check_zstd_level(self.zstd_level)
        except ValueError as exc:
            raise WriterError(str(exc)) from None
        if not self.flush_interval_s > 0:
            raise WriterError(f"flush_interval_s must be > 0, got {self.flush_interval_s}")


def _flat(data: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata is str -> str: other values become JSON."""
    return {str(k): (v if isinstance(v, str) else json.dumps(v, sort_keys=True)) for k, v in data.items()}


class RecordingWriter:
    """One session file. Call order: open(), attachments/metadata, write()..., close()."""

    def __init__(self, path: str | Path, cfg: WriterConfig | None = None) -> None:
        self.path = Path(path)
        if self.path.suffix != RECORDING_SUFFIX:
            raise WriterError(f"{self.path}: a recording's name must end in {RECORDING_SUFFIX}")
        self.part_path = part_path(self.path)
        self.cfg = cfg or WriterConfig()
        self._fh: Any = None
        self._w: McapWriter | None = None
        self._seq: dict[str, int] = {}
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
        self._w = McapWriter(self._fh, chunk_size=self.cfg.chunk_bytes, compression=self.cfg.compression,
                             zstd_level=self.cfg.zstd_level)
        self._w.start("", LIBRARY)
        self._hard_flush()

    def _mcap(self) -> McapWriter:
        if self._w is None:
            raise WriterError(f"{self.path}: writer is not open")
        return self._w

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """Values are stringified (MCAP metadata is str -> str); dicts/lists become JSON."""
        self._mcap().add_metadata(name, _flat(data))
        self._hard_flush()

    def add_attachment(self, name: str, data: bytes, media_type: str, t_ns: int) -> None:
        self._mcap().add_attachment(int(t_ns), int(t_ns), name, media_type, bytes(data))
        self._hard_flush()

    def write(self, topic: str, msg: Any, t_ns: int) -> None:
        """One message: a protobuf message, an `Encoded` one (serialised already) or `Pieces`."""
        w = self._w
        if w is None:
            raise WriterError(f"{self.path}: writer is not open")
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        tm = type(msg)
        if tm is Pieces:
            cls, data = msg.type, msg.parts
        elif tm is Encoded:
            cls, data = msg.type, (msg.data,)
        else:
            cls, data = tm, (msg.SerializeToString(),)
        t = int(t_ns)
        try:
            cid = w.protobuf_channel(topic, cls)
        except TypeError as exc:
            raise WriterError(f"{self.path}: {exc}") from None
        w.add_message(cid, t, data, t, seq)
        self.messages += 1
        self._since_flush += 1
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self._last_flush_ns is None:
            self._last_flush_ns = t
        elif t - self._last_flush_ns >= self._flush_ns:
            self.flush(t)

    def flush(self, t_ns: int | None = None) -> None:
        """Close the chunk in progress and hand it to the OS (survives a SIGKILL from here on)."""
        if self._w is None or self._since_flush == 0:
            return
        self._w.flush()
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
        w = self._mcap()
        try:
            w.finish()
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


class SidecarWriter:
    """A file written whole or not at all: a temporary file beside `path` until close().
    `mcap` is the McapWriter to write through (started with `library`, `profile`)."""

    def __init__(self, path: str | Path, *, chunk_size: int = 1024 * 1024, compression: str = "zstd",
                 zstd_level: int = 3, profile: str = "", library: str = LIBRARY) -> None:
        self.path = Path(path)
        try:
            fd, self.tmp = temp_beside(self.path)
        except OSError as exc:
            raise WriterError(f"{self.path}: cannot create: {exc.strerror or exc}") from None
        self._fh = os.fdopen(fd, "wb")
        try:
            self.mcap = McapWriter(self._fh, chunk_size=chunk_size, compression=compression,
                                   zstd_level=zstd_level)
            self.mcap.start(profile, library)
        except BaseException:
            self.abort()
            raise

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        self.mcap.add_metadata(name, _flat(data))

    def write_message(self, topic: str, msg: Any, t_ns: int) -> None:
        self.mcap.write_message(topic, msg, t_ns, t_ns)

    def close(self, path: str | Path | None = None) -> Path:
        """Finish, sync and rename over the target (`path`, for a name known only at the end:
        in the same folder); on any failure nothing is left behind."""
        try:
            try:
                self.mcap.finish()
            finally:
                sync_close(self._fh)
            return publish(self.tmp, self.path if path is None else Path(path))
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise

    def abort(self) -> None:
        try:
            self._fh.close()
        except OSError:
            pass
        finally:
            self.tmp.unlink(missing_ok=True)


__all__ = ["WriterConfig", "RecordingWriter", "SidecarWriter", "WriterError", "PART_SUFFIX"]
