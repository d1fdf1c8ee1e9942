"""A picture of the simulated rig for a person: colour with the true markers, and the depth map.

Left: the colour image as the D435 would deliver it, with the true backbone (cyan) and the true
marker centres (green circle: visible, red: occluded, with the visible fraction). Right: the
aligned depth as a colour map (invalid pixels black), with its range.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from sim.checks import bend_to_q
from sim.world import Observation, SimWorld, WorldConfig, with_load
from tdcr.transforms import transform


def _text(img: np.ndarray, s: str, org, scale=0.45, color=(255, 255, 255)) -> None:
    (w, h), base = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = int(org[0]), int(org[1])
    sub = img[max(y - h - 3, 0):y + base + 1, max(x - 2, 0):x + w + 2]
    sub[:] = (sub * 0.35).astype(np.uint8)
    cv2.putText(img, s, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def depth_colormap(depth: np.ndarray, unit_m: float, z_range: tuple[float, float] | None = None) -> tuple[np.ndarray, tuple[float, float]]:
    """uint16 depth -> RGB turbo map (near = red), invalid black; returns the range used (m)."""
    z = depth.astype(np.float32) * unit_m
    ok = depth > 0
    if z_range is None:
        if ok.any():
            lo, hi = np.percentile(z[ok], [1, 99])
        else:
            lo, hi = 0.2, 1.0
        z_range = (float(lo), float(max(hi, lo + 0.05)))
    lo, hi = z_range
    x = np.clip((hi - z) / (hi - lo), 0, 1)
    bgr = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = bgr[:, :, ::-1].copy()
    rgb[~ok] = 0
    return rgb, z_range


def compose(obs: Observation, world: SimWorld) -> np.ndarray:
    """The side-by-side preview image (RGB uint8) of one observation."""
    cam = world.camera
    tr = obs.truth
    left = obs.color.copy()
    bb_cam = transform(world.camera_T_base, tr.backbone_base)
    line = cam.project(bb_cam)
    cv2.polylines(left, [np.round(line * 16).astype(np.int32)], False, (0, 230, 255), 1, cv2.LINE_AA, shift=4)
    r_px = cam.fx * world.robot.marker_radius / np.maximum(tr.backbone_at_markers_camera[:, 2], 1e-3)
    for k, (uv, vis, frac) in enumerate(zip(tr.marker_pixels, tr.marker_visible, tr.marker_visible_fraction)):
        if not np.all(np.isfinite(uv)):
            continue
        col = (60, 255, 60) if vis else (255, 60, 60)
        c = tuple(int(round(x * 16)) for x in uv)
        cv2.circle(left, c, int(round((r_px[k] + 2) * 16)), col, 1, cv2.LINE_AA, shift=4)
        cv2.drawMarker(left, tuple(int(round(x)) for x in uv), col, cv2.MARKER_CROSS, 5, 1)
        _text(left, f"{k} {frac:.0%}", (int(uv[0] + r_px[k] + 5), int(uv[1] + 4)), 0.4, col)
    q = tr.q_motor * 1e3
    _text(left, f"colour  load={tr.load}  q_motor=[{', '.join(f'{x:+.2f}' for x in q)}] mm", (8, 18))
    _text(left, f"t={tr.timestamp} ns   markers visible {int(np.sum(tr.marker_visible))}/{len(tr.marker_visible)}",
          (8, 36))
    right, (lo, hi) = depth_colormap(obs.depth, cam.depth_unit_m)
    _text(right, f"aligned depth  {lo:.3f} m (red) .. {hi:.3f} m (blue), black = invalid", (8, 18))
    _text(right, f"unit {cam.depth_unit_m * 1e3:g} mm   valid {np.mean(obs.depth > 0):.0%}", (8, 36))
    gap = np.full((left.shape[0], 6, 3), 255, np.uint8)
    return np.concatenate([left, gap, right], axis=1)


def render_preview(load: str = "fe1", bend_deg: float = 40.0, direction_deg: float = 30.0,
                   q_motor=None, config: WorldConfig | None = None, t_ns: int = 0) -> tuple[np.ndarray, Observation, SimWorld]:
    """Preview of the rig in one load condition at a constant-curvature-style bend."""
    cfg = with_load(config or WorldConfig(), load)
    world = SimWorld(cfg)
    q = bend_to_q(world.robot, np.radians(bend_deg), np.radians(direction_deg)) if q_motor is None \
        else np.asarray(q_motor, float)
    obs = world.snapshot(q, t_ns=t_ns)
    return compose(obs, world), obs, world


def save_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write an RGB image atomically (tmp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix or '.png'}")
    if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write image {tmp}")
    os.replace(tmp, path)
    return path
