"""Devices disappearing mid-session on the real fakes: the gap is in /rig/events, the session goes on."""

import sys
import threading
from pathlib import Path

from capture.daemon import SessionConfig, record
from capture.sim_rig import make_fake_rig
from tdcr import messages as M
from tdcr.clock import ScaledClock
from tdcr.recording import scan

sys.path.insert(0, str(Path(__file__).parent))
from capture_standins import MotorWorld  # noqa: E402


def test_camera_and_controller_unplugged_and_back(tmp_path):
    clock = ScaledClock(1.5)
    cfg = SessionConfig(program="programs/smoke.yaml", out_dir=str(tmp_path), min_free_mb=1.0, status=False,
                        fast=True, duration_s=5.0, gap_after_s=0.3,
                        settle_s=0.0, settle_max_s=0.0)   # the faults are timed from the devices' opening
    rig = make_fake_rig(cfg, clock, world=MotorWorld(clock))

    def faults():
        clock.sleep(1.2)
        rig.sim.camera.disappear(0.8)
        clock.sleep(1.6)
        rig.sim.controller.unplug(0.6)
    t = threading.Thread(target=faults, daemon=True)
    rig.on_open.append(t.start)
    s = record(cfg, rig)
    assert s.stop_reason == "duration reached"
    rec, msgs = scan(s.path)
    assert not rec.truncated
    names = [m.proto.name for m in msgs if m.topic == M.TOPIC_EVENTS]
    assert "camera_gap" in names and "camera_back" in names, names
    assert "controller_disconnected" in names and "controller_reconnected" in names, names
    assert names.index("camera_gap") < names.index("camera_back")
    # frames on both sides of the camera gap, frame sync for each
    frames = [m.log_time for m in msgs if m.topic == M.TOPIC_COLOR]
    gaps = [(b - a) / 1e9 for a, b in zip(frames, frames[1:])]
    assert max(gaps) > 0.5 and frames[-1] - frames[0] > 4.0e9
    assert rec.counts[M.TOPIC_FRAME_SYNC] == len(frames)
