"""The marker colour model of the simulated rig, from its own renders.

On the real rig the colour model is measured (`tdcr calibrate markers`). On the simulated rig the
renderer knows which pixels are marker pixels, so the model is fitted to exactly those, seen as
the labeller sees them (after the JPEG round trip of a recording): a session recorded on the fake
rig without `--calibration` is labellable as it is.
"""

from __future__ import annotations

import cv2
import numpy as np

from sim.render import LABEL_MARKER0
from tdcr.recording.codecs import encode_jpeg
from tdcr.recording.writer import WriterConfig
from tdcr.calibration_file import MarkerColourModel

POSE_BEND_DEG = 30.0       # a few bent poses: shading on the beads as the robot moves
N_POSES = 4


def hsv_box(rgb_pixels: np.ndarray, n_frames: int = 1) -> MarkerColourModel:
    """An HSV box holding 99 % of the given marker pixels' hues, with room below in S and V."""
    hsv = cv2.cvtColor(rgb_pixels.reshape(-1, 1, 3).astype(np.float32) / 255.0,
                       cv2.COLOR_RGB2HSV).reshape(-1, 3)
    ang = np.radians(hsv[:, 0])
    c = float(np.degrees(np.arctan2(np.sin(ang).mean(), np.cos(ang).mean())) % 360.0)
    dh = np.abs((hsv[:, 0] - c + 180.0) % 360.0 - 180.0)
    return MarkerColourModel(
        hue_center_deg=c, hue_halfwidth_deg=float(min(180.0, np.quantile(dh, 0.99) + 5.0)),
        sat_min=float(max(0.0, np.quantile(hsv[:, 1], 0.01) - 0.15)),
        val_min=float(max(0.0, np.quantile(hsv[:, 2], 0.01) - 0.15)), method="hsv_box",
        n_frames=n_frames)


def marker_colour_model(config) -> MarkerColourModel | None:
    """The colour model of a simulated rig's markers; None when they are not all one colour.

    It describes the rig (camera, robot, scene), not a session: rendered in a world of the same
    rig with no load and a fixed noise seed, so every session of the rig, whatever its load or
    seed, carries the same calibration and their datasets mix.
    """
    import dataclasses

    from sim.world import SimWorld

    K = len(config.robot.marker_s)
    albedos = np.asarray(config.scene.marker_albedos(K), float)
    if not np.allclose(albedos, albedos[0]):
        return None                      # one HSV box cannot describe distinct colours
    world = SimWorld(dataclasses.replace(config, load="free", boards=(), seed=0))
    r = float(config.robot.tendon_offset)
    pix = []
    for k in range(N_POSES):
        q = r * np.radians(POSE_BEND_DEG) * np.cos(k * 1.1 - np.radians([0.0, 90.0, 180.0, 270.0]))
        ob = world.snapshot(q, t_ns=k + 1)
        buf = encode_jpeg(ob.color, WriterConfig().jpeg_quality)      # as a recording holds it
        rgb = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        lab = ob.frame.labels()
        m = ((lab >= LABEL_MARKER0) & (lab < LABEL_MARKER0 + K)).astype(np.uint8)
        m = cv2.erode(m, np.ones((3, 3), np.uint8)).astype(bool)
        pix.append(rgb[m])
    marker_px = np.concatenate(pix)
    if len(marker_px) < 20:
        return None
    return hsv_box(marker_px, n_frames=N_POSES)
