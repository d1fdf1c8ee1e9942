"""Finishing an output file so that it is either complete under its name or not there.

Every writer of the toolkit writes to a temporary name beside the target, then: flush, fsync,
close, rename over the target, fsync the folder. The last step is what makes the rename itself
survive a power cut (without it the folder entry may still name the old file, or nothing).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO, Any


def sync_close(fh: IO[Any]) -> None:
    """Flush and fsync an open file, then close it (closed even when the sync fails)."""
    try:
        fh.flush()
        os.fsync(fh.fileno())
    finally:
        fh.close()


def fsync_dir(path: str | Path) -> None:
    """fsync a folder (its entries); a file system that cannot open folders is left as it is."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def publish(tmp: str | Path, final: str | Path) -> Path:
    """Rename a finished (synced, closed) temporary file over `final`, durably."""
    final = Path(final)
    os.replace(tmp, final)
    fsync_dir(final.parent)
    return final


def publish_dir(tmp: str | Path, final: str | Path) -> Path:
    """Rename a finished temporary folder to `final`, durably; a folder already there is replaced
    (moved aside first, removed once the new one is in place, so `final` is never half of each)."""
    import shutil

    final = Path(final)
    if final.exists():
        old = final.parent / f".{final.name}.old-{os.getpid()}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    fsync_dir(final.parent)
    return final


def temp_beside(final: str | Path) -> tuple[int, Path]:
    """A new temporary file beside `final` (an open fd and its path), for `publish` once done.

    It has the mode the user's umask gives a new file, not mkstemp's 0600, so that colleagues
    sharing a folder can read the finished file.
    """
    import tempfile

    final = Path(final)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    return fd, Path(tmp)


def write_bytes_atomic(final: str | Path, data: bytes) -> Path:
    """Write `data` to `final` through a temporary file beside it (see the module docstring)."""
    final = Path(final)
    fd, tmp = temp_beside(final)
    try:
        fh = os.fdopen(fd, "wb")
        try:
            fh.write(data)
        finally:
            sync_close(fh)
        return publish(tmp, final)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
