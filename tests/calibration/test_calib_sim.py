"""Calibration of the simulated rig against the simulator's truth, which the code never sees:
intrinsics within 0.5 %, extrinsic translation within 1 mm and rotation within 0.2 degrees at
~0.35 m, depth bias within 0.5 mm."""

import dataclasses

import cv2
import numpy as np
import pytest

from calibration.sim import SimCalibrationConfig, calibrate_simulated_rig, calibration_errors
from tdcr.calibration_file import load_calibration

sim_camera = pytest.importorskip("sim.camera")
pytest.importorskip("sim.render")


@pytest.fixture(scope="module")
def perturbed_rig():
    base = sim_camera.SimCamera(dist=(0.09, -0.2, 0.0006, -0.0004, 0.06))
    cam = base.perturbed(np.random.default_rng(42), focal_rel=0.02, principal_px=5.0,
                         rot_rad=0.02, trans_m=0.01, depth_bias_m=0.003)
    # the truth differs from the nominal camera by more than the tolerances we check
    assert abs(cam.fx / base.fx - 1) > 0.005 or abs(cam.fy / base.fy - 1) > 0.005
    assert abs(cam.depth_bias_m) > 0.0005
    return cam


def test_simulated_rig_calibration_meets_tolerances(perturbed_rig, tmp_path):
    out = tmp_path / "cal.json"
    cal = calibrate_simulated_rig(perturbed_rig, out, SimCalibrationConfig(seed=1, progress=False))
    assert load_calibration(out) == cal
    err = calibration_errors(cal, perturbed_rig)
    assert 0.3 < err["camera_distance_m"] < 0.4
    assert err["intrinsics_error_rel"] < 0.005, err
    assert err["extrinsic_trans_mm"] < 1.0, err
    assert err["extrinsic_rot_deg"] < 0.2, err
    assert err["depth_bias_error_mm"] < 0.5, err
    assert err["reproj_rms_px"] < 0.5
    # the file says how good it is, and its error bar is not wildly optimistic
    assert cal.depth.depth_bias_err_m * 1e3 > err["depth_bias_error_mm"] / 4
    assert cal.extrinsics.method == "board_pnp" and cal.intrinsics.source == "charuco"


def test_whole_world_through_the_camera_driver_and_marker_colours(perturbed_rig):
    """Through sim.world (robot, mount, table in view) seen by the fake D435 and the real
    RealSense driver: geometry as above, and a marker colour model that holds on a bent pose it
    never saw, judged by the renderer's own label image."""
    pytest.importorskip("capture.cameras.fake_d435")
    world_mod = pytest.importorskip("sim.world")
    render = pytest.importorskip("sim.render")
    wc = world_mod.WorldConfig(camera=perturbed_rig, seed=3)
    cal = calibrate_simulated_rig(wc, None, SimCalibrationConfig(seed=3, n_intrinsic_views=10,
                                                                 through_driver=True,
                                                                 controller=False, progress=False))
    err = calibration_errors(cal, wc)
    assert err["intrinsics_error_rel"] < 0.005 and err["extrinsic_trans_mm"] < 1.0, err
    assert err["extrinsic_rot_deg"] < 0.2 and err["depth_bias_error_mm"] < 0.5, err
    assert abs(cal.depth.depth_scale_m - 1e-4) < 1e-9       # the unit the driver set
    mk = cal.require("markers")
    assert mk.separation["markers_found"] == 1.0 and mk.separation["fpr"] < 1e-4
    world = world_mod.SimWorld(wc)
    r = world.robot.tendon_offset
    obs = world.snapshot(np.array([r * 0.5, 0.0, 0.0, 0.0]), t_ns=123)   # bent ~30 degrees
    labels = obs.frame.labels()
    marker = labels >= render.LABEL_MARKER0
    mask = mk.mask(obs.color)
    assert (mask & marker).sum() / marker.sum() > 0.7
    # pixels whose centre misses a bead but whose colour is partly the bead's are not false
    near = cv2.dilate(marker.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert (mask & ~near).sum() < 0.05 * marker.sum(), ((mask & ~near).sum(), marker.sum())


def test_depth_unit_1mm_and_zero_distortion(perturbed_rig):
    cam = dataclasses.replace(perturbed_rig, depth_unit_m=1e-3, dist=(0.0,) * 5)
    cal = calibrate_simulated_rig(cam, None, SimCalibrationConfig(seed=2, n_intrinsic_views=8,
                                                                  progress=False))
    err = calibration_errors(cal, cam)
    assert cal.depth.depth_scale_m == 1e-3
    assert err["depth_bias_error_mm"] < 0.5 and err["extrinsic_trans_mm"] < 1.0, err
