"""One frame in, five labelled markers out: detection -> depth -> identity -> QC."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from labeling import qc
from labeling.backproject import DepthParams, naive_points, sphere_centre
from labeling.calib import LabelCalibration, RobotGeometry
from labeling.detect import DetectParams, detect
from labeling.identity import IdentityParams, IdentityTracker
from tdcr.transforms import transform


@dataclass(frozen=True)
class LabelParams:
    detect: DetectParams = field(default_factory=DetectParams)
    depth: DepthParams = field(default_factory=DepthParams)
    identity: IdentityParams = field(default_factory=IdentityParams)
    qc: qc.QCParams = field(default_factory=qc.QCParams)
    smooth_half_window: int = 0       # frames each side; 0 = no smoothing

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class FrameLabel:
    timestamp: int
    frame_number: int
    points_base: np.ndarray           # K x 3, NaN where not valid
    points_camera: np.ndarray
    pixels: np.ndarray                # K x 2, NaN where missing
    radius_px: np.ndarray             # K
    valid: np.ndarray                 # K bool
    confidence: np.ndarray            # K float32
    flags: np.ndarray                 # K uint32
    naive_camera: np.ndarray          # K x 3 (baseline: one depth pixel at the blob mean)
    n_blobs: int = 0
    coverage: np.ndarray | None = None   # K: true-silhouette share of each marker's outline

    @property
    def frame_flags(self) -> int:
        return int(np.bitwise_or.reduce(self.flags)) if self.flags.size else 0


class FrameLabeller:
    """Stateful over one session (identity tracks, jump detector): feed frames in time order."""

    def __init__(self, cal: LabelCalibration, robot: RobotGeometry, params: LabelParams | None = None,
                 naive: bool = True):
        self.cal, self.robot = cal, robot
        self.naive = naive            # also compute the naive baseline point (benchmarks)
        self.p = params or LabelParams()
        self.K = len(robot.marker_s)
        self.s = np.asarray(robot.marker_s, dtype=float)
        self.camera_T_base = np.linalg.inv(cal.base_T_camera)
        cam = cal.camera
        # marker 0's pixel when the robot is straight; at the base it does not move at all
        p0 = transform(self.camera_T_base, np.array([[0.0, 0.0, self.s[0]]]))[0]
        base_uv = cam.project(p0[None])[0] if p0[2] > 0 else None
        gate = 0.0
        if base_uv is not None:
            gate = cam.f * (self.s[0] + 2 * robot.marker_radius) / p0[2] + 8.0
        self.tracker = IdentityTracker(self.s, self.p.identity, base_uv, gate)
        self.jumps = qc.JumpDetector(self.K, self.p.qc)
        self.radius_ratio: float | None = None   # fitted / expected size on unoccluded markers

    def label(self, t_ns: int, image: np.ndarray, order: str, depth_raw: np.ndarray,
              frame_number: int = 0) -> FrameLabel:
        cal, K, R = self.cal, self.K, self.robot.marker_radius
        cam = cal.camera
        if image.shape[:2] != (cam.height, cam.width) or depth_raw.shape != (cam.height, cam.width):
            from labeling.errors import LabelError
            raise LabelError(f"frame t={t_ns}: image {image.shape[:2]} / depth {depth_raw.shape} "
                             f"do not match the calibration's {cam.width}x{cam.height}")
        blobs = detect(image, cal.lut(order), cam, self.p.detect, None, self.radius_ratio,
                       (depth_raw, cal.depth_scale_m, cal.depth_bias_m), R)
        ratios = [b.tan_alpha / b.expected_tan for b in blobs
                  if b.expected_tan and not b.fixed_radius and b.coverage >= self.p.detect.min_coverage_free]
        ratios = [r for r in ratios if 0.8 < r < 1.1]
        if ratios:
            r = float(np.median(ratios))
            self.radius_ratio = r if self.radius_ratio is None else 0.8 * self.radius_ratio + 0.2 * r
        J = len(blobs)
        cam_pts = np.full((J, 3), np.nan)
        fits = []
        for j, b in enumerate(blobs):
            fit = sphere_centre(cam, depth_raw, cal.depth_scale_m, cal.depth_bias_m, b.xs, b.ys,
                                b.direction, b.tan_alpha, R, self.p.depth)
            fits.append(fit)
            if fit.ok:
                cam_pts[j] = b.direction * fit.range_m
        base_pts = transform(cal.base_T_camera, cam_pts) if J else np.zeros((0, 3))
        dist = np.linalg.norm(base_pts, axis=1) if J else np.zeros(0)
        uv = np.array([b.uv for b in blobs]).reshape(-1, 2)
        assign, uncertain = self.tracker.assign(t_ns, uv, dist)

        P_b = np.full((K, 3), np.nan)
        P_c = np.full((K, 3), np.nan)
        pix = np.full((K, 2), np.nan)
        rad = np.full(K, np.nan)
        naive = np.full((K, 3), np.nan)
        cov = np.zeros(K)
        dsig = np.full(K, np.nan)
        rms = np.full(K, np.nan)
        flags = np.zeros(K, dtype=np.uint32)
        valid = np.zeros(K, dtype=bool)
        for k in range(K):
            j = assign[k]
            if j < 0:
                flags[k] |= qc.MISSING
                continue
            b, fit = blobs[j], fits[j]
            pix[k] = b.uv
            rad[k] = b.tan_alpha * cam.f
            cov[k], rms[k] = b.coverage, b.fit_rms_px
            if b.coverage < self.p.qc.occluded_coverage:
                flags[k] |= qc.OCCLUDED
            if uncertain[k]:
                flags[k] |= qc.IDENTITY_UNCERTAIN
            if not fit.ok:
                flags[k] |= qc.DEPTH_INVALID
                continue
            if b.coverage < self.p.qc.min_valid_coverage:
                continue                     # OCCLUDED and too little outline to trust
            valid[k] = True
            P_c[k], P_b[k] = cam_pts[j], base_pts[j]
            dsig[k] = fit.sigma_m
        if self.naive:
            ks = [k for k in range(K) if assign[k] >= 0]
            if ks:
                naive[ks] = naive_points(cam, depth_raw, cal.depth_scale_m, cal.depth_bias_m,
                                         np.array([blobs[assign[k]].mean_uv for k in ks]))
        flags |= qc.workspace_flags(P_b, valid, self.s, self.p.qc)
        flags |= self.jumps(t_ns, P_b, valid)
        conf = qc.confidence(flags, cov, dsig, rms)
        return FrameLabel(int(t_ns), int(frame_number), P_b, P_c, pix, rad, valid, conf, flags,
                          naive, J, cov)
