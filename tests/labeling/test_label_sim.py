"""Integration with the simulated rig: frames from sim.world.SimWorld, judged against its truth."""

import cv2
import numpy as np
import pytest

sim_world = pytest.importorskip("sim.world")


@pytest.fixture(scope="module")
def world():
    return sim_world.SimWorld(sim_world.WorldConfig(load="fe1"))


def test_sim_frames_accurate_and_no_swaps(world):
    from labeling.simcal import sim_calibration
    from labeling.calib import RobotGeometry, label_calibration
    from tdcr.transforms import transform
    from labeling.frame import FrameLabeller
    from labeling.pipeline import Accuracy

    cal = label_calibration(sim_calibration(world), "sim")
    lab = FrameLabeller(cal, RobotGeometry.from_dict(world.config.robot.to_dict(), "robot"))
    r = float(world.config.robot.tendon_offset)
    acc = Accuracy()
    for i in range(10):
        bend = np.radians(45) * np.sin(0.6 * i)
        q = r * bend * np.cos(0.4 * i - np.radians([0.0, 90.0, 180.0, 270.0]))
        t = (i + 1) * 33_333_333
        ob = world.snapshot(q, t_ns=t)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(ob.color, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, 90])
        fl = lab.label(t, cv2.imdecode(buf, cv2.IMREAD_COLOR), "bgr", ob.depth, i)
        acc.add(fl, ob.truth.backbone_at_markers_base, transform(cal.base_T_camera, fl.naive_camera))
    s = acc.summary()
    assert s["identity_swaps"] == 0 and s["identity_swaps_flagged"] == 0
    assert s["flagged_fraction"] < 0.5
    assert s["marker_error_rms_mm"] < 0.5
    assert s["naive_error_rms_mm"] > 2 * s["marker_error_rms_mm"]
