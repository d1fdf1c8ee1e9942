"""Marker colour model, learnt from a few frames of the straight robot.

With the robot straight, the markers' positions in robot_base are known from the robot
description, so the calibrated camera (intrinsics + base_T_camera) says where each marker is in
the image: the inner disc of each projected bead gives marker pixels, everything well away from
all beads gives background pixels. The model is an HSV box (circular in hue) sized from robust
quantiles of the marker pixels; its separation figure is measured on the same frames, marker
pixels vs background pixels, and on each frame's blobs at the expected places.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from tdcr.calibration_file import CalibrationError, IntrinsicsCal, MarkerColourModel
from tdcr.transforms import transform

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MarkerConfig:
    inner_fraction: float = 0.6       # marker pixels: within this fraction of the projected radius
    outer_factor: float = 2.0         # background: beyond this many radii from every marker
    hue_halfwidths_deg: tuple[float, ...] = (5, 8, 11, 15, 20, 26, 34, 45)   # searched
    plateau: float = 0.03             # boxes scoring within this of the best are equally good
    min_tpr: float = 0.6              # refuse a model that finds fewer of the inner-disc pixels
                                      # (which include occluding disks and tendons) than this
    max_fpr: float = 0.001            # ... or flags more background pixels than this


def straight_marker_points(marker_s: Sequence[float]) -> np.ndarray:
    """Marker centres of the straight robot in robot_base: on the z axis at their arc lengths."""
    s = np.asarray(marker_s, dtype=float)
    return np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)


def project_markers(points_base: np.ndarray, marker_radius_m: float, intr: IntrinsicsCal,
                    camera_T_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres [K, 2] and apparent radii [K] (px) of spherical markers."""
    P = transform(camera_T_base, points_base)
    if np.any(P[:, 2] <= marker_radius_m):
        raise CalibrationError("markers: a marker is behind or at the camera; check base_T_camera")
    r_px = 0.5 * (intr.fx + intr.fy) * marker_radius_m / P[:, 2]
    return intr.to_intrinsics().project(P), r_px


def label_masks(shape: tuple[int, int], uv: np.ndarray, r_px: np.ndarray,
                config: MarkerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(marker pixels, background pixels) boolean masks for one frame."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    pos = np.zeros((h, w), bool)
    near = np.zeros((h, w), bool)
    for (u, v), r in zip(uv, r_px):
        d2 = (xx - u) ** 2 + (yy - v) ** 2
        pos |= d2 <= (config.inner_fraction * r) ** 2
        near |= d2 <= (config.outer_factor * r) ** 2
    return pos, ~near


def _hsv(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.asarray(rgb).astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)


def fit_marker_colours(frames: Sequence[np.ndarray], intr: IntrinsicsCal, camera_T_base: np.ndarray,
                       marker_s: Sequence[float], marker_radius_m: float,
                       config: MarkerConfig = MarkerConfig()) -> MarkerColourModel:
    """frames: RGB uint8 images of the straight robot (any background)."""
    if not frames:
        raise CalibrationError("markers: no frames")
    uv, r_px = project_markers(straight_marker_points(marker_s), marker_radius_m, intr, camera_T_base)
    if np.any(r_px < 1.5):
        raise CalibrationError(f"markers: beads appear only {r_px.min():.1f} px in radius; too far")
    hsv_frames = []
    pos_px, neg_px = [], []
    for i, f in enumerate(frames):
        if f.shape[:2] != (intr.height, intr.width):
            raise CalibrationError(f"markers: frame {i} is {f.shape[1]}x{f.shape[0]}, "
                                   f"intrinsics are {intr.width}x{intr.height}")
        hsv = _hsv(f)
        pos, neg = label_masks(f.shape[:2], uv, r_px, config)
        hsv_frames.append((hsv, pos, neg))
        pos_px.append(hsv[pos])
        neg_px.append(hsv[neg])
    P = np.concatenate(pos_px)
    N = np.concatenate(neg_px)
    if len(P) < 20:
        raise CalibrationError(f"markers: only {len(P)} marker pixels; markers outside the image?")
    # hue centre: circular mean of the more saturated half of the marker pixels (the inner discs
    # also hold whatever occludes a bead: disks, tendons; those are grey)
    sat_enough = P[:, 1] >= np.median(P[:, 1])
    ang = np.radians(P[sat_enough, 0])
    centre = float(np.degrees(np.arctan2(np.sin(ang).mean(), np.cos(ang).mean())) % 360.0)
    half, s_lo, v_lo = _search_box(P, N, centre, config)
    model = MarkerColourModel(hue_center_deg=centre, hue_halfwidth_deg=half, sat_min=s_lo,
                              sat_max=1.0, val_min=v_lo, val_max=1.0, n_markers=len(uv),
                              marker_diameter_m=2 * marker_radius_m, n_frames=len(frames))
    sep = separation(model, hsv_frames, uv, r_px)
    model = MarkerColourModel(**{**model.__dict__, "separation": sep})
    if sep["tpr"] < config.min_tpr or sep["fpr"] > config.max_fpr:
        raise CalibrationError(
            f"markers refused: the colour model finds {sep['tpr']:.1%} of marker pixels and flags "
            f"{sep['fpr']:.3%} of background pixels (need >= {config.min_tpr:.0%} and <= "
            f"{config.max_fpr:.2%}); the markers' colour is not distinct from the scene")
    return model


def _search_box(P: np.ndarray, N: np.ndarray, centre: float,
                config: MarkerConfig) -> tuple[float, float, float]:
    """The HSV box (hue half-width, min saturation, min value) that best separates marker from
    background pixels. Score: (true marker pixels - false background pixels) / marker pixels, so
    a stray background pixel costs as much as a missed marker pixel; counted through cumulative
    2D histograms, so the whole grid is cheap. The score is flat over a range of boxes (nothing
    lives between the markers' colour and the scene's), so of the boxes within `plateau` of the
    best the one in the middle of that range is taken: furthest from both failure edges."""
    def dh(x):
        return np.abs((x[:, 0] - centre + 180.0) % 360.0 - 180.0)

    dp, dn = dh(P), dh(N)
    edges = np.linspace(0.0, 1.0, 41)
    halves = np.asarray(config.hue_halfwidths_deg, float)
    scores = []
    for half in halves:
        hp, _, _ = np.histogram2d(P[dp <= half, 1], P[dp <= half, 2], bins=(edges, edges))
        hn, _, _ = np.histogram2d(N[dn <= half, 1], N[dn <= half, 2], bins=(edges, edges))
        cp = hp[::-1, ::-1].cumsum(0).cumsum(1)[::-1, ::-1]     # counts with s >= e_i, v >= e_j
        cn = hn[::-1, ::-1].cumsum(0).cumsum(1)[::-1, ::-1]
        scores.append((cp - cn) / len(P))
    S = np.stack(scores)                                      # [hue, sat, val]
    ok = S >= S.max() - config.plateau
    k = int(np.median(np.flatnonzero(ok.any(axis=(1, 2)))))
    i = int(np.median(np.flatnonzero(ok[k].any(axis=1))))
    j = int(np.median(np.flatnonzero(ok[k, i])) if ok[k, i].any() else np.argmax(S[k, i]))
    return float(halves[k]), float(edges[i]), float(edges[j])


def separation(model: MarkerColourModel, hsv_frames, uv: np.ndarray, r_px: np.ndarray) -> dict:
    """How well the model separates markers from background on labelled frames."""
    tp = fn = fp = tn = 0
    found = 0
    total = 0
    for hsv, pos, neg in hsv_frames:
        m = model.mask_hsv(hsv)
        tp += int((m & pos).sum())
        fn += int((~m & pos).sum())
        fp += int((m & neg).sum())
        tn += int((~m & neg).sum())
        n, labels, stats, cents = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
        for (u, v), r in zip(uv, r_px):
            total += 1
            if n > 1:
                d = np.hypot(cents[1:, 0] - u, cents[1:, 1] - v)
                if d.min() < r:          # a blob centred on the bead (partly hidden ones shift)
                    found += 1
    tpr = tp / max(tp + fn, 1)
    fpr = fp / max(fp + tn, 1)
    return {"tpr": tpr, "fpr": fpr, "precision": tp / max(tp + fp, 1),
            "markers_found": found / max(total, 1), "n_marker_px": tp + fn,
            "n_background_px": fp + tn}
