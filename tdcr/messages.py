"""Custom protobuf messages of the rig (package `tdcr`), the contract behind the MCAP topics.

Built at import time from the field tables below (no protoc step), registered in the default
descriptor pool, so `mcap-protobuf-support` embeds their schemas in every file and any protobuf
reader (Foxglove, Rerun, `mcap cat`) decodes them.

Conventions: every `timestamp` is int nanoseconds on the host clock (the MCAP log_time of the
message is the same value); lengths in metres; points are flattened row-major `[x0, y0, z0, x1, ...]`
in the frame named by the field. Bit flags are the `*_FLAGS` constants below.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto
_TYPES = {
    "double": _F.TYPE_DOUBLE, "float": _F.TYPE_FLOAT, "int64": _F.TYPE_INT64,
    "uint64": _F.TYPE_UINT64, "int32": _F.TYPE_INT32, "uint32": _F.TYPE_UINT32,
    "sint32": _F.TYPE_SINT32, "bool": _F.TYPE_BOOL, "string": _F.TYPE_STRING, "bytes": _F.TYPE_BYTES,
}

# message name -> [(field name, type, repeated)]
SCHEMAS: dict[str, list[tuple[str, str, bool]]] = {
    # /tendons/state: one encoder report of the motor controller
    "TendonState": [
        ("timestamp", "int64", False),       # host time of the sample (mapped from mcu_time_us)
        ("seq", "uint32", False),            # controller's report sequence number
        ("mcu_time_us", "uint64", False),    # controller clock at the sample
        ("arrival_ns", "int64", False),      # host time the frame was parsed (diagnostic only)
        ("q", "double", True),               # tendon displacement [4], m, pull positive, zeroed
        ("counts", "sint32", True),          # raw encoder counts [4]
        ("current", "double", True),         # motor currents [4], A (empty if not reported)
        ("status", "uint32", False),         # controller status bits
    ],
    # /tendons/command: targets sent to the motors
    "TendonCommand": [
        ("timestamp", "int64", False),
        ("seq", "uint32", False),            # command sequence number (acked by the controller)
        ("kind", "string", False),           # "position" | "trajectory" | "stop" | "estop" | ...
        ("target", "double", True),          # tendon displacement targets [4], m
        ("max_speed", "double", False),      # m/s, 0 = controller default
        ("acked", "bool", False),
        ("error", "string", False),
    ],
    # /rig/frame_sync: the tendon state at one camera frame's mid-exposure time
    "FrameSync": [
        ("timestamp", "int64", False),       # frame time: mid-exposure on the host clock
        ("frame_number", "uint64", False),   # camera frame counter
        ("camera_time_ns", "int64", False),  # the camera's own clock at mid-exposure
        ("q", "double", True),               # interpolated tendon displacement [4], m
        ("before_seq", "uint32", False),     # bracketing encoder samples
        ("after_seq", "uint32", False),
        ("before_ns", "int64", False),
        ("after_ns", "int64", False),
        ("sync_residual_ns", "int64", False),  # residual of the camera clock model at this frame
        ("flags", "uint32", False),          # SYNC_FLAGS
        ("cycle", "uint32", False),          # motion-cycle index of the program, 1-based; 0 = none/unknown
    ],
    # /sim/truth: simulated rig only; what the labeller and estimators are judged against
    "SimTruth": [
        ("timestamp", "int64", False),       # the frame's mid-exposure host time
        ("frame_number", "uint64", False),
        ("markers_base", "double", True),    # true marker centres on the robot surface [K*3], robot_base
        ("markers_camera", "double", True),  # same, camera_color
        ("backbone_at_markers_base", "double", True),  # backbone points at the markers' arc lengths [K*3]
        ("backbone_base", "double", True),   # dense true backbone [N*3], robot_base
        ("backbone_s", "double", True),      # arc lengths of backbone_base [N], m
        ("q_motor", "double", True),         # true motor (encoder) displacement at mid-exposure [4], m
        ("q_effective", "double", True),     # effective tendon displacement after hysteresis [4], m
        ("tension", "double", True),         # tendon tensions [4], N
        ("marker_visible", "bool", True),    # [K] unoccluded in the colour image
        ("load", "string", False),
        ("base_T_camera", "double", True),   # [16] true camera_color -> robot_base, row-major 4x4
        ("marker_visible_fraction", "float", True),  # [K] unoccluded share of each marker's image
    ],
    # /labels/markers_3d: labeller output per frame
    "Markers3D": [
        ("timestamp", "int64", False),       # the labelled frame's time
        ("frame_number", "uint64", False),
        ("points_base", "double", True),     # [K*3], backbone centreline at each marker, robot_base
        ("points_camera", "double", True),   # [K*3], camera_color
        ("pixels", "double", True),          # [K*2], sub-pixel centroids (u, v)
        ("valid", "bool", True),             # [K]
        ("confidence", "float", True),       # [K] in [0, 1]
        ("flags", "uint32", True),           # [K] LABEL_FLAGS per marker
    ],
    # /labels/qc: labeller verdict per frame
    "LabelQC": [
        ("timestamp", "int64", False),
        ("frame_number", "uint64", False),
        ("flags", "uint32", False),          # OR of the markers' LABEL_FLAGS
        ("n_valid", "uint32", False),
        ("reasons", "string", True),         # human-readable flag names
    ],
    # /estimate/shape: shape estimate of one frame (training.estimate, live or offline)
    "ShapeEstimate": [
        ("timestamp", "int64", False),       # the frame's mid-exposure host time (its frame time)
        ("frame_number", "uint64", False),
        ("model", "string", False),          # model kind and run folder name
        ("points_base", "double", True),     # predicted marker points [K*3], robot_base
        ("bezier_control_base", "double", True),  # 5 control points [15], the first the base point
        ("curve_base", "double", True),      # the Bezier sampled at curve_s [N*3]
        ("latency_ns", "int64", False),      # frame time -> estimate published (live); compute time (offline)
        ("markers", "uint32", True),         # [K] 1-based marker numbers of points_base
        ("curve_s", "double", True),         # [N] normalised arc lengths of curve_base, 0 = base, 1 = tip
        ("published_ns", "int64", False),    # host time the estimate was ready
        ("skipped_before", "uint32", False),  # frames skipped (model busy) since the previous estimate
        ("sync_flags", "uint32", False),     # OR of SYNC_FLAGS over the history window
    ],
}

# /rig/frame_sync flags
SYNC_FLAGS = {
    "EXTRAPOLATED": 1 << 0,   # no encoder sample after the frame time within one sample period
    "GAP": 1 << 1,            # bracketing samples further apart than 2 sample periods
    "NO_ENCODER": 1 << 2,     # no encoder data at all around this frame
    "CLOCK_UNFIT": 1 << 3,    # controller clock model not yet fitted; arrival-time fallback
    "FRAME_DROP_BEFORE": 1 << 4,  # one or more camera frames were lost just before this one
}

# /labels/* flags, per marker
LABEL_FLAGS = {
    "MISSING": 1 << 0,
    "OCCLUDED": 1 << 1,
    "DEPTH_INVALID": 1 << 2,
    "JUMP": 1 << 3,
    "IDENTITY_UNCERTAIN": 1 << 4,
    "OUT_OF_WORKSPACE": 1 << 5,
}


def flag_names(value: int, table: dict[str, int]) -> list[str]:
    return [name for name, bit in table.items() if value & bit]


def _build() -> dict[str, type]:
    pool = descriptor_pool.Default()
    name = "tdcr/rig.proto"
    try:
        pool.FindFileByName(name)
    except KeyError:
        fdp = descriptor_pb2.FileDescriptorProto(name=name, package="tdcr", syntax="proto3")
        for msg_name, fields in SCHEMAS.items():
            msg = fdp.message_type.add(name=msg_name)
            for number, (field, kind, repeated) in enumerate(fields, start=1):
                label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
                msg.field.add(name=field, number=number, type=_TYPES[kind], label=label)
        pool.Add(fdp)
    return {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"tdcr.{n}")) for n in SCHEMAS}


_CLASSES = _build()
TendonState = _CLASSES["TendonState"]
TendonCommand = _CLASSES["TendonCommand"]
FrameSync = _CLASSES["FrameSync"]
SimTruth = _CLASSES["SimTruth"]
Markers3D = _CLASSES["Markers3D"]
LabelQC = _CLASSES["LabelQC"]
ShapeEstimate = _CLASSES["ShapeEstimate"]

# topic names (DESIGN.md topic table)
TOPIC_COLOR = "/camera/color"
TOPIC_DEPTH = "/camera/depth"
TOPIC_CAMERA_CALIBRATION = "/camera/calibration"
TOPIC_TF = "/tf"
TOPIC_TENDON_STATE = "/tendons/state"
TOPIC_TENDON_COMMAND = "/tendons/command"
TOPIC_FRAME_SYNC = "/rig/frame_sync"
TOPIC_EVENTS = "/rig/events"          # foxglove.Log
TOPIC_SIM_TRUTH = "/sim/truth"
TOPIC_LABELS_2D = "/labels/markers_2d"  # foxglove.ImageAnnotations
TOPIC_LABELS_3D = "/labels/markers_3d"
TOPIC_LABELS_QC = "/labels/qc"
TOPIC_ESTIMATE = "/estimate/shape"

FRAME_CAMERA = "camera_color"
FRAME_BASE = "robot_base"
FRAME_WORLD = "world"
