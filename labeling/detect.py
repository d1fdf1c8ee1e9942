"""Marker blobs -> sub-pixel viewing directions of the sphere centres.

Two passes keep the per-frame work small: a strided look-up of the colour table over the whole
frame finds candidate regions, then each region is segmented at full resolution. The centre comes
from the blob's outer contour, not its pixel mean, so a spacer disk or the loading wire cutting
into a marker moves the contour points it hides out of the fit instead of dragging the centre:
contour points are mapped through the undistorted ray table and fitted, in a gnomonic projection
about the current centre estimate, by a circle. A sphere's silhouette is a right circular cone
around the ray to its centre, so this fit returns the centre's ray directly; the off-axis
projected-ellipse centre bias of an image-plane fit never arises.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from labeling.camera import CameraModel
from labeling._fit import blob_depth, edge_rays, fit_cone, occluder_edges, refine_edges
from labeling.colour import apply_lut


@dataclass(frozen=True)
class DetectParams:
    stride: int = 2                 # coarse search subsampling
    min_coarse_px: int = 2          # coarse blob area (in strided pixels) worth a look
    min_area_px: int = 8            # full-resolution blob area to be a marker candidate
    pad_px: int = 6                 # ROI margin around a coarse blob
    close_px: int = 2               # closing radius: bridges the loading wire across a marker
    group_px: int = 3               # fragments closer than 2x this are one marker (disk cut)
    inner_tol_px: float = 0.9       # contour points this far inside the circle are occluder edges
    outer_tol_px: float = 1.6
    min_coverage_free: float = 0.75  # below this, fit the centre with the expected radius
    radius_tolerance: float = 0.12  # ... or when the free radius is off the expected by more
    edge_offset_px: float = 0.5     # boundary pixel centres lie about half a pixel inside the edge
    max_radius_ratio: float = 1.8   # blob radius vs expected: larger is not one marker
    # a blob larger than two overlapping markers, or longer than two side by side, is not a
    # marker (the loading mass is marker-coloured; a fixed-radius fit would hide its size)
    max_area_ratio: float = 2.2     # blob area vs the expected disc area
    max_extent_ratio: float = 4.4   # blob bounding-box side vs the expected radius
    occluder_probe_px: float = 2.0  # look this far outside a contour point for what borders it
    occluder_margin_m: float = 0.001  # nearer than the rim by this much: an occluder
    subpixel_edges: bool = True     # silhouette points at the chroma half-way crossing
    edge_reach_px: float = 3.5      # profile half-length across each boundary pixel
    edge_step_px: float = 0.5
    edge_min_contrast: float = 12.0  # chroma step (0..255) needed to place an edge


@dataclass
class Blob:
    direction: np.ndarray       # unit ray to the sphere centre, camera_color
    tan_alpha: float            # fitted silhouette half-angle (tangent), boundary-pixel level
    uv: np.ndarray              # distorted pixel of the centre ray
    mean_uv: np.ndarray         # blob pixel mean (the naive baseline's centroid)
    area: int
    coverage: float             # share of the circle's perimeter supported by contour inliers
    fit_rms_px: float
    fixed_radius: bool
    xs: np.ndarray              # full-resolution pixel coordinates of the blob's eroded interior
    ys: np.ndarray
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1
    expected_tan: float | None = None  # silhouette size expected from depth (None: not needed)


def _kernel(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def coarse_regions(rgb: np.ndarray, lut: np.ndarray, p: DetectParams) -> list[tuple[int, int, int, int]]:
    """Candidate ROIs (x0, y0, x1, y1), overlapping ones merged."""
    s = p.stride
    small = apply_lut(lut, rgb, s)
    # outer contours of a mostly empty mask are far cheaper than labelling every pixel
    cnts, _ = cv2.findContours(small, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    H, W = rgb.shape[:2]
    boxes = []
    for c in cnts:
        x, y, w, h = cv2.boundingRect(c)
        if (w * h < p.min_coarse_px
                or np.count_nonzero(small[y:y + h, x:x + w]) < p.min_coarse_px):
            continue
        boxes.append([max(x * s - p.pad_px, 0), max(y * s - p.pad_px, 0),
                      min((x + w) * s + p.pad_px, W), min((y + h) * s + p.pad_px, H)])
    merged = True
    while merged and len(boxes) > 1:
        merged = False
        out: list[list[int]] = []
        for b in boxes:
            for o in out:
                if b[0] < o[2] and o[0] < b[2] and b[1] < o[3] and o[1] < b[3]:
                    o[0], o[1] = min(o[0], b[0]), min(o[1], b[1])
                    o[2], o[3] = max(o[2], b[2]), max(o[3], b[3])
                    merged = True
                    break
            else:
                out.append(list(b))
        boxes = out
    return [tuple(b) for b in boxes]


def fit_sphere_silhouette(rays: np.ndarray, f: float, p: DetectParams,
                          expected_tan: float | None = None):
    """Robust cone fit to contour rays (Nx3 unit). Returns (direction, tan_alpha, coverage,
    rms_px, fixed) or None."""
    ok, d, tan_a, cov, rms, fixed = fit_cone(
        np.ascontiguousarray(rays, dtype=np.float64), float(f), p.inner_tol_px, p.outer_tol_px,
        -1.0 if expected_tan is None else float(expected_tan), p.min_coverage_free)
    if not ok:
        return None
    return d, float(tan_a), float(cov), float(rms), bool(fixed)


def _occluder_edges(cxp, cyp, depth, z_rim: float, p: DetectParams) -> np.ndarray:
    """Contour points whose outside neighbour is nearer than the sphere's rim: an occluder's
    edge, not the marker's silhouette (behind a true silhouette lies background, or a hole)."""
    raw, scale, bias = depth
    return occluder_edges(np.ascontiguousarray(cxp, np.int64), np.ascontiguousarray(cyp, np.int64),
                          raw, float(scale), float(bias), float(z_rim), p.occluder_probe_px,
                          p.occluder_margin_m)


def _edge_rays(cam: CameraModel, roi: np.ndarray, px: np.ndarray, py: np.ndarray,
               cx: float, cy: float, p: DetectParams, x0: int, y0: int) -> np.ndarray:
    """Unit rays through the sub-pixel silhouette points of boundary pixels (ROI coordinates
    in, camera rays out); pixels without a clear edge sit edge_offset_px outwards."""
    ox, oy, _ = refine_edges(roi, px.astype(np.float64), py.astype(np.float64), float(cx),
                             float(cy), p.edge_reach_px, p.edge_step_px, p.edge_min_contrast,
                             p.edge_offset_px)
    return edge_rays(cam.rays_xy, ox + x0, oy + y0)


def detect(rgb: np.ndarray, lut: np.ndarray, cam: CameraModel, p: DetectParams,
           expected_tan_fn=None, radius_ratio: float | None = None, depth=None,
           radius_m: float = 0.0) -> list[Blob]:
    """All marker-coloured blobs of a frame with their fitted centre rays.

    expected_tan_fn(xs, ys) -> tan(alpha) or None gives the expected silhouette size from depth,
    used when too little of the outline is visible to fit the radius too. radius_ratio: fitted
    over expected radius as seen on fully visible markers (the colour threshold decides where
    the outline lies); default: `edge_offset_px` inside the expected edge. depth: (raw depth,
    scale, bias) to tell occluder edges from silhouette (radius_m: the marker radius).
    """
    blobs: list[Blob] = []
    kern = _kernel(p.close_px) if p.close_px > 0 else None
    gkern = _kernel(p.group_px) if p.group_px > 0 else None
    erode_k = np.ones((3, 3), np.uint8)
    for x0, y0, x1, y1 in coarse_regions(rgb, lut, p):
        raw = apply_lut(lut, rgb[y0:y1, x0:x1])
        m = cv2.morphologyEx(raw, cv2.MORPH_CLOSE, kern) if kern is not None else raw
        # fragments of one marker (cut by a spacer disk, a tendon or the wire) form one group
        g = cv2.dilate(m, gkern) if gkern is not None else m
        n, labels, stats, _ = cv2.connectedComponentsWithStats(g, connectivity=8)
        for i in range(1, n):
            bx, by, bw, bh, _ = stats[i]
            sub = m[by:by + bh, bx:bx + bw] & (labels[by:by + bh, bx:bx + bw] == i).astype(np.uint8)
            area = int(sub.sum())
            if area < p.min_area_px:
                continue
            cnts, _ = cv2.findContours(cv2.copyMakeBorder(sub, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0),
                                       cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cnts = [c for c in cnts if len(c) >= 3]
            if not cnts:
                continue
            c = np.concatenate(cnts).reshape(-1, 2)
            cxp = c[:, 0] - 1 + bx + x0
            cyp = c[:, 1] - 1 + by + y0
            # depth pixels: the raw colour mask (not what closing bridged), one pixel in from the edge
            core = raw[by:by + bh, bx:bx + bw] & sub
            inner = cv2.erode(core, erode_k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
            if inner.sum() < 12:          # a small cap: erosion would leave too few pixels
                inner = core
            iy, ix = np.nonzero(inner)
            ix = ix + bx + x0
            iy = iy + by + y0
            mo = cv2.moments(sub, binaryImage=True)
            mean_uv = np.array([mo["m10"] / mo["m00"] + bx + x0, mo["m01"] / mo["m00"] + by + y0])
            exp_tan = exp_raw = None
            zmed = blob_depth(depth[0], iy, ix) if depth is not None and radius_m > 0 else 0.0
            if zmed > 0:
                zm = zmed * depth[1] - depth[2]            # front surface, metres
                occl = _occluder_edges(cxp, cyp, depth, zm + 0.8 * radius_m, p)
                if (~occl).sum() >= 6:
                    cxp, cyp = cxp[~occl], cyp[~occl]
                rz = float(cam.rays_unit[iy[iy.size // 2], ix[ix.size // 2], 2])
                rng = zm / rz + radius_m
                exp_raw = float(np.tan(np.arcsin(min(radius_m / max(rng, 1e-3), 0.5))))
            if p.subpixel_edges:
                rays = _edge_rays(cam, rgb[y0:y1, x0:x1], cxp - x0, cyp - y0, ix.mean() - x0,
                                  iy.mean() - y0, p, x0, y0)
            else:
                rays = cam.rays_unit[cyp, cxp].astype(np.float64)
            fit = fit_sphere_silhouette(rays, cam.f, p, None)
            if exp_raw is None and expected_tan_fn is not None and ix.size:
                exp_raw = expected_tan_fn(ix, iy)
            if exp_raw is not None:
                exp_tan = exp_raw * radius_ratio if radius_ratio else \
                    max(exp_raw - (0.0 if p.subpixel_edges else p.edge_offset_px) / cam.f, 1e-4)
                # a short outline, or one whose circle is not the marker's size: the straight
                # edges of an occluder are in the fit; use the known size instead
                if fit is None or fit[2] < p.min_coverage_free or \
                        abs(fit[1] / exp_tan - 1) > p.radius_tolerance:
                    fit = fit_sphere_silhouette(rays, cam.f, p, exp_tan)
            if fit is None:
                continue
            d, tan_a, cov, rms, fixed = fit
            if exp_tan is not None:
                r_px = exp_tan * cam.f
                if (tan_a > p.max_radius_ratio * exp_tan
                        or area > p.max_area_ratio * np.pi * r_px * r_px
                        or max(bw, bh) > p.max_extent_ratio * r_px):
                    continue
            blobs.append(Blob(d, tan_a, None, mean_uv, area, cov, rms, fixed, ix, iy,
                              (int(bx + x0), int(by + y0), int(bx + x0 + bw), int(by + y0 + bh)),
                              exp_raw if exp_tan is not None else None))
    if blobs:                           # one projection for the frame, not one a blob
        for b, uv in zip(blobs, cam.project(np.array([b.direction for b in blobs]))):
            b.uv = uv
    return blobs
