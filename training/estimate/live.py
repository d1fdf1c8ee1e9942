"""`tdcr estimate --rig`: the rig opened as `tdcr capture` opens it, estimates at camera rate.

The session is a capture session (the same drivers, clock sync and frame sync as `tdcr capture`,
the simulated rig too) with the estimator on its per-frame hook. Training sits beside capture in
the stages layer and does not import it: the caller (the CLI, the benchmark) passes `open_rig`,
which turns the session settings (`LiveConfig.session_settings`, capture.daemon.SessionConfig's
fields) into the unopened rig and the function that records its session
(capture.daemon.open_session). With
`--record` the recording goes to `--out` and the estimates beside it as `<session>.estimate.mcap`;
without, the capture writes into a temporary folder that is removed at the end. Ctrl-C ends the
session cleanly: the recording is finished by the daemon, the sidecar with what was estimated.
"""

from __future__ import annotations

import logging
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from training.runs import now_iso, sha256_file

from .loop import LiveEstimator, LiveFrame
from .errors import EstimateError
from .model import Model, robot_from_json
from .shape import ShapeFit
from .sidecar import EstimateWriter, estimate_path

log = logging.getLogger(__name__)


@dataclass
class LiveConfig:
    rig: str = "fake"
    program: str = "programs/cycles.yaml"
    load: str = "free"
    duration_s: float | None = None
    record: bool = False
    out_dir: str = "recordings"
    session_name: str | None = None
    fps: int = 30
    fast: bool = False
    seed: int = 0
    calibration: str | None = None        # calibration.json (default: the rig's; fake rig: the sim's truth)
    render_process: bool = True           # fake rig: render in a child process, not beside the model
    allow_mismatch: bool = False
    viewer: str = "spawn"                 # spawn | web | none
    save_rrd: str | None = None
    status: bool = True
    status_interval_s: float = 1.0


def _camera_of(rig: Any) -> Any:
    """The opened rig's camera as training.export_crop.CameraModel (for a recomputed crop)."""
    from training.export_crop import CameraModel

    intr = rig.intrinsics()
    if rig.base_T_camera is None:
        raise EstimateError(f"rig {rig.rig_id}: no extrinsics (base_T_camera): cannot compute the crop")
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1]], float)
    D = np.asarray(getattr(intr, "coeffs", ()) or (), float)
    return CameraModel(int(intr.width), int(intr.height), K, D, np.linalg.inv(np.asarray(rig.base_T_camera, float)))


class StatusLine:
    """One line a second on a terminal (rewritten in place), one every ten seconds otherwise."""

    def __init__(self, est: LiveEstimator, interval_s: float, enabled: bool) -> None:
        self.est, self.enabled = est, enabled
        self.tty = sys.stderr.isatty()
        self.interval = interval_s if self.tty else max(10.0, interval_s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="estimate-status", daemon=True)

    def start(self) -> None:
        if self.enabled:
            self._thread.start()

    def line(self, dt: float, prev: int) -> str:
        st = self.est.stats
        lat = np.array(st.latency_ns[-60:], float) * 1e-6
        rmse = (f", err {np.sqrt(np.mean(st.truth_sq_m2[-60:])) * 1e3:.1f} mm" if st.truth_sq_m2 else "")
        p95 = f"{np.percentile(lat, 95):.0f}" if lat.size else "-"
        return (f"estimate {(st.estimates - prev) / dt:5.1f} Hz, {st.estimates} done, {st.skipped} skipped, "
                f"{st.gaps} gaps, latency p95 {p95} ms{rmse}")

    def _run(self) -> None:
        prev, t0 = 0, time.monotonic()
        while not self._stop.wait(self.interval):
            now = time.monotonic()
            text = self.line(now - t0, prev)
            prev, t0 = self.est.stats.estimates, now
            sys.stderr.write(("\r" + text + "   ") if self.tty else text + "\n")
            sys.stderr.flush()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
            if self.tty:
                sys.stderr.write("\n")


# open_rig(session settings) -> (rig, record): the rig (rig_id, calibration_id, robot, clock,
# intrinsics(), base_T_camera) and record(on_frame) -> the capture's session summary (path,
# stop_reason, frames, dropped_frames, duration_s); on_frame(frame, frame_sync, sim_truth, event)
OpenRig = Callable[[dict], tuple[Any, Callable[[Callable], Any]]]


def session_settings(cfg: LiveConfig, folder: Path) -> dict:
    """The capture session's settings (capture.daemon.SessionConfig fields) for a live run."""
    return {"rig": cfg.rig, "program": cfg.program, "load": cfg.load, "out_dir": str(folder),
            "duration_s": cfg.duration_s, "session_name": cfg.session_name, "fps": cfg.fps, "fast": cfg.fast,
            "seed": cfg.seed, "status": False, "calibration": cfg.calibration,
            "min_free_mb": 1024.0 if cfg.record else 64.0, "render_process": cfg.render_process}


def run_live(cfg: LiveConfig, model: Model, open_rig: OpenRig, extra_sinks: list[Callable] | None = None) -> dict:
    """Run one live session; returns a summary (estimates, skipped, latency, live error)."""
    out = Path(cfg.out_dir)
    tmp_dir = None if cfg.record else Path(tempfile.mkdtemp(prefix="tdcr-estimate-"))
    folder = out if cfg.record else tmp_dir
    folder.mkdir(parents=True, exist_ok=True)
    try:
        rig, record = open_rig(session_settings(cfg, folder))
        where = f"rig {cfg.rig} ({rig.rig_id})"
        try:
            matches = model.check_session(rig.calibration_id, rig.rig_id, cfg.allow_mismatch, where)
            robot = robot_from_json(rig.robot, where)
            shape = ShapeFit.for_robot(robot, model.markers, where)
        except BaseException:
            rig.close()                   # built, never opened: its fakes' folders go too
            raise
        writer = EstimateWriter(folder, "live.estimate.mcap") if cfg.record else None
        view_holder: list[Any] = []

        def make_worker() -> Callable[[LiveFrame], tuple]:
            camera = None
            try:
                camera = _camera_of(rig)
            except Exception as exc:      # a rig without extrinsics: no projection, crop from the dataset
                log.info("no camera model for the view: %s", exc)
            preprocess = model.preprocessor(matches, rig.calibration_id, camera, robot)
            if view_holder:
                view_holder[0].camera = None if camera is None else (camera.K, camera.D, camera.camera_T_base)
            model.predictor.reset()

            def estimate(frame: LiveFrame) -> tuple:
                points = model.predict(frame.history, preprocess(frame.rgb))
                control, curve = shape(points)
                return points, control, curve, shape.curve_s
            return estimate

        sinks: list[Callable] = []
        if writer is not None:
            sinks.append(lambda est, frame: writer.write(est, model.name))
        if cfg.viewer != "none" or cfg.save_rrd:
            from .live_view import LiveView
            view = LiveView(cfg.viewer, cfg.save_rrd)
            view_holder.append(view)
            sinks.append(view)
        sinks += extra_sinks or []
        est = LiveEstimator(model.policy, model.markers, make_worker, rig.clock.now_ns, sinks)
        if view_holder:
            est.listeners.append(view_holder[0].event)
        status = StatusLine(est, cfg.status_interval_s, cfg.status)
        est.start()
        status.start()
        summary = None
        try:
            summary = record(est.on_capture_frame)
        finally:
            est.stop()
            status.stop()
            if view_holder:
                view_holder[0].close()
            if writer is not None:
                if summary is None:
                    # the capture failed: its recording (if any) is finished by the daemon; keep the
                    # estimates beside the newest recording of this folder
                    recs = sorted(folder.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
                    recs = [r for r in recs if not r.name.endswith((".labels.mcap", ".estimate.mcap"))]
                    target = estimate_path(recs[-1]) if recs else folder / f"live-{int(time.time())}.estimate.mcap"
                else:
                    target = estimate_path(summary.path)
                writer.metadata("estimate", {
                    "mode": "live", "model": model.name, "run": str(model.run_dir),
                    "run_json_sha256": sha256_file(model.run_dir / "run.json"),
                    "source": target.name.replace(".estimate.mcap", ".mcap"),
                    "calibration_id": rig.calibration_id, "rig_id": rig.rig_id,
                    "calibration_matches": str(matches), "markers": model.markers,
                    "history_T": str(model.policy.length), **{k: str(v) for k, v in est.stats.summary().items()},
                    "created": now_iso()})
                writer.close(target)
        if est.error is not None and est.stats.estimates == 0:
            raise EstimateError(f"live estimation failed: {est.error}") from est.error
        result = {"recording": summary.path if cfg.record else None,
                  "sidecar": str(estimate_path(summary.path)) if cfg.record else None,
                  "model": model.name, "stop_reason": summary.stop_reason, "capture_frames": summary.frames,
                  "capture_dropped": summary.dropped_frames, "duration_s": summary.duration_s,
                  **est.stats.summary()}
        return result
    finally:
        if tmp_dir is not None:
            shutil.rmtree(tmp_dir, ignore_errors=True)
