"""Offline estimation of a recorded session: every frame in time order, the same causal history.

Frames are taken in time order; before a frame is estimated, only the frame states up to and
including it have entered the history (no look-ahead), exactly as on the rig. Frames the model's
dataset would not have made a sample of for lack of history (session start, a dropped frame, an
excluded sync flag) get no estimate. The sidecar is written atomically; an interrupted run
leaves none.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from training.runs import now_iso, sha256_file
from tdcr.recording import is_sidecar

from .history import FrameHistory
from .loop import LiveStats
from .errors import EstimateError
from .model import Model, robot_from_json
from .shape import ShapeFit
from .sidecar import Estimate, EstimateWriter, estimate_path
from .source import iter_colour, read_session

log = logging.getLogger(__name__)


def _progress(total: int, enabled: bool, desc: str):
    from tdcr.progress import bar
    return bar(total=total, enabled=enabled, desc=desc, unit="frame", leave=False)


def estimate_recording(recording: str | Path, model: Model, out: str | Path | None = None, *,
                       allow_mismatch: bool = False, overwrite: bool = False, progress: bool = True) -> dict:
    """Write `<session>.estimate.mcap` for one recording; returns a summary dict."""
    recording = Path(recording)
    if is_sidecar(recording):
        raise EstimateError(f"{recording}: is a sidecar, not a raw recording")
    out = Path(out) if out is not None else estimate_path(recording)
    if out.exists() and not overwrite:
        raise EstimateError(f"{out}: exists (use --overwrite to replace it)")
    sess = read_session(recording)
    where = str(recording)
    matches = model.check_session(sess.calibration_id, sess.rig_id, allow_mismatch, where)
    robot = robot_from_json(sess.robot_json, where)
    preprocess = model.preprocessor(matches, sess.calibration_id, sess.camera, robot)
    shape = ShapeFit.for_robot(robot, model.markers, where)
    model.predictor.reset()

    frames = sess.frames
    by_time = {f.t_ns: i for i, f in enumerate(frames)}
    history = FrameHistory(model.policy)
    stats = LiveStats()
    compute_s = 0.0
    next_frame = 0
    prev_full = False
    no_sync = 0
    last_t: int | None = None
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = EstimateWriter(out.parent, out.name)
    bar = _progress(len(frames), progress, recording.name)
    wall0 = time.perf_counter()
    try:
        for t, rgb in iter_colour(recording):
            if last_t is not None and t <= last_t:
                raise EstimateError(f"{recording}: /camera/color at {t} ns is not after the previous image "
                                    f"({last_t} ns); the file is not in time order")
            last_t = t
            # every frame state up to this image enters the history, none after it
            while next_frame < len(frames) and frames[next_frame].t_ns <= t:
                f = frames[next_frame]
                reason = history.push(f.t_ns, f.frame_number, f.q, f.flags)
                if reason is not None and prev_full:
                    stats.gaps += 1
                prev_full = history.full
                next_frame += 1
            i = by_time.get(t)
            if i is None:
                no_sync += 1
                continue
            stats.frames += 1
            if bar is not None:
                bar.update(1)
            window = history.window() if i == next_frame - 1 else None
            if window is None:
                stats.no_history += 1
                continue
            hist, _, wflags = window
            c0 = time.perf_counter()
            points = model.predict(hist, preprocess(rgb))
            control, curve = shape(points)
            dt = time.perf_counter() - c0
            compute_s += dt
            est = Estimate(t, frames[i].frame_number, model.markers, points, control, curve, shape.curve_s,
                           0, int(dt * 1e9), 0, wflags)
            writer.write(est, model.name)
            stats.estimates += 1
            stats.latency_ns.append(est.latency_ns)
            truth = sess.truth.get(t)
            if truth is not None and max(model.markers) <= len(truth):
                tp = truth[[m - 1 for m in model.markers]]
                stats.truth_sq_m2.append(float(np.mean(np.sum((points - tp) ** 2, axis=1))))
        wall = time.perf_counter() - wall0
        summary = {
            "recording": str(recording), "sidecar": str(out), "model": model.name, "run": str(model.run_dir),
            "frames": stats.frames, "estimates": stats.estimates, "frames_without_history": stats.no_history,
            "history_restarts": stats.gaps, "images_without_frame_sync": no_sync,
            "frames_per_s": stats.estimates / wall if wall > 0 else 0.0,
            "compute_ms_mean": compute_s / stats.estimates * 1e3 if stats.estimates else None,
            "rmse_truth_mm": (float(np.sqrt(np.mean(stats.truth_sq_m2)) * 1e3) if stats.truth_sq_m2 else None),
            "truncated_recording": sess.truncated,
        }
        writer.metadata("estimate", {
            "mode": "offline", "model": model.name, "run": str(model.run_dir),
            "run_json_sha256": sha256_file(model.run_dir / "run.json"),
            "source": recording.name, "source_sha256": sha256_file(recording),
            "source_bytes": str(recording.stat().st_size), "calibration_id": sess.calibration_id,
            "rig_id": sess.rig_id, "calibration_matches": str(matches), "markers": model.markers,
            "history_T": str(model.policy.length), "frames": str(stats.frames),
            "estimates": str(stats.estimates), "skipped_frames": "0", "history_restarts": str(stats.gaps),
            "created": now_iso(),
        })
        writer.close(out)
    except BaseException:
        writer.abort()
        raise
    finally:
        if bar is not None:
            bar.close()
    log.info("%s: %d estimates of %d frames (%.1f frames/s) -> %s", recording.name, stats.estimates,
             stats.frames, summary["frames_per_s"], out)
    return summary
