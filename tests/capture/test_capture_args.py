"""`tdcr capture`'s arguments and paths: refused before anything opens, naming the option; the
session stays inside --out; a refused or failed run leaves nothing behind; a late signal and a
full disk end in one clear line."""

import errno
import logging
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

import capture.daemon as daemon
from capture import writer as W
from capture.cli import main
from capture.program import ProgramError, parse_program
from capture.session.config import CaptureError, SessionConfig
from capture.session.metadata import session_name
from tdcr.clock import ScaledClock

from fixtures.capture_standins import MotorWorld, stub_rig

ROOT = Path(__file__).parents[2]
SMOKE = str(ROOT / "programs/smoke.yaml")


@pytest.fixture
def no_rig(monkeypatch):
    """Any rig built fails the test: these values must be refused before."""
    def boom(*a, **k):
        raise AssertionError("a rig was built")
    monkeypatch.setattr("capture.rig.make_rig", boom)


@pytest.mark.parametrize("argv, option", [
    (["--device-timeout", "0"], "--device-timeout"),
    (["--device-timeout", "-1"], "--device-timeout"),
    (["--seed", "-1"], "--seed"),
    (["--duration", "inf"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--session-name", "../escaped"], "--session-name"),
    (["--session-name", ".."], "--session-name"),
])
def test_bad_values_are_refused_before_anything_opens(tmp_path, capsys, no_rig, argv, option):
    out = tmp_path / "rec"
    assert main([*argv, "--program", SMOKE, "--out", str(out), "--no-status"]) == 2
    err = capsys.readouterr().err
    assert option in err and err.count("\n") == 1
    assert not out.exists() and not (tmp_path / "escaped.mcap").exists()


@pytest.mark.parametrize("factor", ["-3", "0.001", "0", "inf", "x"])
def test_a_bad_fast_factor_is_an_argument_error(capsys, no_rig, factor):
    with pytest.raises(SystemExit) as ei:
        main(["--fast", factor, "--no-status"])
    assert ei.value.code == 2 and "--fast" in capsys.readouterr().err


def test_out_that_is_a_file_says_so(tmp_path, capsys, no_rig):
    f = tmp_path / "notafolder"
    f.write_text("x")
    assert main(["--program", SMOKE, "--out", str(f), "--no-status"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert main(["--program", SMOKE, "--out", str(f / "sub"), "--no-status"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert f.read_text() == "x"


def test_the_default_session_name_is_one_path_component():
    prog = parse_program("name: p\nsteps:\n  - {bend_deg: 10, speed_deg_s: 10}\n")
    name = session_name(SessionConfig(load="../../etc/x y"), prog, 0)
    assert "/" not in name and ".." not in name and name.endswith("_etc_x_y_p")
    out = Path("/data/rec")
    assert (out / f"{name}.mcap").parent == out


def test_a_number_yaml_reads_as_text_says_so():
    with pytest.raises(ProgramError, match=r"steps\[0\]: 'dwell_s' must be a finite number, got '1e9' "
                                           r"\(YAML reads 1e9 as text.*1.0e\+09"):
        parse_program("name: p\nsteps:\n  - {bend_deg: 10, speed_deg_s: 10, dwell_s: 1e9}\n", "p.yaml")
    with pytest.raises(ProgramError, match="YAML reads 2e-3 as text"):
        parse_program("name: p\nsteps:\n  - {tendons: [2e-3, 0, -0.002, 0], speed_m_s: 0.001}\n", "p.yaml")


def test_a_number_yaml_reads_as_text_in_a_rig_file_says_so(tmp_path):
    from capture.rig import RigError, load_rig_yaml
    rig = tmp_path / "rig.yaml"
    rig.write_text("rig_id: r\ncamera: {serial: '1', depth_unit_m: 1e-4}\n")
    with pytest.raises(RigError, match=r"rig.yaml: camera: depth_unit_m must be a number, got the text '1e-4' "
                                       r"\(YAML reads 1e-4 as text.*1.0e-04"):
        load_rig_yaml(rig, SessionConfig())


def test_a_refused_session_leaves_no_folder_and_no_pty_folder(tmp_path, monkeypatch):
    """Refused after the simulated rig (its fake controller's pty folder) was built."""
    from capture.sim_rig import make_fake_rig
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    out = tmp_path / "rec"
    cfg = SessionConfig(program=SMOKE, out_dir=str(out), min_free_mb=1e15, status=False, settle_s=0.0)
    clock = ScaledClock(4.0)
    rig = make_fake_rig(cfg, clock, world=MotorWorld(clock))
    assert list(tmp.iterdir())                                   # the pty folder exists
    with pytest.raises(CaptureError, match="MB free"):
        daemon.record(cfg, rig)
    assert not out.exists() and not list(tmp.iterdir())
    # the rig's own construction failing after its fake controller exists
    bad = SessionConfig(program=SMOKE, out_dir=str(out), calibration=str(tmp_path / "missing.json"))
    with pytest.raises(Exception, match="missing.json"):
        make_fake_rig(bad, clock, world=MotorWorld(clock))
    assert not list(tmp.iterdir())


def test_a_sigterm_after_the_session_finished_keeps_its_exit_status(tmp_path):
    """The window between the end of record() and the process's exit: the file is complete."""
    script = textwrap.dedent("""
        import os, signal, sys
        import capture.cli as cli
        from types import SimpleNamespace

        def finished_then_signalled(cfg, handle_signals):
            os.kill(os.getpid(), signal.SIGTERM)          # the session is over, the file complete
            return SimpleNamespace(path="x.mcap", stop_reason="duration reached", line=lambda: "x.mcap: done")
        cli.record = finished_then_signalled
        sys.exit(cli.main(["--program", "programs/smoke.yaml", "--out", sys.argv[1], "--no-status"]))
    """)
    p = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "x.mcap"


def test_a_full_disk_during_capture_is_one_clear_line(tmp_path, monkeypatch, caplog, capsys):
    real_write = W.RecordingWriter.write
    calls = {"n": 0}

    def failing_write(self, topic, msg, t_ns):
        calls["n"] += 1
        if calls["n"] > 300:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(self, topic, msg, t_ns)
    monkeypatch.setattr(W.RecordingWriter, "write", failing_write)
    monkeypatch.setattr("capture.rig.make_rig", lambda cfg, clock=None: stub_rig(ScaledClock(4.0)))
    caplog.set_level(logging.INFO)
    code = main(["--program", SMOKE, "--out", str(tmp_path), "--no-status", "--fast", "--min-free-mb", "1",
                 "--duration", "30"])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "No space left on device" in err[-1] and err[-1].startswith("tdcr capture: ")
    tracebacks = [r for r in caplog.records if r.levelno >= logging.INFO and r.exc_info]
    assert not tracebacks, [r.getMessage() for r in tracebacks]
    assert any("writer thread failed: [Errno 28] No space left on device" in r.getMessage()
               for r in caplog.records)
