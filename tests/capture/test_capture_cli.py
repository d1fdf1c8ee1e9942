import subprocess
import sys
from pathlib import Path

from capture.cli import build_parser, config_from_args, main


def test_help_and_defaults():
    cfg = config_from_args(build_parser().parse_args([]))
    assert (cfg.rig, cfg.program, cfg.load, cfg.out_dir, cfg.fast) == ("fake", "programs/cycles.yaml", "free",
                                                                       "recordings", False)
    cfg = config_from_args(build_parser().parse_args(["--fast", "--color-format", "raw", "--load", "fe2"]))
    assert cfg.fast and cfg.fast_factor == 0.0 and cfg.color_format == "raw" and cfg.load == "fe2"
    assert config_from_args(build_parser().parse_args(["--fast", "3"])).fast_factor == 3.0
    cfg = config_from_args(build_parser().parse_args(["--compression", "lz4", "--zstd-level", "5"]))
    assert (cfg.compression, cfg.zstd_level) == ("lz4", 5)
    assert config_from_args(build_parser().parse_args([])).zstd_level == 1
    out = subprocess.run([sys.executable, "-m", "tdcr_cli", "capture", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--program" in out.stdout and "--fast" in out.stdout


def test_bad_inputs_exit_nonzero_with_a_message(tmp_path, capsys):
    bad = tmp_path / "p.yaml"
    bad.write_text("name: p\nsteps:\n  - {bend_deg: 70, speed_deg_s: 10}\n")
    assert main(["--program", str(bad), "--out", str(tmp_path), "--no-status"]) == 1
    err = capsys.readouterr().err
    assert "p.yaml" in err and "bend_deg 70" in err
    rig = tmp_path / "rig.yaml"
    rig.write_text("rig_id: r\ncamera: {serial: '1', fsp: 30}\n")
    assert main(["--rig", str(rig), "--out", str(tmp_path), "--no-status"]) == 1
    assert "camera: unknown field(s) ['fsp']" in capsys.readouterr().err
    assert main(["--rig", str(rig), "--fast", "--out", str(tmp_path)]) == 1
    assert "--fast" in capsys.readouterr().err
    assert main(["--duration", "-1"]) == 2
    assert main(["--fast", "--zstd-level", "0", "--out", str(tmp_path), "--no-status"]) == 1
    assert "zstd level" in capsys.readouterr().err
    assert not list(Path(tmp_path).glob("*.mcap*"))


def test_sigterm_ends_a_simulated_session_cleanly(tmp_path):
    """`tdcr capture --rig fake` end to end (SimWorld rendering live), stopped by SIGTERM."""
    import signal
    import time

    from tdcr.recording import read_info
    proc = subprocess.Popen([sys.executable, "-m", "tdcr_cli", "capture", "--rig", "fake", "--load", "fe2",
                             "--program", "programs/cycles.yaml", "--out", str(tmp_path), "--no-status",
                             "--min-free-mb", "10", "--operator", "ci"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).parents[2])
    try:
        # until a few frames are on disk: on a cold numba cache, with another test process
        # compiling the same kernels beside it, building the rig took over 90 s here
        deadline = time.time() + 200
        while time.time() < deadline and proc.poll() is None:
            parts = list(tmp_path.glob("*.mcap.part"))
            if parts and parts[0].stat().st_size > 4_000_000:
                break
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, (proc.returncode, err[-4000:])
    path = Path(out.strip().splitlines()[-1])
    assert path.suffix == ".mcap" and path.exists() and not list(tmp_path.glob("*.part"))
    info = read_info(path)
    assert not info.truncated
    assert info.metadata["session_end"]["stop_reason"] == "signal SIGTERM"
    assert info.session["load"] == "fe2" and info.session["calibration_source"] == "simulator truth"
    assert info.counts["/camera/color"] > 10 and info.counts["/sim/truth"] == info.counts["/camera/color"]
    assert {"calibration.json", "cycles.yaml", "robot.json"} <= set(info.attachments)
