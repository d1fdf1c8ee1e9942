"""tdcr export's per-session tendon streams: contents, the sample lookup, and --check."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tdcr.recording.synthetic import write_synthetic_session, T0_NS
from training import dataset_format as F
from training import export as E
from training import export_stream as S


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("rec")
    a = write_synthetic_session(d / "a.mcap", size=(64, 48), cycles=2, cycle_s=0.8, load="free", seed=1,
                                drop_frames=(20,))
    b = write_synthetic_session(d / "b.mcap", size=(64, 48), cycles=2, cycle_s=0.8, load="fe1", seed=2,
                                t0_ns=T0_NS + 10**12)
    out = tmp_path_factory.mktemp("ds") / "streams"
    E.export_dataset([a, b], out, E.ExportOptions(image_size=(16, 16), progress=False, jobs=1, history=4,
                                                   encoder_stream=True,
                                                   split=E.SplitPolicy(kind="random", seed=0)))
    return out


def test_stream_holds_every_frame_and_the_samples_states(dataset):
    manifest = F.read_manifest(dataset)
    assert manifest["streams"]["encoder"] is True
    assert F.check_dataset(dataset) == []
    for i, src in enumerate(manifest["sources"]):
        st = S.load_stream(dataset, manifest, i, encoder=True)
        assert len(st["frame_time_ns"]) == src["frames"]          # every frame, samples or not
        assert np.all(np.diff(st["frame_time_ns"]) > 0)
        assert len(st["encoder_time_ns"]) > 10 * len(st["frame_time_ns"])   # 500 Hz vs 30 fps
        assert src["robot"]["length"] > 0 and len(src["robot"]["marker_s"]) == 5
        for split in manifest["splits"]:
            arr = F.open_split(dataset, split, manifest)
            sel = np.flatnonzero(np.asarray(arr["session"]) == i)
            rows = S.sample_rows(st["frame_time_ns"], np.asarray(arr["frame_time_ns"])[sel], "x")
            np.testing.assert_array_equal(st["frame_q"][rows], arr["tendon_history"][sel, -1])
            np.testing.assert_array_equal(st["frame_number"][rows], arr["frame_number"][sel])


def test_check_finds_a_changed_stream(dataset, tmp_path):
    import shutil
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    path = S.stream_path(bad, 0, "frame_q")
    q = np.load(path)
    q[:, 0] += 1e-3                       # every frame, so samples' states differ too
    np.save(path, q)
    problems = F.check_dataset(bad)
    assert any(str(path) in p and "sha256" in p for p in problems)
    assert any(str(path) in p and "tendon_history" in p for p in problems)
    S.stream_path(bad, 1, "frame_time_ns").unlink()
    assert any("frame_time_ns.npy: missing" in p for p in F.check_dataset(bad))
    assert E.main(["--check", str(bad)]) == 1


def test_a_dataset_without_streams_is_named(dataset, tmp_path):
    manifest = dict(F.read_manifest(dataset))
    manifest.pop("streams")
    with pytest.raises(F.DatasetError, match="no field 'streams'"):
        S.load_stream(dataset, manifest, 0)


def test_the_cli_flag_asks_for_the_encoder_stream():
    args = E.build_parser().parse_args(["x.mcap", "--out", "d", "--encoder-stream"])
    assert E.options_from_args(args).encoder_stream is True
    args = E.build_parser().parse_args(["x.mcap", "--out", "d"])
    assert E.options_from_args(args).encoder_stream is False
