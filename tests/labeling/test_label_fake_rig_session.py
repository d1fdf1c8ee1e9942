"""A session recorded on the simulated rig without --calibration is labellable as it is.

The fake rig embeds the simulator's true calibration, marker colour model included (fitted to the
renderer's own marker pixels, sim.marker_colours); the labels are judged against /sim/truth,
which neither the colour model nor the labeller reads.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


def test_capture_then_label_without_calibrating_first(tmp_path):
    from capture import daemon
    from labeling.pipeline import label_sessions

    program = Path(__file__).resolve().parents[2] / "programs" / "smoke.yaml"
    s = daemon.record(daemon.SessionConfig(rig="fake", load="free", program=str(program),
                                           out_dir=str(tmp_path), fast=True, status=False))
    if s.frames < 30:
        pytest.skip(f"the fake rig delivered only {s.frames} frames on this machine")
    summary = label_sessions([s.path], jobs=1, progress=False)
    res = summary.sessions[0]
    assert res.error is None, res.error
    acc = summary.accuracy().summary()
    assert acc["frames_with_truth"] >= 30
    assert acc["marker_error_rms_mm"] < 0.6, acc
    assert acc["identity_swaps"] == 0
