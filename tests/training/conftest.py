"""Fixtures shared by the training tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from tdcr import messages as M
from tdcr.recording import scan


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


@pytest.fixture(scope="session")
def fakerig_session(tmp_path_factory):
    """A 3 s session of the simulated rig (load fe1) with a truth labels sidecar: (raw path, truth by time)."""
    daemon = pytest.importorskip("capture.daemon")
    d = tmp_path_factory.mktemp("fakerig")
    s = daemon.record(daemon.SessionConfig(rig="fake", load="fe1", out_dir=str(d), duration_s=3.0,
                                           fast=False, status=False))
    if s.frames < 12:
        pytest.skip(f"the fake rig delivered only {s.frames} frames on this machine ({s.dropped_frames} dropped)")
    raw = Path(s.path)
    return raw, _truth_sidecar(raw)
