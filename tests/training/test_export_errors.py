"""tdcr export refuses bad input with a message naming the file and field."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tdcr.recording.synthetic import T0_NS, write_synthetic_session
from training import dataset_format as F
from training import export as E

SIZE = (64, 48)


def _session(d: Path, name: str, **kw) -> Path:
    kw.setdefault("size", SIZE)
    kw.setdefault("cycles", 2)
    kw.setdefault("cycle_s", 0.6)
    return write_synthetic_session(d / f"{name}.mcap", **kw)


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("rec")
    return {
        "a": _session(d, "a", seed=1),
        "b": _session(d, "b", seed=2, t0_ns=T0_NS + 10**12, load="fe1"),
        "other_cal": _session(d, "other_cal", seed=3, t0_ns=T0_NS + 2 * 10**12, calibration_id="cal-2"),
        "other_rig": _session(d, "other_rig", seed=4, t0_ns=T0_NS + 3 * 10**12, rig_id="rig-2",
                              calibration_id=None),
        "unlabelled": _session(d, "unlabelled", seed=5, t0_ns=T0_NS + 4 * 10**12, labels=False),
    }


def _opts(**kw) -> E.ExportOptions:
    kw.setdefault("image_size", (16, 16))
    kw.setdefault("progress", False)
    kw.setdefault("jobs", 1)
    return E.ExportOptions(**kw)


def test_mixed_calibrations_refused_unless_allowed(rec, tmp_path):
    with pytest.raises(E.ExportError, match="different calibrations.*calibration_id.*--allow-mixed-calibrations"):
        E.export_dataset([rec["a"], rec["other_cal"]], tmp_path / "x", _opts())
    assert not (tmp_path / "x").exists()
    s = E.export_dataset([rec["a"], rec["other_cal"]], tmp_path / "x", _opts(allow_mixed_calibrations=True))
    m = F.read_manifest(tmp_path / "x")
    assert s["sessions"] == 2 and len(m["calibration_ids"]) == 2


def test_mixed_rigs_refused_unless_allowed(rec, tmp_path):
    opts = _opts(allow_mixed_calibrations=True)
    with pytest.raises(E.ExportError, match="different rigs.*rig_id.*--allow-mixed-rigs"):
        E.export_dataset([rec["a"], rec["other_rig"]], tmp_path / "x", opts)
    E.export_dataset([rec["a"], rec["other_rig"]], tmp_path / "x",
                     _opts(allow_mixed_calibrations=True, allow_mixed_rigs=True))
    assert F.read_manifest(tmp_path / "x")["rig_ids"] == ["rig-2", "sim-rig"]


def test_session_without_labels(rec, tmp_path):
    with pytest.raises(E.ExportError, match=r"unlabelled\.mcap: no labels sidecar .*unlabelled\.labels\.mcap"):
        E.export_dataset([rec["a"], rec["unlabelled"]], tmp_path / "x", _opts())
    s = E.export_dataset([rec["a"], rec["unlabelled"]], tmp_path / "x", _opts(skip_unlabelled=True))
    assert s["sessions"] == 1 and s["skipped_unlabelled"] == [str(rec["unlabelled"])]
    with pytest.raises(E.ExportError, match="none of the 1 sessions"):
        E.export_dataset([rec["unlabelled"]], tmp_path / "y", _opts(skip_unlabelled=True))


def test_history_longer_than_the_session(rec, tmp_path):
    with pytest.raises(E.ExportError, match=r"a\.mcap: a history of 500 samples .* longer than the session"):
        E.export_dataset([rec["a"]], tmp_path / "x", _opts(history=500))
    with pytest.raises(E.ExportError, match="longer than the session"):
        E.export_dataset([rec["a"]], tmp_path / "x", _opts(history=100, spacing="0.05"))
    assert not (tmp_path / "x").exists()


def test_labels_of_another_recording(rec, tmp_path):
    d = tmp_path / "swap"
    d.mkdir()
    shutil.copy(rec["a"], d / "a.mcap")
    shutil.copy(rec["b"].with_name("b.labels.mcap"), d / "a.labels.mcap")
    with pytest.raises(E.ExportError, match=r"a\.labels\.mcap: metadata 'labels' field 'source_sha256'.*another"):
        E.export_dataset([d / "a.mcap"], tmp_path / "x", _opts())
    # a sidecar that does not say where it came from is caught by its frame times
    other = _session(tmp_path, "c", seed=6, t0_ns=T0_NS + 7 * 10**12, labels_provenance=False)
    shutil.copy(other.with_name("c.labels.mcap"), d / "a.labels.mcap")
    with pytest.raises(E.ExportError, match=r"a\.labels\.mcap: no label matches a frame time"):
        E.export_dataset([d / "a.mcap"], tmp_path / "x", _opts())


def test_not_a_recording_and_missing_file(rec, tmp_path):
    bad = tmp_path / "junk.mcap"
    bad.write_bytes(b"this is not an mcap file")
    shutil.copy(rec["a"].with_name("a.labels.mcap"), tmp_path / "junk.labels.mcap")
    with pytest.raises(E.ExportError, match=r"junk\.mcap: not an MCAP file"):
        E.export_dataset([bad], tmp_path / "x", _opts())
    with pytest.raises(E.ExportError, match=r"junk\.mcap: not an MCAP file"):     # from a worker process
        E.export_dataset([rec["a"], bad], tmp_path / "x", _opts(jobs=2))
    assert not (tmp_path / "x").exists()
    with pytest.raises(E.ExportError, match="no such recording"):
        E.export_dataset([tmp_path / "nope.mcap"], tmp_path / "x", _opts())


def test_bad_options(rec, tmp_path):
    with pytest.raises(E.ExportError, match="labels have markers 1..5"):
        E.export_dataset([rec["a"]], tmp_path / "x", _opts(markers=(4, 6)))
    with pytest.raises(E.ExportError, match="unknown label flag 'SMUDGED'"):
        E.export_dataset([rec["a"]], tmp_path / "x", _opts(qc=E.QCPolicy(exclude_label_flags=("SMUDGED",))))
    with pytest.raises(E.ExportError, match="spacing"):
        E.export_dataset([rec["a"]], tmp_path / "x", _opts(spacing="weekly"))
    with pytest.raises(E.ExportError, match="held-out load 'fe3'"):
        E.export_dataset([rec["a"], rec["b"]], tmp_path / "x",
                         _opts(split=E.SplitPolicy(kind="leave-one-load-out", test_load="fe3")))
    with pytest.raises(E.ExportError, match="same recording was given twice"):
        shutil.copy(rec["a"], tmp_path / "a2.mcap")
        shutil.copy(rec["a"].with_name("a.labels.mcap"), tmp_path / "a2.labels.mcap")
        E.export_dataset([rec["a"], tmp_path / "a2.mcap"], tmp_path / "x", _opts())


def test_cli_exits_nonzero_with_the_message(rec, tmp_path, capsys):
    rc = E.main([str(rec["a"]), str(rec["other_cal"]), "--out", str(tmp_path / "x"), "--no-progress"])
    assert rc == 1
    assert "allow-mixed-calibrations" in capsys.readouterr().err
    assert E.main(["--check", str(tmp_path / "missing")]) == 1
    assert "manifest" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        E.main([str(rec["a"])])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        E.main(["--help"])
    assert exc.value.code == 0


def test_truncated_recording_exports_what_it_holds(rec, tmp_path):
    """A recording cut short by a crash: the complete chunks are exported, the manifest says so."""
    data = rec["a"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    shutil.copy(rec["a"].with_name("a.labels.mcap"), tmp_path / "cut.labels.mcap")
    full = E.export_dataset([rec["a"]], tmp_path / "full", _opts(split=E.SplitPolicy(kind="random")))
    with pytest.raises(E.ExportError, match="source_bytes|source_sha256"):   # the sidecar names the full file
        E.export_dataset([cut], tmp_path / "x", _opts(split=E.SplitPolicy(kind="random")))
    other = _session(tmp_path, "n", seed=1, labels_provenance=False)        # same content as "a"
    data = other.read_bytes()
    other.write_bytes(data[: int(len(data) * 0.6)])
    part = E.export_dataset([other], tmp_path / "part", _opts(split=E.SplitPolicy(kind="random")))
    assert 0 < part["samples"] < full["samples"]
    assert F.read_manifest(tmp_path / "part")["sources"][0]["truncated"] is True
