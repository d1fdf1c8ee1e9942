"""tdcr export on synthetic labelled sessions: counts, leakage, targets, histories, determinism."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from tdcr.recording.synthetic import T0_NS, write_synthetic_session
from tdcr import messages as M
from training import dataset_format as F
from training import export as E
from training.splits import SplitPolicy

SIZE = (96, 72)
DROP = 40                      # a camera frame never written (session a)
BAD = {60: M.LABEL_FLAGS["DEPTH_INVALID"], 61: M.LABEL_FLAGS["JUMP"]}


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("rec")
    a = write_synthetic_session(d / "a.mcap", size=SIZE, cycles=3, cycle_s=1.0, load="free", seed=1,
                                drop_frames=(DROP,), bad_label_frames=BAD)
    b = write_synthetic_session(d / "b.mcap", size=SIZE, cycles=3, cycle_s=1.0, load="fe1", seed=2,
                                t0_ns=T0_NS + 10**12)
    return [a, b]


def _opts(**kw) -> E.ExportOptions:
    kw.setdefault("image_size", (32, 32))
    kw.setdefault("progress", False)
    kw.setdefault("jobs", 1)
    return E.ExportOptions(**kw)


@pytest.fixture(scope="module")
def dataset(sessions, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("ds") / "blocked"
    summary = E.export_dataset(sessions, out, _opts())
    return out, summary


def _read(path: Path, topic: str) -> list:
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [m for _, _, _, m in reader.iter_decoded_messages(topics=[topic])]


def _split(root: Path, name: str) -> dict[str, np.ndarray]:
    return {k: np.load(F.array_path(root, name, k)) for k in F.ARRAYS}


def test_counts_match_frames_and_exclusions(sessions, dataset):
    root, summary = dataset
    manifest = F.read_manifest(root)
    n_frames = [len(_read(p, M.TOPIC_FRAME_SYNC)) for p in sessions]
    T = manifest["dims"]["T"]
    ex = summary["excluded"]
    assert ex["history_short"] == 2 * (T - 1)          # the first T-1 frames of each session
    assert ex["history_gap"] == T - 1                  # windows crossing the dropped frame
    assert ex["label_invalid"] == len(BAD)
    assert sum(ex.values()) + summary["purged_at_block_borders"] + summary["samples"] == sum(n_frames)
    for name in manifest["splits"]:
        arr = _split(root, name)
        n = manifest["counts"][name]["total"]
        assert all(len(a) == n for a in arr.values())
        assert sum(manifest["counts"][name]["by_load"].values()) == n
        loads = [manifest["loads"][i] for i in arr["load"]]
        for load, c in manifest["counts"][name]["by_load"].items():
            assert loads.count(load) == c
    assert manifest["counts"]["test"]["total"] > 0 and manifest["counts"]["train"]["total"] > 0
    frac = manifest["counts"]["test"]["total"] / summary["samples"]
    assert 0.1 < frac < 0.45                            # one of 3 cycles (+ lead-in) per session


def test_blocked_split_has_no_window_overlap(dataset):
    root, _ = dataset
    manifest = F.read_manifest(root)
    assert manifest["split"]["kind"] == "blocked"
    tr, te = _split(root, "train"), _split(root, "test")
    for s in range(len(manifest["sources"])):
        a = tr["session"] == s
        b = te["session"] == s
        tr0, tr1 = tr["history_time_ns"][a, 0], tr["frame_time_ns"][a]
        for t0, t1 in zip(te["history_time_ns"][b, 0], te["frame_time_ns"][b]):
            assert not np.any((t0 <= tr1) & (tr0 <= t1))
        assert not set(tr1.tolist()) & set(te["frame_time_ns"][b].tolist())
        # whole cycles go to one side
        assert not set(tr["block"][a].tolist()) & set(te["block"][b].tolist())
    assert F.check_dataset(root) == []


def test_random_split_is_the_papers_and_reports_its_leakage(sessions, tmp_path):
    summary = E.export_dataset(sessions, tmp_path / "r", _opts(split=SplitPolicy(kind="random", seed=3)))
    manifest = F.read_manifest(tmp_path / "r")
    assert manifest["split"]["kind"] == "random" and manifest["split"]["seed"] == 3
    n = summary["samples"]
    assert manifest["counts"]["test"]["total"] == round(0.2 * n)
    assert summary["purged_at_block_borders"] == 0
    assert summary["overlapping_windows"] > 0           # neighbouring frames on both sides


def test_targets_equal_the_labels(sessions, dataset):
    root, _ = dataset
    manifest = F.read_manifest(root)
    labels = {}
    for i, src in enumerate(manifest["sources"]):
        side = Path(src["labels_path"])
        for m in _read(side, M.TOPIC_LABELS_3D):
            labels[(i, m.timestamp)] = np.asarray(m.points_base).reshape(-1, 3)
    checked = 0
    for name in manifest["splits"]:
        arr = _split(root, name)
        assert arr["targets"].dtype == np.float32
        for s, t, tgt in zip(arr["session"], arr["frame_time_ns"], arr["targets"]):
            np.testing.assert_array_equal(tgt, labels[(int(s), int(t))].astype(np.float32))
            checked += 1
    assert checked == sum(c["total"] for c in manifest["counts"].values())


def test_frame_history_equals_the_synchronised_states(dataset):
    root, _ = dataset
    manifest = F.read_manifest(root)
    T = manifest["dims"]["T"]
    for i, src in enumerate(manifest["sources"]):
        sync = sorted(_read(Path(src["path"]), M.TOPIC_FRAME_SYNC), key=lambda m: m.timestamp)
        times = [m.timestamp for m in sync]
        qs = np.array([m.q for m in sync])
        for name in manifest["splits"]:
            arr = _split(root, name)
            for k in np.flatnonzero(arr["session"] == i):
                j = times.index(int(arr["frame_time_ns"][k]))
                np.testing.assert_array_equal(arr["tendon_history"][k], qs[j - T + 1:j + 1].astype(np.float32))
                assert arr["history_time_ns"][k].tolist() == times[j - T + 1:j + 1]


def test_encoder_history_interpolates_the_tendon_states(sessions, tmp_path):
    out = tmp_path / "enc"
    E.export_dataset(sessions[1:], out, _opts(history=25, spacing="encoder"))
    manifest = F.read_manifest(out)
    states = sorted(_read(sessions[1], M.TOPIC_TENDON_STATE), key=lambda m: m.timestamp)
    et = np.array([m.timestamp for m in states], np.int64)
    eq = np.array([m.q for m in states])
    sync = {m.timestamp: np.asarray(m.q) for m in _read(sessions[1], M.TOPIC_FRAME_SYNC)}
    period = np.median(np.diff(et))
    arr = _split(out, "train")
    assert len(arr["frame_time_ns"]) > 20
    for k in range(0, len(arr["frame_time_ns"]), 7):
        ht = arr["history_time_ns"][k]
        assert ht[-1] == arr["frame_time_ns"][k]
        assert np.allclose(np.diff(ht), period, atol=1)
        assert ht[0] >= et[0]
        want = np.stack([np.interp((ht - et[0]).astype(float), (et - et[0]).astype(float), eq[:, c])
                         for c in range(4)], -1)
        np.testing.assert_allclose(arr["tendon_history"][k], want, rtol=0, atol=1e-9)
        # the last row is the frame's synchronised state written by the rig
        np.testing.assert_allclose(arr["tendon_history"][k][-1], sync[int(ht[-1])], rtol=0, atol=1e-9)
    assert manifest["options"]["spacing"] == "encoder"


def test_markers_option_selects_targets(sessions, dataset, tmp_path):
    root, _ = dataset
    out = tmp_path / "m345"
    E.export_dataset(sessions, out, _opts(markers=(3, 4, 5)))
    manifest = F.read_manifest(out)
    assert manifest["markers"] == [3, 4, 5] and manifest["dims"]["K"] == 3
    full, sub = _split(root, "train"), _split(out, "train")
    np.testing.assert_array_equal(sub["targets"], full["targets"][:, 2:5])


def test_export_is_deterministic_and_independent_of_argument_order(sessions, dataset, tmp_path):
    """Reversed arguments, and two worker processes instead of one, give the same bytes."""
    root, _ = dataset
    out = tmp_path / "again"
    E.export_dataset(list(reversed(sessions)), out, _opts(jobs=2))
    for name in F.read_manifest(root)["splits"]:
        for k in F.ARRAYS:
            assert F.array_path(root, name, k).read_bytes() == F.array_path(out, name, k).read_bytes(), (name, k)
    a, b = json.loads((root / F.MANIFEST).read_text()), json.loads((out / F.MANIFEST).read_text())
    assert a == b


def test_manifest_traces_sources_and_statistics(sessions, dataset):
    root, _ = dataset
    m = F.read_manifest(root)
    assert [s["name"] for s in m["sources"]] == ["a.mcap", "b.mcap"]
    assert m["sources"][0]["sha256"] == F.sha256_file(sessions[0])
    assert m["sources"][0]["labels_sha256"] == F.sha256_file(sessions[0].with_name("a.labels.mcap"))
    assert m["labeller_versions"] == ["synthetic 1"] and len(m["calibration_ids"]) == 1
    assert m["sources"][0]["block_kind"] == "cycle"
    train = _split(root, "train")
    hist = train["tendon_history"].reshape(-1, 4).astype(np.float64)
    np.testing.assert_allclose(m["normalisation"]["tendon_history"]["mean"], hist.mean(0), atol=1e-9)
    np.testing.assert_allclose(m["normalisation"]["tendon_history"]["std"], hist.std(0), rtol=1e-6)
    np.testing.assert_allclose(m["normalisation"]["targets"]["mean"],
                               train["targets"].astype(np.float64).mean(0), atol=1e-9)
    pix = train["images"].reshape(-1, 3) / 255.0
    np.testing.assert_allclose(m["normalisation"]["images"]["mean"], pix.mean(0), atol=1e-9)
    np.testing.assert_allclose(m["normalisation"]["images"]["std"], pix.std(0), atol=1e-9)


def _marker_hits(root: Path, session: int) -> tuple[int, int]:
    """Markers projected with the calibration, mapped into the dataset images: how many land on red."""
    m = F.read_manifest(root)
    src = m["sources"][session]
    x0, y0, w, h = src["crop"]
    cal = json.loads(_attachment(Path(src["path"]), "calibration.json"))
    K = np.array([[cal["intrinsics"]["fx"], 0, cal["intrinsics"]["cx"]],
                  [0, cal["intrinsics"]["fy"], cal["intrinsics"]["cy"]], [0, 0, 1]])
    cTb = np.linalg.inv(np.asarray(cal["extrinsics"]["base_T_camera"]))
    arr = _split(root, "train")
    Wo, Ho = m["dims"]["W"], m["dims"]["H"]
    hits = total = 0
    for k in np.flatnonzero(arr["session"] == session)[::5]:
        pc = arr["targets"][k].astype(float) @ cTb[:3, :3].T + cTb[:3, 3]
        uv = (pc @ K.T)[:, :2] / pc[:, 2:3]
        o = (uv + 0.5 - (x0, y0)) * (Wo / w, Ho / h)          # pixel centres -> output pixels
        assert np.all((o >= 0) & (o < (Wo, Ho)))
        img = arr["images"][k].astype(int)
        for u, v in o.astype(int):
            r, g, b = img[v, u]
            hits += int(r > g + 40)
            total += 1
    return hits, total


def test_crop_keeps_the_robot_where_the_calibration_puts_it(dataset):
    hits, total = _marker_hits(dataset[0], 1)
    assert total > 20 and hits >= 0.9 * total


def test_raw_rgb_images(tmp_path):
    raw = write_synthetic_session(tmp_path / "raw.mcap", size=SIZE, cycles=2, cycle_s=0.8, color_format="raw")
    E.export_dataset([raw], tmp_path / "ds", _opts(history=3, image_size=(40, 40)))
    hits, total = _marker_hits(tmp_path / "ds", 0)
    assert total > 20 and hits >= 0.9 * total


def _attachment(path: Path, name: str) -> bytes:
    with open(path, "rb") as fh:
        for a in make_reader(fh).iter_attachments():
            if a.name == name:
                return a.data
    raise KeyError(name)


def test_interrupted_export_leaves_nothing(sessions, tmp_path, monkeypatch):
    real = E._write_images
    calls = []

    def boom(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(E, "_write_images", boom)
    with pytest.raises(KeyboardInterrupt):
        E.export_dataset(sessions, tmp_path / "half", _opts())
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_and_check_finds_corruption(sessions, tmp_path):
    out = tmp_path / "ds"
    E.export_dataset(sessions[1:], out, _opts())
    with pytest.raises(E.ExportError, match="already exists"):
        E.export_dataset(sessions[1:], out, _opts())
    E.export_dataset(sessions, out, _opts(overwrite=True))
    assert len(F.read_manifest(out)["sources"]) == 2
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]
    assert E.main(["--check", str(out)]) == 0
    assert E.main(["--check", str(out), "--sources"]) == 0
    labels = sessions[0].with_name("a.labels.mcap")
    saved = labels.read_bytes()
    try:
        labels.write_bytes(saved + b"\0")
        assert E.main(["--check", str(out), "--sources"]) == 1
    finally:
        labels.write_bytes(saved)
    path = F.array_path(out, "train", "targets")
    data = bytearray(path.read_bytes())
    data[-3] ^= 0xFF
    path.write_bytes(bytes(data))
    problems = F.check_dataset(out)
    assert any("targets.npy" in p and "sha256" in p for p in problems)
    assert E.main(["--check", str(out)]) == 1
    man = json.loads((out / F.MANIFEST).read_text())
    man["counts"]["test"]["total"] += 1
    (out / F.MANIFEST).write_text(json.dumps(man))
    assert any("test" in p for p in F.check_dataset(out, verify_hashes=False))


def test_cli_summary(sessions, tmp_path, capsys):
    rc = E.main([str(p) for p in sessions] + [str(p.with_name(p.stem + ".labels.mcap")) for p in sessions]
                + ["--out", str(tmp_path / "cli"), "--image-size", "24x16", "--markers", "3,4,5",
                   "--history", "4", "--no-progress", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sessions"] == 2 and summary["dims"] == {"T": 4, "H": 16, "W": 24, "K": 3}
    assert math.isclose(sum(c["total"] for c in summary["counts"].values()), summary["samples"])


def test_sync_flags_and_encoder_gaps_exclude_their_windows(tmp_path):
    ext = {50: M.SYNC_FLAGS["EXTRAPOLATED"], 70: M.SYNC_FLAGS["GAP"]}
    p = write_synthetic_session(tmp_path / "g.mcap", size=SIZE, cycles=3, cycle_s=1.0, sync_flags=ext,
                                encoder_gap_s=(2.0, 2.03))
    T = 5
    s = E.export_dataset([p], tmp_path / "f", _opts(history=T, split=SplitPolicy(kind="random")))
    # EXTRAPOLATED at frame 50 poisons the T windows containing it; GAP alone is kept
    assert s["excluded"]["sync_flags"] == T
    arr = np.concatenate([_split(tmp_path / "f", n)["frame_number"] for n in ("train", "test")])
    assert not set(range(50, 50 + T)) & set(arr.tolist()) and 70 in arr
    # encoder spacing: windows interpolated across the 30 ms hole in the reports are gaps
    s = E.export_dataset([p], tmp_path / "e", _opts(history=T, spacing="encoder"))
    rel = np.array([(m.timestamp - T0_NS) * 1e-9 for m in _read(p, M.TOPIC_FRAME_SYNC)])
    span = (T - 1) * 2e-3                   # windows [t - span, t] that reach into the hole
    crossing = int(np.sum((rel > 2.0) & (rel - span < 2.03)))
    assert crossing >= 1 and s["excluded"]["history_gap"] == crossing
    s_keep = E.export_dataset([p], tmp_path / "k", _opts(history=T, spacing="encoder",
                                                        qc=E.QCPolicy(max_encoder_gap_s=0.05)))
    assert s_keep["excluded"]["history_gap"] == 0


def test_validation_split_in_the_dataset(sessions, tmp_path):
    out = tmp_path / "val"
    E.export_dataset(sessions, out, _opts(split=SplitPolicy(val_fraction=0.2)))
    m = F.read_manifest(out)
    assert m["splits"] == ["train", "val", "test"] and m["normalisation"]["computed_on"] == ["train"]
    assert all(m["counts"][n]["total"] > 0 for n in m["splits"])
    assert F.check_dataset(out) == []


def test_spilled_colour_messages_equal_the_recordings(sessions, tmp_path):
    from training.export_session import read_session

    raw = sessions[1]
    s = read_session(raw, raw.with_name("b.labels.mcap"), tmp_path / "spill.bin")
    wanted = {int(t): ("train", i) for i, t in enumerate(s.lab_t)}
    job = E._ImageJob(str(raw), wanted, (0, 0, 8, 8), (8, 8), None, str(tmp_path), s.spill)
    from_spill = dict(E._colour_messages(job, wanted))
    from_file = {t: p for t, p in E._colour_messages(E._ImageJob(**{**job.__dict__, "spill": None}), wanted)
                 if t in wanted}
    assert len(from_spill) == len(wanted) == len(from_file)
    assert all(from_spill[t].data == from_file[t].data for t in wanted)
