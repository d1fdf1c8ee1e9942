"""End to end: synthetic recordings -> `tdcr label` -> sidecar contents, errors, truncation."""

import json
import os

import numpy as np
import pytest
from mcap.reader import make_reader

from labeling import cli
from labeling.errors import LabelError
from labeling.pipeline import label_session, label_sessions
from labeling.qc import MISSING
from tdcr import messages as M
from tdcr.recording.writer import SidecarWriter

from fixtures.label_recording import write_recording


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    return write_recording(d / "s1.mcap", n=8, hide={5: (2,)})


def _read_sidecar(path):
    out = {"3d": [], "qc": [], "2d": 0, "meta": {}}
    with open(path, "rb") as fh:
        r = make_reader(fh)
        for m in r.iter_metadata():
            out["meta"][m.name] = dict(m.metadata)
        for _, ch, msg in r.iter_messages():
            if ch.topic == M.TOPIC_LABELS_3D:
                x = M.Markers3D(); x.ParseFromString(msg.data); out["3d"].append(x)
            elif ch.topic == M.TOPIC_LABELS_QC:
                x = M.LabelQC(); x.ParseFromString(msg.data); out["qc"].append(x)
            elif ch.topic == M.TOPIC_LABELS_2D:
                out["2d"] += 1
    return out


def test_label_session_writes_sidecar_and_is_accurate(session):
    raw_before = session.read_bytes()
    res = label_session(session)
    assert session.read_bytes() == raw_before                  # the raw file is untouched
    side = session.with_name("s1.labels.mcap")
    assert res.output == str(side) and side.exists()
    assert res.frames == 8 and res.error is None
    a = res.accuracy.summary()
    assert a["marker_error_rms_mm"] < 0.35 and a["marker_error_max_mm"] < 1.0
    assert a["identity_swaps"] == 0
    assert a["naive_error_rms_mm"] > 2.0
    sc = _read_sidecar(side)
    assert len(sc["3d"]) == 8 and len(sc["qc"]) == 8 and sc["2d"] == 8
    # frame 5 had marker 2 hidden: flagged MISSING, kept, others still valid
    m5 = sc["3d"][5]
    assert m5.flags[2] & MISSING and not m5.valid[2] and np.isnan(m5.points_base[6])
    assert sum(m5.valid) == 4 and "MISSING" in list(sc["qc"][5].reasons)
    assert res.by_reason["MISSING"] == 1
    meta = sc["meta"]["labels"]
    assert meta["version"] and "detect" in json.loads(meta["params"])
    # no leftover temporary files beside the output
    assert not [p for p in os.listdir(session.parent) if p.endswith(".tmp")]


def test_missing_calibration_is_a_clear_error(tmp_path):
    p = write_recording(tmp_path / "nocal.mcap", n=2, calibration=False)
    with pytest.raises(LabelError, match="no calibration"):
        label_session(p)
    assert cli.main([str(p), "--no-progress"]) == 1
    assert not (tmp_path / "nocal.labels.mcap").exists()


def test_not_a_recording(tmp_path, session):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, not an mcap file at all")
    with pytest.raises(LabelError, match="not an MCAP file"):
        label_session(junk)
    # an MCAP file without camera topics: the labels sidecar itself
    label_session(session)
    with pytest.raises(LabelError, match="sidecar|not a rig recording"):
        label_session(session.with_name("s1.labels.mcap"))


def test_truncated_recording_labels_what_is_readable(tmp_path, session):
    data = session.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    res = label_session(cut)
    assert res.truncated and res.stopped_at is not None and 0 < res.stopped_at < len(data)
    assert 0 < res.frames < 8
    # the frames it did label agree with the complete file's labels
    full = _read_sidecar(session.with_name("s1.labels.mcap")) if session.with_name("s1.labels.mcap").exists() \
        else _read_sidecar(label_session(session).output)
    part = _read_sidecar(tmp_path / "cut.labels.mcap")
    assert part["meta"]["labels"]["truncated"] == "True"
    for a, b in zip(part["3d"], full["3d"]):
        assert a.timestamp == b.timestamp
        np.testing.assert_allclose(np.nan_to_num(a.points_base), np.nan_to_num(b.points_base))


def test_cli_parallel_two_sessions(tmp_path, capsys):
    a = write_recording(tmp_path / "a.mcap", n=3, seed=1)
    b = write_recording(tmp_path / "b.mcap", n=3, seed=2, color_format="raw")
    rc = cli.main([str(a), str(b), "-j", "2", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "a.mcap" in out and "b.mcap" in out and "accuracy vs /sim/truth" in out
    assert (tmp_path / "a.labels.mcap").exists() and (tmp_path / "b.labels.mcap").exists()
    summ = label_sessions([a], jobs=1, progress=False)
    assert summ.ok and summ.sessions[0].frames == 3


def test_cli_skips_the_sidecars_a_glob_matches(tmp_path, capsys):
    """`tdcr label recordings/*.mcap` after a first labelling: the sidecars are not sessions."""
    a = write_recording(tmp_path / "a.mcap", n=2, seed=1)
    assert cli.main([str(a), "--no-progress"]) == 0
    first = (tmp_path / "a.labels.mcap").read_bytes()
    capsys.readouterr()
    assert cli.main(sorted(str(p) for p in tmp_path.glob("*.mcap")) + ["--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "a.labels.mcap" not in out and not (tmp_path / "a.labels.labels.mcap").exists()
    assert (tmp_path / "a.labels.mcap").exists() and len(first) > 0
    assert cli.main([str(tmp_path / "a.labels.mcap"), "--no-progress"]) == 2


def test_calibration_override_and_wrong_schema(tmp_path):
    from fixtures.label_recording import calibration_for
    from labeling.synthetic import Scene

    p = write_recording(tmp_path / "nocal2.mcap", n=2, calibration=False)
    cal = tmp_path / "cal.json"
    cal.write_bytes(calibration_for(Scene()).to_json())
    res = label_session(p, calibration=cal)
    assert res.frames == 2 and res.accuracy.summary()["identity_swaps"] == 0
    # /camera/depth carrying the wrong schema is named in the error
    bad = tmp_path / "bad.mcap"
    w = SidecarWriter(bad)
    w.write_message(M.TOPIC_COLOR, M.LabelQC(timestamp=1), 1)
    w.write_message(M.TOPIC_DEPTH, M.LabelQC(timestamp=1), 1)
    w.close()
    with pytest.raises(LabelError, match="/camera/color has schema 'tdcr.LabelQC'"):
        label_session(bad, calibration=cal)


def test_summary_fps_measures_the_sessions_work_not_the_set_up(tmp_path):
    """A fresh process's first session (colour tables, kernel loading) reads about as fast in the
    table as its second, and the table says what its fps column measures."""
    import subprocess
    import sys

    p = write_recording(tmp_path / "s.mcap", n=12)
    code = ("import sys, json\n"
            "from labeling.pipeline import label_session\n"
            "r = [label_session(sys.argv[1], out=sys.argv[2]) for _ in range(2)]\n"
            "print(json.dumps([x.frames_per_s for x in r]))\n")
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(__import__("pathlib").Path(__file__).parents[2]),
                                           os.environ.get("PYTHONPATH", "")]))
    res = subprocess.run([sys.executable, "-c", code, str(p), str(tmp_path / "o.labels.mcap")],
                         capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    first, second = json.loads(res.stdout.splitlines()[-1])
    assert first > 0.4 * second, (first, second)
    from labeling.pipeline import format_summary
    table = format_summary(label_sessions([p], jobs=1, progress=False))
    assert "fps: frames a second of reading, decoding, labelling and writing" in table


def test_undecodable_colour_is_a_clear_error(tmp_path):
    """A frame whose JPEG does not decode is the labeller's error naming the file; nothing
    is written."""
    from tdcr.recording import writer as RW
    from tdcr.recording.reader import iter_records, Recording
    from tdcr.recording.scan import RawMessage

    good = write_recording(tmp_path / "good.mcap", n=6)
    bad = tmp_path / "bad.mcap"
    w = RW.RecordingWriter(bad)
    w.open()
    rec = Recording(good)
    topics = {}
    from mcap import records as R
    for _, r in iter_records(rec):
        if isinstance(r, R.Attachment):
            w.add_attachment(r.name, r.data, r.media_type, r.log_time)
        elif isinstance(r, R.Channel):
            topics[r.id] = r.topic
        elif type(r) is RawMessage:
            topic = topics[r.channel_id]
            from tdcr.recording.reader import CLASSES
            cls = {M.TOPIC_COLOR: "foxglove.CompressedImage", M.TOPIC_DEPTH: "foxglove.RawImage",
                   M.TOPIC_FRAME_SYNC: "tdcr.FrameSync", M.TOPIC_SIM_TRUTH: "tdcr.SimTruth"}[topic]
            msg = CLASSES[cls].FromString(bytes(r.data))
            if topic == M.TOPIC_COLOR and r.sequence == 3:
                msg.data = b"\xff\xd8 not a jpeg"
            w.write(topic, msg, r.log_time)
    w.close()
    with pytest.raises(LabelError, match="bad.mcap.*does not decode"):
        label_session(bad)
    assert not (tmp_path / "bad.labels.mcap").exists()
