"""Fixtures of the training tests (the tiny datasets are in tests/conftest.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tdcr import messages as M
from tdcr.recording import scan


def _truth_sidecar(raw: Path) -> dict[int, object]:
    """A labels sidecar whose 3D points are the simulator's true backbone points at the markers."""
    from tdcr.recording import sidecar_path
    from tdcr.recording.writer import SidecarWriter

    _, msgs = scan(raw, [M.TOPIC_SIM_TRUTH])
    truth = {}
    w = SidecarWriter(sidecar_path(raw))
    w.metadata("labels", {"labeller": "sim-truth", "version": "test"})
    for m in msgs:
        p = m.proto
        k = len(p.backbone_at_markers_base) // 3
        truth[p.timestamp] = p
        w.write_message(M.TOPIC_LABELS_3D, M.Markers3D(
            timestamp=p.timestamp, frame_number=p.frame_number, points_base=list(p.backbone_at_markers_base),
            valid=[True] * k, confidence=[1.0] * k, flags=[0] * k), m.log_time)
    w.close()
    return truth


@pytest.fixture(scope="session")
def recorded(tmp_path_factory):
    """(raw path, {timestamp: SimTruth}) of a 3 s fake-rig session with a sim-truth labels sidecar."""
    daemon = pytest.importorskip("capture.daemon")
    d = tmp_path_factory.mktemp("fakerig")
    s = daemon.record(daemon.SessionConfig(rig="fake", load="fe1", out_dir=str(d), duration_s=3.0,
                                           fast=False, status=False))
    if s.frames < 12:
        pytest.skip(f"the fake rig delivered only {s.frames} frames on this machine ({s.dropped_frames} dropped)")
    raw = Path(s.path)
    return raw, _truth_sidecar(raw)
