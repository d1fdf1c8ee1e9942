"""tdcr.atomic: a finished file appears under its name whole, or not at all."""

import os

import pytest

from tdcr import atomic


def test_publish_renames_and_syncs_the_folder(tmp_path, monkeypatch):
    tmp, final = tmp_path / ".x.tmp", tmp_path / "x.bin"
    final.write_bytes(b"old")
    fh = open(tmp, "wb")
    fh.write(b"new")
    atomic.sync_close(fh)
    assert fh.closed
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (synced.append(os.readlink(f"/proc/self/fd/{fd}")),
                                                       real_fsync(fd)))
    assert atomic.publish(tmp, final) == final
    assert final.read_bytes() == b"new" and not tmp.exists()
    assert str(tmp_path) in synced                    # the rename itself was made durable


def test_sync_close_closes_even_when_the_sync_fails(tmp_path, monkeypatch):
    fh = open(tmp_path / "y", "wb")
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (_ for _ in ()).throw(OSError("disk gone")))
    with pytest.raises(OSError, match="disk gone"):
        atomic.sync_close(fh)
    assert fh.closed


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_finished_file_gets_the_umask_mode_not_mkstemps(tmp_path, umask):
    old = os.umask(umask)
    try:
        out = atomic.write_bytes_atomic(tmp_path / "f.json", b"{}")
    finally:
        os.umask(old)
    assert out.read_bytes() == b"{}"
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]      # no temporary left beside it


def test_a_finished_folder_replaces_the_one_there_whole(tmp_path):
    out = tmp_path / "ds"
    for version in ("a", "b"):
        tmp = tmp_path / f".ds.tmp-{version}"
        tmp.mkdir()
        (tmp / "version").write_text(version)
        if version == "a":
            (tmp / "only_in_a").write_text("")
        assert atomic.publish_dir(tmp, out) == out
        assert (out / "version").read_text() == version
    assert sorted(p.name for p in out.iterdir()) == ["version"]     # nothing of the old folder left
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]             # no temporary or moved-aside copy
