"""Export of a session recorded by the capture daemon on the simulated rig (labels from /sim/truth).

Checks the exporter against what the real writer produces: frame sync, cycles, images, and the
tendon history against the simulator's true motor displacement at each frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tdcr import messages as M
from tdcr.recording import scan
from training import dataset_format as F
from training import export as E

pytestmark = pytest.mark.slow


def _truth_sidecar(raw: Path) -> dict[int, object]:
    """A labels sidecar whose 3D points are the simulator's true backbone points at the markers."""
    from mcap_protobuf.writer import Writer

    _, msgs = scan(raw, [M.TOPIC_SIM_TRUTH])
    truth = {}
    with open(raw.with_name(raw.name[: -len(".mcap")] + ".labels.mcap"), "wb") as fh:
        w = Writer(fh)
        w.add_metadata("labels", {"labeller": "sim-truth", "version": "test"})
        for m in msgs:
            p = m.proto
            k = len(p.backbone_at_markers_base) // 3
            truth[p.timestamp] = p
            w.write_message(M.TOPIC_LABELS_3D, M.Markers3D(
                timestamp=p.timestamp, frame_number=p.frame_number, points_base=list(p.backbone_at_markers_base),
                valid=[True] * k, confidence=[1.0] * k, flags=[0] * k), log_time=m.log_time, publish_time=m.log_time)
        w.finish()
    return truth


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    daemon = pytest.importorskip("capture.daemon")
    d = tmp_path_factory.mktemp("fakerig")
    s = daemon.record(daemon.SessionConfig(rig="fake", load="fe1", out_dir=str(d), duration_s=3.0,
                                           fast=False, status=False))
    if s.frames < 12:
        pytest.skip(f"the fake rig delivered only {s.frames} frames on this machine ({s.dropped_frames} dropped)")
    raw = Path(s.path)
    return raw, _truth_sidecar(raw)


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
        arr = {k: np.load(F.array_path(root, name, k)) for k in F.ARRAYS}
        for k in range(len(arr["frame_time_ns"])):
            t = int(arr["frame_time_ns"][k])
            j = times.index(t)
            np.testing.assert_array_equal(arr["tendon_history"][k], q[j - T + 1:j + 1].astype(np.float32))
            np.testing.assert_array_equal(arr["targets"][k].ravel(),
                                          np.asarray(truth[t].backbone_at_markers_base, np.float32))
            # the daemon's synchronised state is the simulator's motor state at mid-exposure
            np.testing.assert_allclose(arr["tendon_history"][k][-1], truth[t].q_motor, atol=5e-5)
            n += 1
    assert n == summary["samples"] > 0
    assert np.any(np.load(F.array_path(root, "train", "images")) > 0)
