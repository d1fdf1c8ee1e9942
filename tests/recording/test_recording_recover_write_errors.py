"""`tdcr recover` that cannot write its output (a full disk, a read-only folder): one clear line,
a non-zero exit, nothing half-written. Tests run as root, which chmod does not stop, so the
failures are injected where the OS would report them."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

import pytest

from capture.recover import main as recover_main
from tdcr.recording import writer as RW
from tdcr.recording.recover import RecoverError, recover

from fixtures.chunked_session import write_chunked_session


@pytest.fixture(scope="module")
def cut(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("wr")
    full = write_chunked_session(d / "s.mcap")
    data = full.read_bytes()
    part = d / "s.mcap.part"
    part.write_bytes(data[: len(data) * 2 // 3])
    return part


class _FullDisk:
    """A file object that takes `room` bytes, then fails as a full disk does."""

    def __init__(self, fh, room: int) -> None:
        self._fh, self._room = fh, room

    def write(self, data) -> int:
        n = memoryview(data).nbytes
        if n > self._room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._room -= n
        return self._fh.write(data)

    def __getattr__(self, name):
        return getattr(self._fh, name)


def _only_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize("room", [0, 5_000, 60_000])
def test_disk_full_while_writing(cut, tmp_path, monkeypatch, capsys, room):
    real = os.fdopen
    monkeypatch.setattr(RW.os, "fdopen", lambda fd, mode: _FullDisk(real(fd, mode), room))
    out = tmp_path / "o"
    out.mkdir()
    with pytest.raises(RecoverError, match=r"o/x\.mcap: cannot write the recovered recording: No space left "
                                           r"on device \(ENOSPC\); nothing was written"):
        recover(cut, out / "x.mcap")
    assert list(out.iterdir()) == []
    assert recover_main([str(cut), "-o", str(out / "x.mcap")]) == 1
    err = capsys.readouterr().err
    assert "ENOSPC" in _only_line(err) and "Traceback" not in err
    assert list(out.iterdir()) == []


def test_disk_full_at_sync(cut, tmp_path, monkeypatch, capsys):
    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "fsync", fsync)
    assert recover_main([str(cut), "-o", str(tmp_path / "y.mcap")]) == 1
    assert "No space left on device" in _only_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("code", [errno.EROFS, errno.EACCES])
def test_read_only_or_forbidden_folder(cut, tmp_path, monkeypatch, capsys, code):
    def mkstemp(*a, **kw):
        raise OSError(code, os.strerror(code))
    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)      # where every output file starts
    out = tmp_path / "ro"
    out.mkdir()
    assert recover_main([str(cut), "-o", str(out / "z.mcap")]) == 1
    line = _only_line(capsys.readouterr().err)
    assert line.startswith("tdcr recover: ") and str(out / "z.mcap") in line
    assert os.strerror(code) in line and errno.errorcode[code] in line
    assert list(out.iterdir()) == []


def test_output_folder_cannot_be_made(cut, tmp_path, monkeypatch, capsys):
    def mkdir(self, *a, **kw):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
    monkeypatch.setattr(Path, "mkdir", mkdir)
    assert recover_main([str(cut), "-o", str(tmp_path / "new" / "z.mcap")]) == 1
    assert "Read-only file system (EROFS)" in _only_line(capsys.readouterr().err)


def test_folders_made_for_the_output_are_removed_again(cut, tmp_path, monkeypatch, capsys):
    real = os.fdopen
    monkeypatch.setattr(RW.os, "fdopen", lambda fd, mode: _FullDisk(real(fd, mode), 20_000))
    assert recover_main([str(cut), "-o", str(tmp_path / "a" / "b" / "z.mcap")]) == 1
    assert "ENOSPC" in _only_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []
