"""Export of a session recorded by the capture daemon on the simulated rig (labels from /sim/truth).

Checks the exporter against what the real writer produces: frame sync, cycles, images, and the
tendon history against the simulator's true motor displacement at each frame.
"""

from __future__ import annotations


import numpy as np
import pytest

from tdcr import messages as M
from tdcr.recording import scan
from training import dataset_format as F
from training import export as E

pytestmark = pytest.mark.slow


def test_fake_rig_session_exports(recorded, tmp_path):
    raw, truth = recorded
    rec, msgs = scan(raw, [M.TOPIC_TF])
    crop = None if msgs else (120, 40, 400, 400)          # a recording without extrinsics
    T = 4
    summary = E.export_dataset([raw], tmp_path / "ds", E.ExportOptions(
        history=T, image_size=(64, 64), crop=crop, progress=False, jobs=1,
        split=E.SplitPolicy(kind="random")))
    root = tmp_path / "ds"
    assert F.check_dataset(root) == []
    m = F.read_manifest(root)
    assert m["loads"] == ["fe1"] and m["sources"][0]["sha256"] == F.sha256_file(raw)
    _, sync = scan(raw, [M.TOPIC_FRAME_SYNC])
    times = [s.proto.timestamp for s in sync]
    q = np.array([s.proto.q for s in sync])
    n = 0
    for name in m["splits"]:
        arr = {k: np.load(F.array_path(root, name, k)) for k in (*F.ARRAYS, *F.TRUTH_ARRAYS)}
        for k in range(len(arr["frame_time_ns"])):
            t = int(arr["frame_time_ns"][k])
            j = times.index(t)
            np.testing.assert_array_equal(arr["tendon_history"][k], q[j - T + 1:j + 1].astype(np.float32))
            np.testing.assert_array_equal(arr["targets"][k].ravel(),
                                          np.asarray(truth[t].backbone_at_markers_base, np.float32))
            # the daemon's synchronised state is the simulator's motor state at mid-exposure
            np.testing.assert_allclose(arr["tendon_history"][k][-1], truth[t].q_motor, atol=5e-5)
            # the simulator's truth beside it (training/export_truth.py)
            np.testing.assert_array_equal(arr["truth_backbone"][k].ravel(),
                                          np.asarray(truth[t].backbone_base, np.float32))
            np.testing.assert_array_equal(arr["truth_markers"][k].ravel(),
                                          np.asarray(truth[t].markers_base, np.float32))
            n += 1
    assert n == summary["samples"] > 0
    assert np.any(np.load(F.array_path(root, "train", "images")) > 0)
    # the Bezier fit's fixed base point: the true backbone starts at the robot_base origin, and the
    # manifest's robot description gives the arc lengths the truth was sampled at
    bb = np.load(F.array_path(root, "train", "truth_backbone"))
    np.testing.assert_allclose(bb[:, 0], 0.0, atol=1e-6)
    s = np.load(F.array_path(root, "train", "truth_backbone_s"))
    assert s[0, 0] == 0.0 and s[0, -1] == pytest.approx(m["robot"]["length"], rel=1e-6)
    assert len(m["robot"]["marker_s"]) == len(arr["targets"][0])
