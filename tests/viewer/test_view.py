import re
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from fixtures.viewer_session import write_session

from viewer.cli import main, save_rrd

RERUN = str(Path(sys.executable).with_name("rerun"))


def _rows_per_entity(rrd: Path) -> Counter:
    out = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, check=True).stdout
    rows: Counter = Counter()
    for m in re.finditer(r"with (\d+) rows .*? - (/\S+) - data columns: \[([^\]]*)\]", out):
        rows[(m.group(2), m.group(3).split(":")[0])] += int(m.group(1))
    return rows


def test_saved_rrd_verifies_and_has_the_session(tmp_path):
    session = write_session(tmp_path / "s.mcap", frames=6)
    rrd = tmp_path / "s.rrd"
    assert main([str(session), "--save", str(rrd)]) == 0
    subprocess.run([RERUN, "rrd", "verify", str(rrd)], check=True, capture_output=True)
    rows = _rows_per_entity(rrd)
    assert rows[("/camera/color", "EncodedImage")] == 6
    assert rows[("/camera/depth", "DepthImage")] == 6
    assert rows[("/camera/color/labels", "Points2D")] == 6
    assert rows[("/world/labels/markers", "Points3D")] == 6
    assert rows[("/world/truth/backbone", "LineStrips3D")] == 6
    assert rows[("/plots/tendons/q1", "Scalars")] == 6 * 17
    assert rows[("/plots/label_error/m5", "Scalars")] == 6
    assert rows[("/world/camera", "Pinhole")] == 1
    assert rows[("/world/camera", "Transform3D")] == 1
    assert rows[("/events", "TextLog")] >= 1
    # the sync quality a user should read, and the camera clock residual under its own name
    assert rows[("/plots/sync/encoder_bracket_ms", "Scalars")] == 6
    assert rows[("/plots/sync/q_error_vs_truth_um", "Scalars")] == 6
    assert rows[("/plots/clock/arrival_residual_us", "Scalars")] == 6
    assert ("/plots/sync/residual_us", "Scalars") not in rows


def test_label_error_is_measured_against_truth(tmp_path):
    import numpy as np
    import rerun as rr

    from viewer.convert import log_session

    session = write_session(tmp_path / "s.mcap", frames=3)
    rec = rr.RecordingStream("t", make_default=True, make_thread_default=True)
    rec.memory_recording()
    stats = log_session(session)
    assert stats.frames == 3 and stats.labelled_frames == 3
    # the fixture's labels are offset by 0.1 mm on each axis from the truth
    assert len(stats.label_error_mm) == 3 * 5
    assert np.allclose(stats.label_error_mm, np.sqrt(3) * 0.1, atol=1e-6)


def test_session_without_labels_and_truncated_file_still_view(tmp_path, caplog):
    session = write_session(tmp_path / "s.mcap", frames=40, labels=False)
    stats = save_rrd([session], tmp_path / "a.rrd")
    assert any("no labels sidecar" in n for n in stats[0].notices)
    data = session.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    stats = save_rrd([cut], tmp_path / "b.rrd")
    assert any("truncated" in n for n in stats[0].notices)
    assert 0 < stats[0].frames < 40
    subprocess.run([RERUN, "rrd", "verify", str(tmp_path / "b.rrd")], check=True, capture_output=True)


def test_several_sessions_and_errors(tmp_path, capsys):
    a = write_session(tmp_path / "a.mcap", frames=2)
    b = write_session(tmp_path / "b.mcap", frames=3)
    rrd = tmp_path / "ab.rrd"
    assert main([str(a), str(b), "--save", str(rrd)]) == 0
    rows = _rows_per_entity(rrd)
    assert rows[("/a/camera/color", "EncodedImage")] == 2
    assert rows[("/b/camera/color", "EncodedImage")] == 3
    assert main([str(tmp_path / "missing.mcap"), "--save", str(rrd)]) == 2
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"not an mcap at all")
    assert main([str(bogus), "--save", str(tmp_path / "x.rrd")]) == 1
    assert "not an MCAP file" in capsys.readouterr().err


def test_time_window_keeps_only_those_frames(tmp_path):
    from viewer.convert import log_session
    import rerun as rr

    session = write_session(tmp_path / "s.mcap", frames=30)
    rec = rr.RecordingStream("t", make_default=True, make_thread_default=True)
    rec.memory_recording()
    # frames every 33.3 ms: 0.19 s .. 0.5 s after the first frame holds frames 6..15
    stats = log_session(session, start_s=0.19, end_s=0.5)
    assert stats.frames == 10 and stats.labelled_frames == 10


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_web_viewer_serves_on_localhost(tmp_path):
    import time
    import urllib.request

    session = write_session(tmp_path / "s.mcap", frames=3)
    web, grpc = _free_port(), _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "tdcr_cli", "view", str(session), "--web", "--web-port", str(web),
                             "--grpc-port", str(grpc)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        assert f"http://localhost:{web}/" in line
        deadline = time.monotonic() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://localhost:{web}/", timeout=5) as r:
                    assert r.status == 200
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_tendon_curves_are_on_the_frame_timeline_too(tmp_path):
    session = write_session(tmp_path / "s.mcap", frames=6)
    rrd = tmp_path / "s.rrd"
    assert main([str(session), "--save", str(rrd)]) == 0
    out = subprocess.run([RERUN, "rrd", "print", "-vv", str(rrd)], capture_output=True, text=True, check=True).stdout
    blocks = out.split("Chunk(")
    q1 = [b for b in blocks if " - /plots/tendons/q1 - " in b and "Scalars:scalars" in b]
    assert q1, "no tendon curve chunk"
    assert all("index_name: frame" in b and "index_name: host_time" in b for b in q1)


def test_sync_error_is_the_interpolated_q_against_the_true_encoder_q(monkeypatch):
    """Whichever of /rig/frame_sync and /sim/truth comes first, the frame's error is logged once, in um."""
    import numpy as np

    from viewer import convert

    logged = []
    monkeypatch.setattr(convert.rr, "Scalars", lambda v: v)
    monkeypatch.setattr(convert.rr, "log", lambda path, value, **kw: logged.append((path, value)))
    conv = convert._Converter.__new__(convert._Converter)
    conv.prefix, conv.q_sync, conv.q_true = "", {}, {}
    conv._sync_error(7, sync=np.array([1e-3, 2e-3, 0, 0]))
    assert logged == []
    conv._sync_error(7, true=np.array([1e-3 + 3e-6, 2e-3, 0, 0]))
    conv._sync_error(8, true=np.zeros(4))
    conv._sync_error(8, sync=np.array([0, -5e-6, 0, 0]))
    assert [p for p, _ in logged] == ["plots/sync/q_error_vs_truth_um"] * 2
    assert np.allclose([v for _, v in logged], [3.0, 5.0])
    assert not conv.q_sync and not conv.q_true


def test_damaged_recording_is_shown_with_a_notice(tmp_path, caplog):
    """The viewer reads through the one reader: a damaged chunk costs its own frames, the rest
    is shown and the lost range is named."""
    from tdcr.recording.scan import read_summary

    session = write_session(tmp_path / "s.mcap", frames=12)
    with open(session, "rb") as fh:
        chunks = read_summary(fh, session.stat().st_size).chunks
    c = chunks[len(chunks) // 2]
    data = bytearray(session.read_bytes())
    data[c.chunk_start_offset + c.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rrd = tmp_path / "bad.rrd"
    assert main([str(bad), "--save", str(rrd)]) == 0
    assert f"{c.message_start_time}..{c.message_end_time} ns" in caplog.text
    rows = _rows_per_entity(rrd)
    assert 0 < rows[("/camera/color", "EncodedImage")] < 12
