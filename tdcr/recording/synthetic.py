"""A synthetic labelled session written straight from the recording contract, for the tests and
the export benchmark: a constant-curvature robot moving through motion cycles, seen by a camera,
tendon states at 500 Hz, labels equal to the true marker points.

The raw file goes through `RecordingWriter`, the labels sidecar through `SidecarWriter`, as the
capture daemon and the labeller write theirs; a session is a pure function of its arguments (the
same bytes for the same arguments), which the dataset tests rely on.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np

from tdcr import messages as M
from tdcr.camera import Intrinsics
from tdcr.recording.codecs import calibration_message, color_message, tf_message
from tdcr.recording.naming import sidecar_path
from tdcr.recording.writer import RecordingWriter, SidecarWriter, WriterConfig

T0_NS = 1_750_000_000_000_000_000
MARKER_S = (0.0, 0.025, 0.050, 0.075, 0.100)
LENGTH_M = 0.100
TENDON_R_M = 0.006


def arc_points(theta: float, phi: float, s: np.ndarray, length: float = LENGTH_M) -> np.ndarray:
    """Constant-curvature backbone points [len(s), 3] in robot_base for bending theta towards phi."""
    k = theta / length
    if abs(k) < 1e-9:
        xp, z = np.zeros_like(s), s.astype(float)
    else:
        xp, z = (1 - np.cos(k * s)) / k, np.sin(k * s) / k
    return np.stack([xp * math.cos(phi), xp * math.sin(phi), z], axis=-1)


def base_T_camera(distance: float = 0.35, height: float = 0.05) -> np.ndarray:
    """Camera on the +x side of the robot looking at it: z_cam = -x_base, y_cam = -z_base."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = (distance, 0.0, height)
    return T


def write_synthetic_session(path: str | Path, *, cycles: int = 3, cycle_s: float = 2.0, fps: float = 30.0,
                            encoder_hz: float = 500.0, size: tuple[int, int] = (640, 480),
                            load: str = "free", rig_id: str = "sim-rig", calibration_id: str | None = None,
                            seed: int = 0, t0_ns: int = T0_NS, lead_s: float = 0.3,
                            drop_frames: tuple[int, ...] = (), bad_label_frames: dict[int, int] | None = None,
                            labels: bool = True, color_format: str = "jpeg",
                            theta_max: float = math.radians(60), sync_flags: dict[int, int] | None = None,
                            encoder_gap_s: tuple[float, float] | None = None,
                            labels_provenance: bool = True, truth: bool = False) -> Path:
    """Write a synthetic labelled session (raw MCAP + `.labels.mcap` sidecar); returns the raw path.

    The program: `lead_s` at rest (cycle 0), then `cycles` cycles of `cycle_s` each, cycle c bending
    to theta_max * sin(pi u) towards phi = 2 pi (c - 1) / cycles. Frame numbers in `drop_frames`
    are never written (the next frame carries FRAME_DROP_BEFORE); `bad_label_frames` maps frame
    numbers to the LABEL_FLAGS written on their last marker (and marks it invalid); `sync_flags`
    maps frame numbers to extra SYNC_FLAGS; no encoder report is written between the two times
    (s from the start) of `encoder_gap_s`. `labels_provenance`: the sidecar names its source file.
    `truth`: also /sim/truth per frame (the arc's backbone at the markers, 30 dense backbone
    points, and marker surface points 3 mm towards the camera), as the simulated rig writes it.
    """
    path = Path(path)
    rng = np.random.default_rng(seed)
    W, H = size
    f = 615.0 * W / 640.0
    intr = Intrinsics(width=W, height=H, fx=f, fy=f, cx=W / 2 - 0.5, cy=H / 2 + 0.5)
    bTc = base_T_camera()
    cTb = np.linalg.inv(bTc)
    cal_doc = {"schema_version": 1, "rig_id": rig_id, "created_ns": 0,
               "intrinsics": {"width": W, "height": H, "fx": f, "fy": f, "cx": intr.cx, "cy": intr.cy,
                              "model": "brown_conrady", "coeffs": [0.0] * 5, "source": "sim_truth"},
               "extrinsics": {"base_T_camera": bTc.tolist(), "method": "sim_truth"}}
    cal_doc["id"] = calibration_id or hashlib.sha256(json.dumps(cal_doc, sort_keys=True).encode()).hexdigest()
    program = f"name: synthetic\ncycles: {cycles}\ncycle_s: {cycle_s}\n".encode()
    duration = lead_s + cycles * cycle_s

    def pose(t_s: float) -> tuple[float, float, int]:
        u = t_s - lead_s
        if u < 0 or u >= cycles * cycle_s:
            return 0.0, 0.0, 0
        c = int(u // cycle_s)
        return theta_max * math.sin(math.pi * (u - c * cycle_s) / cycle_s), 2 * math.pi * c / cycles, c + 1

    def tendons(theta: float, phi: float) -> np.ndarray:
        return TENDON_R_M * theta * np.cos(phi - np.arange(4) * math.pi / 2)

    # encoder samples, offset so frames fall between them
    n_enc = int(duration * encoder_hz) + 1
    enc_t = t0_ns + np.rint((np.arange(n_enc) + 0.37) * 1e9 / encoder_hz).astype(np.int64)
    enc_q = np.array([tendons(*pose((t - t0_ns) * 1e-9)[:2]) for t in enc_t])
    enc_q += rng.normal(0.0, 2e-7, enc_q.shape)
    if encoder_gap_s is not None:
        rel = (enc_t - t0_ns) * 1e-9
        keep = (rel < encoder_gap_s[0]) | (rel > encoder_gap_s[1])
        enc_t, enc_q = enc_t[keep], enc_q[keep]
        n_enc = len(enc_t)
    n_frames = int((duration - 0.05) * fps)
    frame_t = t0_ns + np.rint((np.arange(n_frames) + 0.5) * 1e9 / fps
                              + rng.normal(0.0, 2e5, n_frames)).astype(np.int64)
    base = enc_t[0]
    frame_q = np.stack([np.interp((frame_t - base).astype(float), (enc_t - base).astype(float), enc_q[:, i])
                        for i in range(4)], -1)

    cfg = WriterConfig(color_format=color_format, flush_interval_s=0.5)
    w = RecordingWriter(path, cfg)
    w.open()
    w.add_metadata("session", {"rig_id": rig_id, "load": load, "program": "synthetic",
                               "program_sha256": hashlib.sha256(program).hexdigest(),
                               "calibration_id": cal_doc["id"], "software_version": "synthetic",
                               "start_ns": str(t0_ns)})
    w.add_attachment("calibration.json", json.dumps(cal_doc).encode(), "application/json", t0_ns)
    w.add_attachment("program.yaml", program, "application/yaml", t0_ns)
    w.add_attachment("robot.json", json.dumps({"length": LENGTH_M, "disk_radius": 0.007,
                                               "marker_radius": 0.003, "marker_s": list(MARKER_S)}).encode(),
                     "application/json", t0_ns)
    w.write(M.TOPIC_CAMERA_CALIBRATION, calibration_message(intr, t0_ns), t0_ns)
    w.write(M.TOPIC_TF, tf_message(bTc, t0_ns), t0_ns)

    K = intr.K()
    s_dense = np.linspace(0.0, LENGTH_M, 30)
    label_rows = []
    e = 0
    dropped = False
    for k in range(n_frames):
        t = int(frame_t[k])
        while e < n_enc and enc_t[e] <= t:
            w.write(M.TOPIC_TENDON_STATE, M.TendonState(timestamp=int(enc_t[e]), seq=e,
                                                        mcu_time_us=int(enc_t[e] // 1000), q=enc_q[e].tolist()),
                    int(enc_t[e]))
            e += 1
        if k in drop_frames:
            dropped = True
            continue
        theta, phi, cycle = pose((t - t0_ns) * 1e-9)
        img = np.full((H, W, 3), 90, np.uint8)
        img += rng.integers(0, 12, img.shape, dtype=np.uint8)

        def px(p_base: np.ndarray) -> np.ndarray:
            pc = p_base @ cTb[:3, :3].T + cTb[:3, 3]
            uv = (pc @ K.T)[:, :2] / pc[:, 2:3]
            return np.rint(uv).astype(np.int32)

        cv2.polylines(img, [px(arc_points(theta, phi, s_dense))], False, (200, 200, 200), max(1, W // 160))
        markers = arc_points(theta, phi, np.asarray(MARKER_S))
        for uv in px(markers):
            cv2.circle(img, (int(uv[0]), int(uv[1])), max(2, W // 100), (230, 40, 40), -1)
        w.write(M.TOPIC_COLOR, color_message(img, t, cfg), t)
        flags = (M.SYNC_FLAGS["FRAME_DROP_BEFORE"] if dropped else 0) | (sync_flags or {}).get(k, 0)
        dropped = False
        b = int(np.searchsorted(enc_t, t) - 1)
        w.write(M.TOPIC_FRAME_SYNC, M.FrameSync(
            timestamp=t, frame_number=k, camera_time_ns=t - t0_ns, q=frame_q[k].tolist(),
            before_seq=b, after_seq=b + 1, before_ns=int(enc_t[b]), after_ns=int(enc_t[b + 1]),
            flags=flags, cycle=cycle), t)
        label_rows.append((t, k, markers))
        if truth:
            dense = arc_points(theta, phi, s_dense)
            w.write(M.TOPIC_SIM_TRUTH, M.SimTruth(
                timestamp=t, frame_number=k, markers_base=(markers + np.array([0.003, 0.0, 0.0])).ravel().tolist(),
                backbone_at_markers_base=markers.ravel().tolist(), backbone_base=dense.ravel().tolist(),
                backbone_s=s_dense.tolist(), load=load), t)
    while e < n_enc:
        w.write(M.TOPIC_TENDON_STATE, M.TendonState(timestamp=int(enc_t[e]), seq=e,
                                                    mcu_time_us=int(enc_t[e] // 1000), q=enc_q[e].tolist()),
                int(enc_t[e]))
        e += 1
    w.close()

    if labels:
        bad = bad_label_frames or {}
        lw = SidecarWriter(sidecar_path(path))
        try:
            if labels_provenance:     # as the labeller writes it (labeling.writer)
                lw.metadata("labels", {"labeller": "synthetic", "version": "1", "source": path.name,
                                       "source_bytes": str(path.stat().st_size), "source_complete": "True",
                                       "source_sha256": _sha(path), "calibration_id": cal_doc["id"]})
            for t, k, markers in label_rows:
                nk = len(MARKER_S)
                valid, flags = [True] * nk, [0] * nk
                if k in bad:
                    valid[-1], flags[-1] = False, int(bad[k])
                lw.write_message(M.TOPIC_LABELS_3D, M.Markers3D(
                    timestamp=t, frame_number=k, points_base=markers.ravel().tolist(), valid=valid,
                    confidence=[0.9] * nk, flags=flags), t)
                fl = 0
                for v in flags:
                    fl |= v
                lw.write_message(M.TOPIC_LABELS_QC, M.LabelQC(timestamp=t, frame_number=k, flags=fl,
                                                              n_valid=sum(valid)), t)
            lw.close()
        except BaseException:
            lw.abort()
            raise
    return path


def _sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
