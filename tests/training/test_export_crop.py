"""The workspace crop holds every reachable shape; crop_resize pads and filters correctly."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from tdcr.recording.synthetic import arc_points, base_T_camera
from training.export_crop import CameraModel, CropError, Workspace, crop_resize, workspace_crop


def camera(distance=0.35, height=0.05, size=(640, 480)) -> CameraModel:
    W, H = size
    K = np.array([[615.0, 0, W / 2], [0, 615.0, H / 2], [0, 0, 1]])
    return CameraModel(W, H, K, np.array([0.05, -0.1, 0.001, 0.0, 0.02]),
                       np.linalg.inv(base_T_camera(distance, height)))


def project(cam: CameraModel, p: np.ndarray) -> np.ndarray:
    pc = p @ cam.camera_T_base[:3, :3].T + cam.camera_T_base[:3, 3]
    uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    return uv.reshape(-1, 2)


@pytest.mark.parametrize("max_bend", [180.0, 120.0])
def test_every_reachable_arc_projects_inside_the_crop(max_bend):
    cam = camera()
    L, clearance = 0.1, 0.007
    x0, y0, w, h = workspace_crop(cam, Workspace(L, clearance, max_bend), (256, 256), margin=0.0)
    assert w == h
    rng = np.random.default_rng(0)
    s = np.linspace(0, L, 21)
    for _ in range(300):
        theta = rng.uniform(0, math.radians(max_bend))
        pts = arc_points(theta, rng.uniform(0, 2 * np.pi), s, L)
        # the robot's surface: points up to `clearance` away from the backbone, any direction
        d = rng.normal(size=pts.shape)
        pts = pts + clearance * d / np.linalg.norm(d, axis=1, keepdims=True)
        uv = project(cam, pts)
        assert np.all(uv >= (x0 - 1, y0 - 1)) and np.all(uv <= (x0 + w + 1, y0 + h + 1))
    # the straight robot touches the top of the region: its tip's surface must be inside too
    # (a wide output so that the height of the box is not padded)
    x0, y0, w, h = workspace_crop(cam, Workspace(L, clearance, max_bend), (1024, 128), margin=0.0)
    tip = np.array([[0, 0, L + clearance], [clearance, 0, L], [-clearance, 0, L], [0, clearance, L]])
    uv = project(cam, tip)
    assert np.all(uv >= (x0 - 0.5, y0 - 0.5)) and np.all(uv <= (x0 + w + 0.5, y0 + h + 0.5))


def test_bend_limit_gives_a_tighter_crop_and_the_box_slides_into_the_image():
    cam = camera(distance=0.6)
    full = workspace_crop(cam, Workspace(0.1, 0.007), (256, 256))
    tight = workspace_crop(cam, Workspace(0.1, 0.007, 120.0), (256, 256))
    assert tight[2] < full[2]
    for x0, y0, w, h in (full, tight):
        assert 0 <= x0 and x0 + w <= cam.width and 0 <= y0 and y0 + h <= cam.height
    wide = workspace_crop(cam, Workspace(0.1, 0.007), (320, 160))
    assert abs(wide[2] / wide[3] - 2.0) < 0.02


def test_impossible_crops_are_refused():
    cam = camera()
    behind = CameraModel(cam.width, cam.height, cam.K, cam.D, np.linalg.inv(base_T_camera(0.05, 0.05)))
    with pytest.raises(CropError, match="behind or at the camera"):
        workspace_crop(behind, Workspace(0.1), (64, 64))
    with pytest.raises(CropError, match="max bend"):
        workspace_crop(cam, Workspace(0.1, 0.0, 270.0), (64, 64))


def test_crop_resize_pads_outside_the_image_and_filters_inside():
    img = np.full((40, 60, 3), 200, np.uint8)
    out = crop_resize(img, (-10, -10, 30, 30), (30, 30))
    assert np.all(out[:10] == 0) and np.all(out[:, :10] == 0) and np.all(out[10:, 10:] == 200)
    y, x = np.mgrid[0:300, 0:300]
    smooth = np.repeat(((np.sin(x / 17.0) + np.cos(y / 23.0)) * 60 + 128).astype(np.uint8)[..., None], 3, 2)
    got = crop_resize(smooth, (0, 0, 300, 300), (128, 128)).astype(float)
    ref = cv2.resize(smooth, (128, 128), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(got - ref).max() <= 3
    assert crop_resize(smooth, (5, 5, 64, 64), (64, 64)).tobytes() == smooth[5:69, 5:69].tobytes()
