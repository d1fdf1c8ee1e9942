"""A labelling calibration for the simulated rig, from its truth.

The simulated camera's true intrinsics, extrinsics and depth scale/bias, plus an HSV-box marker
colour model fitted to the pixels the renderer labels as marker pixels (JPEG round trip
included, as the labeller sees them). The benchmark uses it so that the labeller's own error is
measured, not calibration's; the demo may use it where a measured calibration (with a `markers`
section, `calibration.sim.calibrate_simulated_rig`) is not at hand.
"""

from __future__ import annotations

import cv2
import numpy as np


def _hsv_box_from_pixels(rgb_pixels: np.ndarray):
    from tdcr.calibration_file import MarkerColourModel

    hsv = cv2.cvtColor(rgb_pixels.reshape(-1, 1, 3).astype(np.float32) / 255.0,
                       cv2.COLOR_RGB2HSV).reshape(-1, 3)
    ang = np.radians(hsv[:, 0])
    c = float(np.degrees(np.arctan2(np.sin(ang).mean(), np.cos(ang).mean())) % 360.0)
    dh = np.abs((hsv[:, 0] - c + 180.0) % 360.0 - 180.0)
    return MarkerColourModel(
        hue_center_deg=c, hue_halfwidth_deg=float(min(180.0, np.quantile(dh, 0.99) + 5.0)),
        sat_min=float(max(0.0, np.quantile(hsv[:, 1], 0.01) - 0.15)),
        val_min=float(max(0.0, np.quantile(hsv[:, 2], 0.01) - 0.15)), method="hsv_box",
        n_frames=1)


def jpeg(rgb: np.ndarray, quality: int = 90) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf


def sim_calibration(world):
    """Truth calibration of a SimWorld plus a colour model fitted on truth-labelled marker pixels."""
    from tdcr.calibration_file import Calibration, DepthCal, ExtrinsicsCal, IntrinsicsCal
    from sim.render import LABEL_MARKER0

    tc = world.truth_calibration()
    K = len(world.config.robot.marker_s)
    r = float(world.config.robot.tendon_offset)
    pix = []
    for k in range(4):   # a few bent poses, colours as the labeller sees them (JPEG)
        q = r * np.radians(30) * np.cos(k * 1.1 - np.radians([0.0, 90.0, 180.0, 270.0]))
        ob = world.snapshot(q, t_ns=k + 1)
        rgb = cv2.cvtColor(cv2.imdecode(jpeg(ob.color), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        lab = ob.frame.labels()
        m = ((lab >= LABEL_MARKER0) & (lab < LABEL_MARKER0 + K)).astype(np.uint8)
        m = cv2.erode(m, np.ones((3, 3), np.uint8)).astype(bool)
        pix.append(rgb[m])
    markers = _hsv_box_from_pixels(np.concatenate(pix))
    return Calibration(
        rig_id="sim", created_ns=0,
        intrinsics=IntrinsicsCal(**tc["intrinsics"], source="sim_truth"),
        depth=DepthCal(depth_scale_m=float(tc["depth_scale_m"]), depth_bias_m=float(tc["depth_bias_m"]),
                       method="sim_truth"),
        extrinsics=ExtrinsicsCal.from_matrix(np.asarray(tc["base_T_camera"], float), method="sim_truth"),
        markers=markers, notes={"by": "benchmarks.label", "markers": "fitted on truth-labelled pixels"})
