"""Choosing the zstd level of MCAP chunks.

`mcap.writer.Writer` compresses each chunk with `zstandard.compress(data)`: level 3, and no
argument to ask for another. On a 640x480 RGB-D session that is the largest CPU cost of the
recording daemon (~4.8 ms per frame here); level 1 takes half of it for files ~12 % bigger
(docs/capture.md has the figures). This module stands in for `zstandard` inside `mcap.writer`:
it compresses at the level the calling thread asked for with `set_level` and at zstandard's
own default (3) otherwise, so any other MCAP writer in the process is unchanged.

The substitution happens once, on import; everything else `mcap.writer` might use of
`zstandard` is passed through.
"""

from __future__ import annotations

import threading
from typing import Any

import zstandard

DEFAULT_LEVEL = 3          # what zstandard.compress() uses
MIN_LEVEL, MAX_LEVEL = -7, 22


class _LevelledZstd:
    """`zstandard` as mcap.writer sees it, with a per-thread compression level."""

    def __init__(self) -> None:
        self._tls = threading.local()

    def set_level(self, level: int) -> None:
        self._tls.level = int(level)

    def thread_level(self) -> int | None:
        return getattr(self._tls, "level", None)

    def compress(self, data: bytes) -> bytes:
        level = getattr(self._tls, "level", DEFAULT_LEVEL)
        cache = getattr(self._tls, "compressors", None)
        if cache is None:
            cache = self._tls.compressors = {}
        c = cache.get(level)
        if c is None:       # a ZstdCompressor must not be shared between threads
            c = cache[level] = zstandard.ZstdCompressor(level=level)
        return c.compress(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(zstandard, name)


_SHIM = _LevelledZstd()


def _install() -> None:
    import mcap.writer as mw

    if getattr(mw, "zstandard", None) is not _SHIM:
        mw.zstandard = _SHIM  # type: ignore[assignment]


def check_level(level: int) -> int:
    if int(level) != level or not MIN_LEVEL <= level <= MAX_LEVEL or level == 0:
        raise ValueError(f"zstd level must be an integer in {MIN_LEVEL}..{MAX_LEVEL} other than 0, "
                         f"got {level}")
    return int(level)


def set_level(level: int) -> None:
    """Compress the chunks this thread's MCAP writers close at `level` from now on."""
    _SHIM.set_level(check_level(level))


def thread_level() -> int | None:
    """The level this thread asked for with set_level (None: never; it compresses at 3)."""
    return _SHIM.thread_level()


_install()

__all__ = ["set_level", "thread_level", "check_level", "DEFAULT_LEVEL"]
