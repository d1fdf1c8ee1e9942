"""Synthetic rig recordings for the labeller's tests: labeling.synthetic frames written with the
capture engineer's RecordingWriter, with a real calibration.json and robot.json attached."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tdcr.calibration_file import (Calibration, DepthCal, ExtrinsicsCal, IntrinsicsCal,
                               MarkerColourModel)
from capture.writer import RecordingWriter, WriterConfig, color_message, depth_message
from labeling.synthetic import HsvBox, Scene
from tdcr import messages as M

T0 = 1_700_000_000_000_000_000
FRAME_NS = 33_333_333


def calibration_for(scene: Scene) -> Calibration:
    cam = scene.camera
    box = HsvBox()
    return Calibration(
        rig_id="synthetic", created_ns=T0,
        intrinsics=IntrinsicsCal(width=cam.width, height=cam.height, fx=cam.K[0, 0], fy=cam.K[1, 1],
                                 cx=cam.K[0, 2], cy=cam.K[1, 2], coeffs=tuple(cam.dist)),
        depth=DepthCal(depth_scale_m=scene.depth_unit_m),
        extrinsics=ExtrinsicsCal.from_matrix(scene.base_T_camera, method="sim_truth"),
        markers=MarkerColourModel(hue_center_deg=box.hue_center_deg, hue_halfwidth_deg=box.hue_halfwidth_deg,
                                  sat_min=box.sat_min, val_min=box.val_min))


def poses(n: int) -> list[tuple[float, float]]:
    return [(0.8 * np.sin(0.25 * i), 0.6 + 0.03 * i) for i in range(n)]


def write_recording(path: Path, n: int = 8, scene: Scene | None = None, seed: int = 0,
                    calibration: bool = True, robot: bool = True, truth: bool = True,
                    hide: dict[int, tuple[int, ...]] | None = None,
                    color_format: str = "jpeg", finish: bool = True) -> Path:
    scene = scene or Scene()
    rng = np.random.default_rng(seed)
    w = RecordingWriter(path, WriterConfig(color_format=color_format, flush_interval_s=0.05))
    w.open()
    w.add_metadata("session", {"rig_id": "synthetic", "load": "free"})
    if calibration:
        w.add_attachment("calibration.json", calibration_for(scene).to_json(), "application/json", T0)
    if robot:
        w.add_attachment("robot.json", json.dumps(scene.robot.to_dict()).encode(), "application/json", T0)
    for i, (theta, phi) in enumerate(poses(n)):
        t = T0 + i * FRAME_NS
        f = scene.render(theta, phi, rng, hide=(hide or {}).get(i, ()))
        w.write(M.TOPIC_COLOR, color_message(f.color, t, w.cfg), t)
        w.write(M.TOPIC_DEPTH, depth_message(f.depth, t), t)
        w.write(M.TOPIC_FRAME_SYNC, M.FrameSync(timestamp=t, frame_number=i, q=[0.0] * 4), t)
        if truth:
            w.write(M.TOPIC_SIM_TRUTH, M.SimTruth(
                timestamp=t, frame_number=i, markers_base=f.markers_base.ravel().tolist(),
                markers_camera=f.markers_camera.ravel().tolist(),
                backbone_at_markers_base=f.markers_base.ravel().tolist(),
                marker_visible=[bool(v > 0.9) for v in f.visible_fraction]), t)
    if finish:
        return w.close()
    w.flush()
    return w.abandon()
