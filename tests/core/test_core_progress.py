"""Progress bars are drawn on a terminal only; in logs and CI the summary is what remains."""

from __future__ import annotations

import io
import json

import pytest

from tdcr import progress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_bar_is_silent_when_stderr_is_not_a_terminal(monkeypatch):
    monkeypatch.delenv("TDCR_PROGRESS", raising=False)
    err = io.StringIO()
    monkeypatch.setattr("sys.stderr", err)
    assert not progress.interactive()
    for _ in progress.bar(range(50), desc="work"):
        pass
    assert err.getvalue() == ""


def test_bar_draws_on_a_terminal_and_obeys_enabled_and_the_override(monkeypatch):
    monkeypatch.delenv("TDCR_PROGRESS", raising=False)
    tty = _Tty()
    monkeypatch.setattr("sys.stderr", tty)
    assert progress.interactive()
    for _ in progress.bar(range(3), desc="work", file=tty):
        pass
    assert "work" in tty.getvalue()
    assert progress.bar(range(3), enabled=False, file=tty).disable
    monkeypatch.setenv("TDCR_PROGRESS", "0")
    assert not progress.interactive()
    monkeypatch.setenv("TDCR_PROGRESS", "1")
    monkeypatch.setattr("sys.stderr", io.StringIO())
    assert progress.interactive()


@pytest.mark.parametrize("jobs", ["1"])
def test_export_in_a_log_prints_no_bar_lines(tmp_path, capsys, monkeypatch, jobs):
    """The export with progress on (the default) writes its summary but no bar when stderr is a pipe."""
    monkeypatch.delenv("TDCR_PROGRESS", raising=False)
    from tdcr.recording.synthetic import write_synthetic_session
    from training import export as E

    rec = write_synthetic_session(tmp_path / "a.mcap", size=(48, 36), cycles=2, cycle_s=1.0, load="free", seed=1)
    rc = E.main([str(rec), "--out", str(tmp_path / "ds"), "--image-size", "16x16", "--history", "3",
                 "--jobs", jobs, "--json"])
    assert rc == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["samples"] > 0
    assert "%|" not in cap.err and "frame/s" not in cap.err and "it/s" not in cap.err, cap.err
