"""`tdcr view` shows the estimate sidecar: 3D curve and points, projected curve, error vs truth."""

import sys
from pathlib import Path

import numpy as np

from fixtures.viewer_session import write_session

from tdcr import messages as M
from tdcr.recording import scan


def _write_estimates(session: Path, offset_m: float) -> Path:
    from training.estimate.sidecar import Estimate, EstimateWriter, estimate_path

    _, truth = scan(session, [M.TOPIC_SIM_TRUTH])
    out = estimate_path(session)
    w = EstimateWriter(out.parent, out.name)
    for m in truth:
        p = np.array(m.proto.backbone_at_markers_base).reshape(-1, 3)[2:] + [offset_m, 0.0, 0.0]
        curve = np.linspace([0.0, 0.0, 0.0], p[-1], 10)
        w.write(Estimate(m.proto.timestamp, m.proto.frame_number, [3, 4, 5], p, np.zeros((5, 3)), curve,
                         np.linspace(0, 1, 10), m.proto.timestamp + 20_000_000, 20_000_000), "test")
    return w.close(out)


def test_estimates_are_shown_with_their_error_against_truth(tmp_path):
    import rerun as rr

    from viewer.convert import log_session

    session = write_session(tmp_path / "s.mcap", frames=4)
    _write_estimates(session, 0.002)
    rec = rr.RecordingStream("t", make_default=True, make_thread_default=True)
    rec.memory_recording()
    stats = log_session(session)
    assert stats.estimated_frames == 4
    np.testing.assert_allclose(stats.estimate_error_mm, 2.0, atol=1e-6)


def test_saved_rrd_has_the_estimate_entities(tmp_path):
    import re
    import subprocess

    from viewer.cli import main

    session = write_session(tmp_path / "s.mcap", frames=3)
    _write_estimates(session, 0.0)
    rrd = tmp_path / "s.rrd"
    assert main([str(session), "--save", str(rrd)]) == 0
    out = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "print", str(rrd)],
                         capture_output=True, text=True, check=True).stdout
    for entity in ("/world/estimate/curve", "/world/estimate/points", "/camera/color/estimate/curve",
                   "/plots/estimate_error/rmse_mm"):
        assert re.search(re.escape(entity) + r" ", out), entity
