"""Turn a rig session (raw MCAP + optional labels sidecar) into Rerun entities.

Entity tree (what the default blueprint in `viewer.blueprint` lays out):
  camera/color           colour image (JPEG stays encoded: the viewer decodes lazily)
  camera/color/labels    2D marker labels, green = trusted, red = flagged
  camera/depth           aligned depth
  world                  robot_base frame (z up along the unbent backbone)
  world/camera           camera pose from the calibration + pinhole frustum
  world/labels/...       labelled marker points and the polyline through them
  world/truth/...        simulated rig only: true markers and true backbone
  world/estimate/...     shape estimates (`<session>.estimate.mcap`): points, Bezier curve
  camera/color/estimate  the estimated curve and points projected into the colour image
  plots/tendons/...      measured (and commanded) tendon displacements, mm
  plots/sync/...         tendon sync quality: the encoder bracket each frame's q is interpolated
                         in (ms), and on the simulated rig |q - true encoder q| (µm)
  plots/clock/...        camera clock model: a frame's arrival residual above the fitted line (µs);
                         latency jitter of the USB arrival, not an error of the frame time
  plots/label_error/...  per-marker 3D label error against the truth, mm
  plots/estimate_error   RMS error of the estimated markers against the truth, mm
  events                 drops, reconnects, faults as log lines
  session                session metadata
Timelines: `host_time` (every message) and `frame` (camera frame number, per-frame data).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr

from tdcr import messages as M
from tdcr.recording import Recording, RecordingError, codecs, iter_messages, sidecar_path

log = logging.getLogger(__name__)

_LOG_LEVELS = {0: "TRACE", 1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "CRITICAL"}
_OK = (40, 220, 90)
_BAD = (235, 60, 50)
_TRUTH = (255, 200, 0)
_EST = (0, 170, 255)


@dataclass
class ViewStats:
    path: Path
    frames: int = 0
    labelled_frames: int = 0
    tendon_samples: int = 0
    events: int = 0
    label_error_mm: list[float] = field(default_factory=list)
    estimated_frames: int = 0
    estimate_error_mm: list[float] = field(default_factory=list)
    notices: list[str] = field(default_factory=list)


def _pose_matrix(tf) -> np.ndarray:
    """parent_T_child of a /tf message; an unset (zero) rotation is the identity."""
    q = tf.rotation
    if not (q.x or q.y or q.z or q.w):
        T = np.eye(4)
        T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
        return T
    return codecs.transform_matrix(tf)


def _depth_scale(rec: Recording) -> float:
    """Metres per depth unit: session metadata first, then the attached calibration."""
    session = rec.session
    for key in ("depth_scale", "depth_unit_m", "depth_scale_m"):
        if key in session:
            return float(session[key])
    if "calibration.json" in rec.attachments:
        try:
            cal = json.loads(rec.attachments["calibration.json"])
        except ValueError:
            cal = {}
        depth = cal.get("depth", {}) if isinstance(cal, dict) else {}
        for key in ("depth_scale", "depth_scale_m", "depth_unit_m"):
            if key in depth:
                return float(depth[key])
    return 0.001


def _set_time(t_ns: int, frame: int | None = None) -> None:
    rr.set_time("host_time", timestamp=np.datetime64(int(t_ns), "ns"))
    if frame is not None:
        rr.set_time("frame", sequence=int(frame))


def _log_static_scene() -> None:
    rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    axis = 0.02
    rr.log("world/base_axes", rr.Arrows3D(vectors=np.eye(3) * axis, colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]),
           static=True)
    for i in range(4):
        rr.log(f"plots/tendons/q{i + 1}", rr.SeriesLines(names=f"q{i + 1} measured", widths=1.5), static=True)
        rr.log(f"plots/tendons/cmd{i + 1}", rr.SeriesLines(names=f"q{i + 1} command", widths=1.0), static=True)


class _Converter:
    def __init__(self, rec: Recording, prefix: str) -> None:
        self.rec = rec
        self.prefix = prefix
        self.stats = ViewStats(rec.path)
        self.depth_scale: float | None = None
        self.truth: dict[int, np.ndarray] = {}        # frame -> true backbone at markers [K,3]
        self.frame_at_time: dict[int, int] = {}       # frame timestamp -> frame number
        self.q_sync: dict[int, np.ndarray] = {}       # frame -> interpolated q [4], until its truth comes
        self.q_true: dict[int, np.ndarray] = {}       # frame -> true encoder q [4], until its sync comes
        self.tendon_t: list[int] = []
        self.tendon_q: list[list[float]] = []
        self.cmd_t: list[int] = []
        self.cmd_q: list[list[float]] = []
        self.K: np.ndarray | None = None
        self.D: np.ndarray | None = None
        self.camera_T_base: np.ndarray | None = None

    def p(self, path: str) -> str:
        return f"{self.prefix}{path}" if self.prefix else path

    def handle(self, msg) -> None:
        topic, t, pb = msg.topic, msg.log_time, msg.proto
        if topic == M.TOPIC_TENDON_STATE:
            self.tendon_t.append(int(pb.timestamp or t))
            self.tendon_q.append(list(pb.q))
            return
        if topic == M.TOPIC_TENDON_COMMAND:
            if len(pb.target) == 4:
                self.cmd_t.append(int(pb.timestamp or t))
                self.cmd_q.append(list(pb.target))
            return
        if topic == M.TOPIC_COLOR:
            frame = self.frame_at_time.get(t)
            _set_time(t, frame)
            if msg.schema.endswith("CompressedImage"):
                fmt = (pb.format or "jpeg").lower()
                media = "image/png" if "png" in fmt else "image/jpeg"
                rr.log(self.p("camera/color"), rr.EncodedImage(contents=pb.data, media_type=media))
            else:
                img = codecs.decode_color(pb, f"{self.rec.path}: /camera/color at {t}", "rgb")
                rr.log(self.p("camera/color"), rr.Image(img))
            self.stats.frames += 1
            return
        if topic == M.TOPIC_DEPTH:
            _set_time(t, self.frame_at_time.get(t))
            depth = codecs.decode_depth(pb, f"{self.rec.path}: /camera/depth at {t}")
            if self.depth_scale is None:
                self.depth_scale = _depth_scale(self.rec)
            rr.log(self.p("camera/depth"), rr.DepthImage(depth, meter=1.0 / self.depth_scale))
            return
        if topic == M.TOPIC_CAMERA_CALIBRATION:
            # the calibration is constant for a session: static, so it holds at every time
            K = np.array(pb.K, float).reshape(3, 3)
            self.K, self.D = K, np.array(pb.D, float)
            rr.log(self.p("world/camera"), rr.Pinhole(image_from_camera=K, resolution=[pb.width, pb.height],
                                                        camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.05),
                   static=True)
            return
        if topic == M.TOPIC_TF:
            T = _pose_matrix(pb)
            if pb.parent_frame_id == M.FRAME_CAMERA:    # given as base in camera: invert
                T = np.linalg.inv(T)
            self.camera_T_base = np.linalg.inv(T)
            rr.log(self.p("world/camera"), rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
            return
        if topic == M.TOPIC_FRAME_SYNC:
            self.frame_at_time[int(pb.timestamp)] = int(pb.frame_number)
            _set_time(pb.timestamp, pb.frame_number)
            rr.log(self.p("plots/clock/arrival_residual_us"), rr.Scalars(pb.sync_residual_ns / 1e3))
            if pb.after_ns > pb.before_ns:
                rr.log(self.p("plots/sync/encoder_bracket_ms"), rr.Scalars((pb.after_ns - pb.before_ns) / 1e6))
            self._sync_error(int(pb.frame_number), sync=np.array(pb.q, float))
            if pb.flags:
                rr.log(self.p("plots/sync/flags"), rr.Scalars(float(pb.flags)))
            return
        if topic == M.TOPIC_EVENTS:
            _set_time(t)
            level = _LOG_LEVELS.get(int(pb.level), "INFO")
            rr.log(self.p("events"), rr.TextLog(f"[{pb.name}] {pb.message}" if pb.name else pb.message, level=level))
            self.stats.events += 1
            return
        if topic == M.TOPIC_SIM_TRUTH:
            _set_time(pb.timestamp, pb.frame_number)
            markers = np.array(pb.backbone_at_markers_base, float).reshape(-1, 3)
            self.truth[int(pb.frame_number)] = markers
            if len(pb.q_motor):
                self._sync_error(int(pb.frame_number), true=np.array(pb.q_motor, float))
            rr.log(self.p("world/truth/markers"), rr.Points3D(markers, radii=0.0015, colors=_TRUTH))
            if len(pb.backbone_base):
                rr.log(self.p("world/truth/backbone"),
                       rr.LineStrips3D([np.array(pb.backbone_base, float).reshape(-1, 3)], colors=_TRUTH, radii=0.0005))
            return
        if topic == M.TOPIC_LABELS_3D:
            self._labels(pb)
            return
        if topic == M.TOPIC_LABELS_QC:
            return  # per-marker flags come with /labels/markers_3d (a curve, not an event per frame)
        if topic == M.TOPIC_ESTIMATE:
            self._estimate(pb)

    def _sync_error(self, frame: int, sync: np.ndarray | None = None, true: np.ndarray | None = None) -> None:
        """The frame's interpolated q against the simulator's true encoder q, once both have come."""
        if sync is not None:
            true = self.q_true.pop(frame, None)
            if true is None:
                self.q_sync[frame] = sync
                return
        else:
            sync = self.q_sync.pop(frame, None)
            if sync is None:
                self.q_true[frame] = true
                return
        if sync.shape == true.shape and sync.size:
            rr.log(self.p("plots/sync/q_error_vs_truth_um"), rr.Scalars(float(np.max(np.abs(sync - true))) * 1e6))

    def _labels(self, pb) -> None:
        _set_time(pb.timestamp, pb.frame_number)
        self.stats.labelled_frames += 1
        pts = np.array(pb.points_base, float).reshape(-1, 3)
        valid = np.array(pb.valid, bool) if len(pb.valid) else np.ones(len(pts), bool)
        flags = np.array(pb.flags, np.uint32) if len(pb.flags) else np.zeros(len(pts), np.uint32)
        rr.log(self.p("plots/qc/flagged_markers"), rr.Scalars(float(np.count_nonzero(flags))))
        colors = [(_OK if v and not f else _BAD) for v, f in zip(valid, flags)]
        names = [f"m{k + 1}" + (f" {','.join(M.flag_names(int(f), M.LABEL_FLAGS)).lower()}" if f else "")
                 for k, f in enumerate(flags)]
        if len(pb.pixels):
            px = np.array(pb.pixels, float).reshape(-1, 2)
            ok = np.isfinite(px).all(axis=1)
            rr.log(self.p("camera/color/labels"),
                   rr.Points2D(px[ok], radii=4.0, colors=[c for c, o in zip(colors, ok) if o],
                               labels=[n for n, o in zip(names, ok) if o]))
        good = valid & np.isfinite(pts).all(axis=1)
        rr.log(self.p("world/labels/markers"), rr.Points3D(pts[good], radii=0.0018,
                                                          colors=[c for c, g in zip(colors, good) if g]))
        if good.sum() >= 2:
            rr.log(self.p("world/labels/polyline"), rr.LineStrips3D([pts[good]], colors=_OK, radii=0.0006))
        truth = self.truth.get(int(pb.frame_number))
        if truth is not None and len(truth) == len(pts):
            err = np.linalg.norm(pts - truth, axis=1) * 1e3
            for k in range(len(pts)):
                if good[k]:
                    rr.log(self.p(f"plots/label_error/m{k + 1}"), rr.Scalars(float(err[k])))
                    self.stats.label_error_mm.append(float(err[k]))

    def _project(self, pts: np.ndarray) -> np.ndarray:
        import cv2

        pc = pts @ self.camera_T_base[:3, :3].T + self.camera_T_base[:3, 3]
        pc = pc[pc[:, 2] > 1e-3]
        if not len(pc):
            return np.zeros((0, 2))
        D = self.D if self.D is not None and self.D.size else None
        uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, D)
        return uv.reshape(-1, 2)

    def _estimate(self, pb) -> None:
        _set_time(pb.timestamp, pb.frame_number)
        self.stats.estimated_frames += 1
        pts = np.array(pb.points_base, float).reshape(-1, 3)
        curve = np.array(pb.curve_base, float).reshape(-1, 3)
        rr.log(self.p("world/estimate/points"), rr.Points3D(pts, radii=0.0018, colors=_EST))
        if len(curve) >= 2:
            rr.log(self.p("world/estimate/curve"), rr.LineStrips3D([curve], colors=_EST, radii=0.0007))
        if self.K is not None and self.camera_T_base is not None:
            if len(curve) >= 2:
                rr.log(self.p("camera/color/estimate/curve"), rr.LineStrips2D([self._project(curve)], colors=_EST,
                                                                              radii=1.5))
            rr.log(self.p("camera/color/estimate/points"), rr.Points2D(self._project(pts), radii=4.0, colors=_EST))
        if pb.latency_ns:
            rr.log(self.p("plots/estimate/latency_ms"), rr.Scalars(pb.latency_ns / 1e6))
        truth = self.truth.get(int(pb.frame_number))
        markers = [int(m) for m in pb.markers] or list(range(1, len(pts) + 1))
        if truth is not None and max(markers) <= len(truth):
            err = float(np.sqrt(np.mean(np.sum((pts - truth[[m - 1 for m in markers]]) ** 2, axis=1))) * 1e3)
            rr.log(self.p("plots/estimate_error/rmse_mm"), rr.Scalars(err))
            self.stats.estimate_error_mm.append(err)

    def flush_series(self) -> None:
        """Tendon curves as columns: one call for thousands of 500 Hz samples. Each sample is
        also on the frame timeline, at the frame shown when it was taken (the last frame at or
        before it; the first frame for samples before it), so scrubbing frames moves the curves."""
        frame_t = np.array(sorted(self.frame_at_time), dtype=np.int64)
        frame_n = np.array([self.frame_at_time[t] for t in frame_t], dtype=np.int64)
        for name, ts, qs in (("q", self.tendon_t, self.tendon_q), ("cmd", self.cmd_t, self.cmd_q)):
            if not ts:
                continue
            t_ns = np.array(ts, dtype=np.int64)
            indexes = [rr.TimeColumn("host_time", timestamp=t_ns.astype("datetime64[ns]"))]
            if len(frame_t):
                k = np.clip(np.searchsorted(frame_t, t_ns, side="right") - 1, 0, len(frame_t) - 1)
                indexes.append(rr.TimeColumn("frame", sequence=frame_n[k]))
            q = np.array(qs, float) * 1e3
            for i in range(min(4, q.shape[1])):
                rr.send_columns(self.p(f"plots/tendons/{name}{i + 1}"), indexes=indexes,
                                columns=rr.Scalars.columns(scalars=q[:, i]))
        self.stats.tendon_samples = len(self.tendon_t)


# topics that describe the whole session: kept whatever time window is asked for
_SESSION_TOPICS = (M.TOPIC_CAMERA_CALIBRATION, M.TOPIC_TF)


def estimate_sidecar_path(path: str | Path) -> Path:
    """`x.mcap` -> `x.estimate.mcap` (written by `tdcr estimate`)."""
    p = Path(path)
    return p.with_name(p.name[: -len(".mcap")] + ".estimate.mcap")


def log_session(path: str | Path, labels: str | Path | None = None, prefix: str = "",
                start_s: float = 0.0, end_s: float | None = None) -> ViewStats:
    """Log one session (and its sidecars if present: labels, estimates) into the current Rerun recording.

    `start_s`/`end_s` (seconds from the first camera frame) keep a window of a long session.
    """
    path = Path(path)
    rec = Recording(path)
    conv = _Converter(rec, prefix)
    _log_static_scene()
    window: list[int | None] = [None, None]

    def keep(msg) -> bool:
        if window[0] is None:
            t0 = msg.log_time
            window[0] = t0 + int(start_s * 1e9)
            window[1] = None if end_s is None else t0 + int(end_s * 1e9)
        if msg.topic in _SESSION_TOPICS:
            return True
        return msg.log_time >= window[0] and (window[1] is None or msg.log_time <= window[1])

    # pass 1: the small per-frame topics, so images in pass 2 land on the frame timeline whatever
    # order the writer's threads put them in the file
    first = (M.TOPIC_FRAME_SYNC, M.TOPIC_SIM_TRUTH)
    for msg in iter_messages(rec, topics=first):
        if keep(msg):
            conv.handle(msg)
    rec = Recording(path)
    conv.rec = rec
    frames = set(conv.frame_at_time.values())
    for msg in iter_messages(rec):
        if keep(msg) and msg.topic not in first:
            conv.handle(msg)
    for d in rec.damaged:
        note = f"{path.name}: {d.describe()}; showing the rest"
        conv.stats.notices.append(note)
        rr.log(conv.p("events"), rr.TextLog(note, level="WARN"), static=True)
    if rec.truncated:
        note = f"{path.name}: recording is truncated near byte {rec.stopped_at}; showing what was read"
        conv.stats.notices.append(note)
        rr.log(conv.p("events"), rr.TextLog(note, level="WARN"), static=True)
    if not rec.topics:
        raise RecordingError(f"{path}: no channels: not a rig recording")
    side = Path(labels) if labels else sidecar_path(path)
    if side.exists():
        srec = Recording(side)
        for msg in iter_messages(srec, topics=[M.TOPIC_LABELS_3D, M.TOPIC_LABELS_QC]):
            if not frames or int(msg.proto.frame_number) in frames:
                conv.handle(msg)
        if srec.truncated:
            conv.stats.notices.append(f"{side.name}: labels truncated near byte {srec.stopped_at}")
    else:
        note = f"{path.name}: no labels sidecar ({side.name}); run `tdcr label {path}` to add markers"
        conv.stats.notices.append(note)
        rr.log(conv.p("events"), rr.TextLog(note, level="INFO"), static=True)
    est = estimate_sidecar_path(path)
    if est.exists():
        erec = Recording(est)
        for msg in iter_messages(erec, topics=[M.TOPIC_ESTIMATE]):
            if keep(msg) and (not frames or int(msg.proto.frame_number) in frames):
                conv.handle(msg)
        if erec.truncated:
            conv.stats.notices.append(f"{est.name}: estimates truncated near byte {erec.stopped_at}")
    conv.flush_series()
    meta_lines = [f"# {path.name}", ""]
    for name, values in sorted(rec.metadata.items()):
        meta_lines.append(f"## {name}")
        meta_lines += [f"- **{k}**: {v}" for k, v in sorted(values.items())]
        meta_lines.append("")
    meta_lines.append("## topics")
    meta_lines += [f"- `{t}` ({s}): {rec.counts.get(t, 0)} messages" for t, s in sorted(rec.topics.items())]
    if conv.stats.notices:
        meta_lines += ["", "## notices"] + [f"- {n}" for n in conv.stats.notices]
    rr.log(conv.p("session"), rr.TextDocument("\n".join(meta_lines), media_type=rr.MediaType.MARKDOWN), static=True)
    return conv.stats
