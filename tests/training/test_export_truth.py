"""Truth in the dataset: /sim/truth of simulated sessions exported beside the training arrays."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tdcr.recording.synthetic import LENGTH_M, MARKER_S, T0_NS, write_synthetic_session
from tdcr import messages as M
from tdcr.recording import scan
from training import dataset_format as F
from training import export as E

SIZE = (96, 72)


def _opts(**kw) -> E.ExportOptions:
    kw.setdefault("image_size", (32, 32))
    kw.setdefault("progress", False)
    kw.setdefault("jobs", 1)
    return E.ExportOptions(**kw)


@pytest.fixture(scope="module")
def sim_sessions(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("rec_truth")
    a = write_synthetic_session(d / "a.mcap", size=SIZE, cycles=3, cycle_s=0.6, load="free", seed=1, truth=True)
    b = write_synthetic_session(d / "b.mcap", size=SIZE, cycles=3, cycle_s=0.6, load="fe1", seed=2,
                                t0_ns=T0_NS + 10**12, truth=True)
    return [a, b]


@pytest.fixture(scope="module")
def truth_dataset(sim_sessions, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds_truth") / "ds"
    E.export_dataset(sim_sessions, out, _opts(markers=(3, 4, 5)))
    return out


def _truth_messages(paths: list[Path]) -> dict[tuple[int, int], object]:
    out = {}
    for i, p in enumerate(sorted(paths)):
        _, msgs = scan(p, [M.TOPIC_SIM_TRUTH])
        for m in msgs:
            out[(i, m.proto.timestamp)] = m.proto
    return out


def test_truth_arrays_equal_the_sim_truth(sim_sessions, truth_dataset):
    root = truth_dataset
    manifest = F.read_manifest(root)
    assert F.check_dataset(root) == []
    assert manifest["dims"]["M"] == 30
    assert manifest["truth"]["source"] == M.TOPIC_SIM_TRUTH
    # sources are in time order: a (t0) before b (t0 + 1000 s)
    assert [Path(s["path"]).name for s in manifest["sources"]] == ["a.mcap", "b.mcap"]
    truth = _truth_messages(sim_sessions)
    mk = np.array([2, 3, 4])
    checked = 0
    for split in manifest["splits"]:
        arr = F.open_split(root, split, manifest)
        assert set(F.TRUTH_ARRAYS) <= set(arr)
        assert manifest["truth"]["samples"][split] == len(arr["session"])
        assert manifest["truth"]["samples_without"][split] == 0
        for r, (s, t) in enumerate(zip(arr["session"], arr["frame_time_ns"])):
            p = truth[(int(s), int(t))]
            np.testing.assert_array_equal(arr["truth_backbone_at_markers"][r],
                                          np.asarray(p.backbone_at_markers_base, np.float32).reshape(-1, 3)[mk])
            np.testing.assert_array_equal(arr["truth_markers"][r],
                                          np.asarray(p.markers_base, np.float32).reshape(-1, 3)[mk])
            np.testing.assert_array_equal(arr["truth_backbone"][r],
                                          np.asarray(p.backbone_base, np.float32).reshape(-1, 3))
            np.testing.assert_array_equal(arr["truth_backbone_s"][r], np.asarray(p.backbone_s, np.float32))
            checked += 1
    assert checked == sum(c["total"] for c in manifest["counts"].values()) > 0


def test_manifest_carries_the_robot_description(truth_dataset):
    robot = F.read_manifest(truth_dataset)["robot"]
    assert robot["length"] == LENGTH_M
    assert robot["marker_s"] == list(MARKER_S)
    assert robot["target_marker_s"] == [MARKER_S[2], MARKER_S[3], MARKER_S[4]]


def test_real_rig_sessions_have_no_truth(tmp_path):
    a = write_synthetic_session(tmp_path / "r.mcap", size=SIZE, cycles=3, cycle_s=0.6, seed=3)
    out = tmp_path / "ds"
    E.export_dataset([a], out, _opts())
    manifest = F.read_manifest(out)
    assert "truth" not in manifest and "M" not in manifest["dims"]
    assert not any(name in manifest["arrays"]["train"] for name in F.TRUTH_ARRAYS)
    assert not (out / "train" / "truth_backbone.npy").exists()
    assert F.check_dataset(out) == []


def test_mixed_sessions_give_nan_rows_for_the_real_one(sim_sessions, tmp_path):
    real = write_synthetic_session(tmp_path / "real.mcap", size=SIZE, cycles=3, cycle_s=0.6, seed=4,
                                   t0_ns=T0_NS + 3 * 10**12, load="fe2")
    out = tmp_path / "mixed"
    E.export_dataset([*sim_sessions, real], out, _opts())
    manifest = F.read_manifest(out)
    assert F.check_dataset(out) == []
    for split in manifest["splits"]:
        arr = F.open_split(out, split, manifest)
        nan = np.isnan(arr["truth_backbone"]).all((1, 2))
        np.testing.assert_array_equal(nan, arr["session"] == 2)
        assert manifest["truth"]["samples_without"][split] == int(nan.sum())


def test_check_finds_truth_tampering(truth_dataset, tmp_path):
    import shutil
    root = tmp_path / "ds"
    shutil.copytree(truth_dataset, root)
    (root / "test" / "truth_backbone_s.npy").unlink()
    problems = F.check_dataset(root)
    assert any("truth_backbone_s" in p for p in problems)
    # a manifest that lists no truth while the arrays are there
    root2 = tmp_path / "ds2"
    shutil.copytree(truth_dataset, root2)
    m = json.loads((root2 / F.MANIFEST).read_text())
    m.pop("truth")
    (root2 / F.MANIFEST).write_text(json.dumps(m))
    assert any("'truth'" in p for p in F.check_dataset(root2))
    assert E.main(["--check", str(root2)]) == 1
