"""The live Rerun view of the estimates: the frame with the projected curve, the 3D curve in
robot_base, and on the simulated rig the true backbone and the live error.

Entity paths are those `tdcr view` uses for a recording (`camera/color`, `world/...`,
`plots/...`), so the same blueprint lays out both; the estimate adds `camera/color/estimate`,
`world/estimate/{points,curve,control}`, `plots/estimate_error/rmse_mm`, `plots/estimate/*`.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from .loop import LiveFrame, truth_points
from .sidecar import Estimate

log = logging.getLogger(__name__)

EST = (0, 170, 255)
TRUTH = (255, 200, 0)


def project(K: np.ndarray, D: np.ndarray | None, camera_T_base: np.ndarray, points: np.ndarray) -> np.ndarray:
    """robot_base points [N, 3] -> pixels [N, 2] (NaN for points at or behind the camera)."""
    import cv2

    pc = points @ camera_T_base[:3, :3].T + camera_T_base[:3, 3]
    out = np.full((len(points), 2), np.nan)
    ok = pc[:, 2] > 1e-3
    if ok.any():
        d = None if D is None or not np.asarray(D).size else np.asarray(D, float)
        uv, _ = cv2.projectPoints(pc[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, float), d)
        out[ok] = uv.reshape(-1, 2)
    return out


def log_estimate(rr: Any, est: Estimate, camera: tuple | None = None, truth_markers: np.ndarray | None = None,
                 prefix: str = "") -> float | None:
    """Log one estimate at the current Rerun time; returns the error vs truth (mm) if known."""
    p = (lambda path: f"{prefix}{path}")
    rr.log(p("world/estimate/points"), rr.Points3D(est.points, radii=0.0018, colors=EST))
    rr.log(p("world/estimate/curve"), rr.LineStrips3D([est.curve], colors=EST, radii=0.0007))
    rr.log(p("world/estimate/control"), rr.Points3D(est.control, radii=0.0008, colors=(120, 120, 255)))
    if camera is not None:
        K, D, cTb = camera
        uv = project(K, D, cTb, est.curve)
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) >= 2:
            rr.log(p("camera/color/estimate/curve"), rr.LineStrips2D([uv], colors=EST, radii=1.5))
        pts = project(K, D, cTb, est.points)
        ok = np.isfinite(pts).all(axis=1)
        rr.log(p("camera/color/estimate/points"),
               rr.Points2D(pts[ok], radii=4.0, colors=EST, labels=[f"m{m}" for m, o in zip(est.markers, ok) if o]))
    rr.log(p("plots/estimate/latency_ms"), rr.Scalars(est.latency_ns / 1e6))
    if est.skipped_before:
        rr.log(p("plots/estimate/skipped"), rr.Scalars(float(est.skipped_before)))
    if truth_markers is not None and truth_markers.shape == est.points.shape:
        err = float(np.sqrt(np.mean(np.sum((est.points - truth_markers) ** 2, axis=1))) * 1e3)
        rr.log(p("plots/estimate_error/rmse_mm"), rr.Scalars(err))
        return err
    return None


class LiveView:
    """A sink of LiveEstimator that logs the frame, the estimate and (simulated rig) the truth."""

    def __init__(self, mode: str = "spawn", save: str | None = None, camera: tuple | None = None,
                 jpeg_quality: int = 75) -> None:
        import rerun as rr

        self.rr = rr
        self.camera = camera
        self.jpeg_quality = jpeg_quality
        self.rec = rr.RecordingStream("tdcr-estimate", make_default=True, make_thread_default=False)
        blueprint = _blueprint()
        if save:
            self.rec.save(save, default_blueprint=blueprint)
        elif mode == "spawn":
            self.rec.spawn(default_blueprint=blueprint)
        elif mode == "web":
            uri = self.rec.serve_grpc(default_blueprint=blueprint)
            rr.serve_web_viewer(open_browser=False, connect_to=uri)
            log.info("web viewer: %s", uri)
        self._static_done = False

    def _static(self) -> None:
        rr = self.rr
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True, recording=self.rec)
        if self.camera is not None:
            K, _, cTb = self.camera
            bTc = np.linalg.inv(cTb)
            rr.log("world/camera", rr.Transform3D(translation=bTc[:3, 3], mat3x3=bTc[:3, :3]), static=True,
                   recording=self.rec)
        self._static_done = True

    def __call__(self, est: Estimate, frame: LiveFrame) -> None:
        rr = self.rr
        with _bound(rr, self.rec):
            if not self._static_done:
                self._static()
            rr.set_time("host_time", timestamp=np.datetime64(int(est.t_ns), "ns"))
            rr.set_time("frame", sequence=int(est.frame_number))
            rr.log("camera/color", rr.Image(frame.rgb).compress(jpeg_quality=self.jpeg_quality))
            truth = truth_points(frame.truth, est.markers)
            if frame.truth is not None and len(frame.truth.backbone_base):
                rr.log("world/truth/backbone", rr.LineStrips3D(
                    [np.asarray(frame.truth.backbone_base, float).reshape(-1, 3)], colors=TRUTH, radii=0.0005))
                rr.log("world/truth/markers", rr.Points3D(truth, radii=0.0015, colors=TRUTH))
            log_estimate(rr, est, self.camera, truth)

    def event(self, level: str, name: str, text: str) -> None:
        """Gaps and skipped frames as log lines in the view."""
        lv = {"error": "ERROR", "warning": "WARN"}.get(level, "INFO")
        self.rr.log("events", self.rr.TextLog(f"[{name}] {text}", level=lv), recording=self.rec)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()          # an .rrd file is complete from here on


class _bound:
    """Log into one stream from the estimate thread without making it the global default."""

    def __init__(self, rr: Any, rec: Any) -> None:
        self.rr, self.rec, self.prev = rr, rec, None

    def __enter__(self) -> None:
        self.prev = self.rr.set_thread_local_data_recording(self.rec)

    def __exit__(self, *exc: Any) -> None:
        self.rr.set_thread_local_data_recording(self.prev)


def _blueprint() -> Any:
    import rerun.blueprint as rrb

    eye = rrb.EyeControls3D(position=[0.13, -0.13, 0.11], look_target=[0.0, 0.0, 0.05], eye_up=[0.0, 0.0, 1.0])
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial2DView(name="colour + estimate", origin="camera/color"),
        rrb.Spatial3DView(name="robot_base", origin="world", eye_controls=eye),
        rrb.Vertical(rrb.TimeSeriesView(name="error vs truth (mm)", origin="plots/estimate_error"),
                     rrb.TimeSeriesView(name="latency (ms), skipped", origin="plots/estimate"),
                     rrb.TextLogView(name="gaps, skipped frames", origin="events")),
        column_shares=[2, 3, 2]), rrb.TimePanel(state="collapsed"))
