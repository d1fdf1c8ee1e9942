"""SIGKILL during a recording, then `tdcr recover`: everything up to about the last second."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from capture.daemon import SessionConfig, record
from capture.recover import RecoverError, main as recover_main, recover
from tdcr import messages as M
from tdcr.clock import ScaledClock
from tdcr.recording import read_info, scan

RERUN = Path(sys.executable).parent / "rerun"

CHILD = textwrap.dedent("""
    from fixtures.capture_standins import stub_rig
    from capture.daemon import SessionConfig, record
    from tdcr.clock import HostClock
    cfg = SessionConfig(program="programs/smoke.yaml", out_dir={out!r}, duration_s=30.0,
                        min_free_mb=1.0, status=False, flush_interval_s=0.5)
    record(cfg, stub_rig(HostClock()))
""")


@pytest.mark.timing
def test_kill_9_then_recover_keeps_all_but_the_last_second(tmp_path, child_env):
    out = tmp_path / "rec"
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(out=str(out))],
                             cwd=Path(__file__).parents[2], env=child_env)
    try:
        deadline = time.time() + 30
        while not list(out.glob("*.mcap.part")) and time.time() < deadline:
            time.sleep(0.1)
        parts = list(out.glob("*.mcap.part"))
        assert parts, "the child never started recording"
        time.sleep(3.0)
        kill_ns = time.time_ns()
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    part = parts[0]
    before = part.read_bytes()
    res = recover(part)
    assert part.read_bytes() == before                  # the original is never touched
    assert not res.complete and res.messages > 0
    assert Path(res.path).name.endswith(".recovered.mcap")
    rec, msgs = scan(res.path)
    assert not rec.truncated
    assert rec.metadata["session"]["program"] == "smoke" and "smoke.yaml" in rec.attachments
    assert rec.metadata["recovery"]["complete"] == "false"
    frames = [m.log_time for m in msgs if m.topic == M.TOPIC_COLOR]
    lost_s = (kill_ns - frames[-1]) / 1e9
    assert 0 < lost_s < 2.0, lost_s            # flush every 0.5 s + pipeline latency (+ a loaded host)
    span = (frames[-1] - frames[0]) / 1e9
    assert len(frames) >= span * 30 - 1        # nothing missing before the cut
    assert rec.counts[M.TOPIC_FRAME_SYNC] >= len(frames) - 1
    chk = subprocess.run([str(RERUN), "mcap", "check", res.path], capture_output=True, text=True, timeout=60)
    assert chk.returncode == 0, chk.stdout


@pytest.fixture(scope="module")
def complete(tmp_path_factory):
    from fixtures.capture_standins import stub_rig
    tmp = tmp_path_factory.mktemp("full")
    cfg = SessionConfig(program="programs/smoke.yaml", out_dir=str(tmp), duration_s=2.0, fast=True,
                        min_free_mb=1.0, status=False, flush_interval_s=0.2)
    return Path(record(cfg, stub_rig(ScaledClock(4.0))).path)


def test_truncated_anywhere_recovers_a_valid_prefix(complete, tmp_path):
    data = complete.read_bytes()
    full = read_info(complete)
    prev = -1
    for frac in (0.05, 0.3, 0.55, 0.8, 0.97):
        cut = tmp_path / f"cut{int(frac * 100)}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        res = recover(cut)
        info = read_info(res.path)
        assert not info.truncated
        n = sum(info.counts.values())
        assert res.messages == n and prev <= n <= sum(full.counts.values())
        prev = n
    assert prev > 0


def test_recover_complete_file_and_errors(complete, tmp_path, capsys):
    res = recover(complete, tmp_path / "copy.mcap")
    assert res.complete and res.messages == sum(read_info(complete).counts.values())
    with pytest.raises(RecoverError, match="exists already"):
        recover(complete, tmp_path / "copy.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    with pytest.raises(RecoverError, match="bad magic at byte 0"):
        recover(junk)
    assert recover_main([str(junk)]) == 1
    assert "junk.mcap" in capsys.readouterr().err
    assert recover_main([str(complete), "-o", str(tmp_path / "c2.mcap")]) == 0
