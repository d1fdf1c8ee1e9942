"""A tiny synthetic rig recording written straight from the contracts (no capture daemon)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap_protobuf.writer import Writer

from tdcr import messages as M

T0 = 1_700_000_000_000_000_000
FRAME_NS = 33_333_333


def write_session(path: Path, frames: int = 6, labels: bool = True) -> Path:
    """Write `frames` frames of a synthetic session (+ its labels sidecar); returns the path."""
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=4 * 1024)
        w._writer.add_metadata("session", {"rig_id": "test-rig", "load": "free", "depth_scale": "0.0001"})
        w._writer.add_attachment(T0, T0, "calibration.json", "application/json", json.dumps({"id": "x"}).encode())
        cal = CameraCalibration(frame_id=M.FRAME_CAMERA, width=64, height=48, distortion_model="plumb_bob",
                                D=[0] * 5, K=[60, 0, 32, 0, 60, 24, 0, 0, 1], R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                                P=[60, 0, 32, 0, 0, 60, 24, 0, 0, 0, 1, 0])
        w.write_message(M.TOPIC_CAMERA_CALIBRATION, cal, log_time=T0, publish_time=T0)
        tf = FrameTransform(parent_frame_id=M.FRAME_BASE, child_frame_id=M.FRAME_CAMERA)
        tf.translation.x, tf.translation.z = 0.35, 0.05
        tf.rotation.w = 1.0
        w.write_message(M.TOPIC_TF, tf, log_time=T0, publish_time=T0)
        for i in range(frames * 17):
            t = T0 + i * 2_000_000
            w.write_message(M.TOPIC_TENDON_STATE, M.TendonState(timestamp=t, seq=i, q=[1e-4 * i, 0, -1e-4 * i, 0]),
                            log_time=t, publish_time=t)
        for f in range(frames):
            t = T0 + f * FRAME_NS
            img = np.full((48, 64, 3), (40 + 10 * f) % 256, np.uint8)
            ok, jpg = cv2.imencode(".jpg", img)
            w.write_message(M.TOPIC_COLOR, CompressedImage(frame_id=M.FRAME_CAMERA, data=jpg.tobytes(), format="jpeg"),
                            log_time=t, publish_time=t)
            depth = np.full((48, 64), 3500, np.uint16)
            w.write_message(M.TOPIC_DEPTH, RawImage(frame_id=M.FRAME_CAMERA, width=64, height=48, encoding="16UC1",
                                                   step=128, data=depth.tobytes()), log_time=t, publish_time=t)
            w.write_message(M.TOPIC_FRAME_SYNC, M.FrameSync(timestamp=t, frame_number=100 + f, q=[1e-6 * f, 0, 0, 0],
                                                            before_ns=t - 1_000_000, after_ns=t + 1_000_000,
                                                            sync_residual_ns=1000 * f), log_time=t, publish_time=t)
            truth = np.column_stack([np.zeros(5), np.zeros(5), np.linspace(0, 0.1, 5)])
            w.write_message(M.TOPIC_SIM_TRUTH, M.SimTruth(timestamp=t, frame_number=100 + f,
                                                          backbone_at_markers_base=truth.ravel().tolist(),
                                                          backbone_base=truth.ravel().tolist(),
                                                          q_motor=[0.0, 0.0, 0.0, 0.0]),
                            log_time=t, publish_time=t)
        w.write_message(M.TOPIC_EVENTS, Log(level=3, message="camera frame dropped", name="camera"),
                        log_time=T0 + FRAME_NS, publish_time=T0 + FRAME_NS)
        w.finish()
    if labels:
        side = path.with_name(path.name.removesuffix(".mcap") + ".labels.mcap")
        with open(side, "wb") as fh:
            w = Writer(fh)
            for f in range(frames):
                t = T0 + f * FRAME_NS
                pts = np.column_stack([np.zeros(5), np.zeros(5), np.linspace(0, 0.1, 5)]) + 1e-4
                w.write_message(M.TOPIC_LABELS_3D, M.Markers3D(
                    timestamp=t, frame_number=100 + f, points_base=pts.ravel().tolist(),
                    pixels=[10, 10, 20, 10, 30, 10, 40, 10, 50, 10], valid=[True] * 5, confidence=[1] * 5,
                    flags=[0, 0, 0, 0, M.LABEL_FLAGS["OCCLUDED"] if f == 2 else 0]), log_time=t, publish_time=t)
            w.finish()
    return path
