"""The versioned calibration file: one JSON document holding every calibrated figure of a rig.

The capture daemon attaches `calibration.json` (the bytes of `Calibration.to_json()`) to each
recording, and the labeller reads it back with `from_json`, so a recording is self-describing.
Every section is optional (None = not calibrated on this rig yet); consumers ask for what they
need with `Calibration.require(name)`, which fails naming the missing section instead of
silently using a default.

Units are SI. `id` is the sha256 of the file's content without `id` and `created_ns`, so the same
figures always give the same id and any edit to a figure changes it (a mismatch on load means
the file was edited by hand and is refused).

Schema history:
  1  first version (this file).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import MISSING as _MISSING
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from tdcr.atomic import write_bytes_atomic
from tdcr.camera import Intrinsics
from tdcr.clock import ClockModel, HostClock
from tdcr.transforms import invert

SCHEMA_VERSION = 1
INTRINSICS_SOURCES = ("factory", "chessboard", "charuco", "sim_truth")
EXTRINSICS_METHODS = ("board_pnp", "markers_kabsch", "nominal", "sim_truth")
SECTIONS = ("intrinsics", "depth", "extrinsics", "encoders", "clock", "markers")


class CalibrationError(ValueError):
    """A calibration could not be computed, loaded or trusted. The message names file and field."""


# --------------------------------------------------------------------------------------------
# sections


def _normalised(cls):
    """Coerce fields to their declared types at construction (ints given for floats, numpy
    arrays for tuples), so equal figures serialise and hash identically."""

    def __post_init__(self):
        for f in fields(self):
            val = _coerce(_clean(getattr(self, f.name)), f.type, f"{cls.__name__}.{f.name}",
                          "<constructor>")
            object.__setattr__(self, f.name, val)

    cls.__post_init__ = __post_init__
    return cls


@dataclass(frozen=True)
@_normalised
class IntrinsicsCal:
    """Colour-camera intrinsics (the fields of tdcr.camera.Intrinsics) and their error."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "brown_conrady"
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)   # k1 k2 p1 p2 k3 (OpenCV order)
    source: str = "factory"                                 # INTRINSICS_SOURCES
    rms_px: float | None = None          # RMS reprojection error of the accepted views (None: factory)
    per_view_rms_px: tuple[float, ...] = ()
    n_views: int = 0
    rejected_views: tuple[str, ...] = ()  # names (file names or frame numbers) of outlier views
    std_fx_fy_cx_cy: tuple[float, ...] = ()  # 1-sigma of fx fy cx cy from the solver, px

    def K(self) -> np.ndarray:
        return self.to_intrinsics().K()

    def dist(self) -> np.ndarray:
        return self.to_intrinsics().dist()

    def to_intrinsics(self):
        """As the camera interface's Intrinsics (what the daemon publishes on /camera/calibration)."""
        from tdcr.camera import Intrinsics

        return Intrinsics(width=self.width, height=self.height, fx=self.fx, fy=self.fy,
                          cx=self.cx, cy=self.cy, model=self.model, coeffs=tuple(self.coeffs))

    @classmethod
    def from_intrinsics(cls, intr, source: str = "factory", **extra) -> "IntrinsicsCal":
        return cls(width=int(intr.width), height=int(intr.height), fx=float(intr.fx),
                   fy=float(intr.fy), cx=float(intr.cx), cy=float(intr.cy), model=str(intr.model),
                   coeffs=tuple(float(c) for c in intr.coeffs), source=source, **extra)


@dataclass(frozen=True)
@_normalised
class DepthCal:
    """Depth unit and bias of the depth stream aligned to colour.

    True depth along the optical axis z = raw * depth_scale_m - depth_bias_m
    (depth_bias_m > 0: the camera reports surfaces too far away).
    """

    depth_scale_m: float                      # metres per depth unit (1e-3 or 1e-4 on a D435)
    depth_bias_m: float = 0.0
    depth_bias_err_m: float | None = None     # 1-sigma of the bias estimate
    plane_rms_m: float | None = None          # RMS of board depth about the PnP plane, after bias
    n_views: int = 0
    method: str = "board_plane"               # board_plane | factory | sim_truth

    def to_metres(self, raw: np.ndarray) -> np.ndarray:
        """Raw depth units -> corrected metres; 0 (invalid) -> NaN."""
        raw = np.asarray(raw)
        z = raw.astype(np.float64) * self.depth_scale_m - self.depth_bias_m
        return np.where(raw > 0, z, np.nan)


@dataclass(frozen=True)
@_normalised
class ExtrinsicsCal:
    """base_T_camera: maps points in camera_color to robot_base (4x4, metres)."""

    base_T_camera: tuple[tuple[float, ...], ...]
    method: str = "board_pnp"                 # EXTRINSICS_METHODS
    residual_px: float | None = None          # RMS reprojection residual of the board/markers
    residual_m: float | None = None           # RMS 3D residual (Kabsch) or depth-plane residual
    n_views: int = 0
    ambiguity_ratio: float | None = None      # IPPE: reprojection error of 2nd / 1st solution

    def matrix(self) -> np.ndarray:
        return np.asarray(self.base_T_camera, dtype=float).reshape(4, 4)

    def camera_T_base(self) -> np.ndarray:
        return invert(self.matrix())

    @classmethod
    def from_matrix(cls, base_T_camera: np.ndarray, **kw) -> "ExtrinsicsCal":
        m = np.asarray(base_T_camera, dtype=float).reshape(4, 4)
        return cls(base_T_camera=tuple(tuple(float(v) for v in row) for row in m), **kw)


@dataclass(frozen=True)
@_normalised
class EncoderCal:
    """q[i] = sign[i] * (counts[i] - zero_counts[i]) / counts_per_m[i]  (metres, pull positive)."""

    zero_counts: tuple[int, ...] = (0, 0, 0, 0)
    counts_per_m: tuple[float, ...] = (200_000.0,) * 4
    sign: tuple[int, ...] = (1, 1, 1, 1)
    counts_per_m_err: tuple[float, ...] = ()   # 1-sigma per tendon (fit), empty when nominal
    method: str = "nominal"                     # nominal | measured

    def to_q(self, counts: np.ndarray) -> np.ndarray:
        c = np.asarray(counts, dtype=np.float64)
        return (np.asarray(self.sign) * (c - np.asarray(self.zero_counts))
                / np.asarray(self.counts_per_m))

    def controller_config(self, base: Any) -> Any:
        """A copy of a motor-controller config (capture.motors.base.ControllerConfig) carrying
        these encoder figures."""
        return replace(base, counts_per_m=tuple(self.counts_per_m),
                       zero_counts=tuple(self.zero_counts), sign=tuple(self.sign))


@dataclass(frozen=True)
@_normalised
class ClockCal:
    """MCU-to-host clock: host_ns = a * mcu_us * 1000 + b (as tdcr.clock.ClockModel).

    The daemon refits this online; the stored value is the check made at calibration time and a
    starting point before enough ping/pongs arrive.
    """

    a: float = 1.0
    b: float = 0.0
    residual_ns: float | None = None
    n_samples: int = 0
    max_rtt_ns: float | None = None      # round-trip cut used to select the samples

    @property
    def drift_ppm(self) -> float:
        return (self.a - 1.0) * 1e6

    def to_clock_model(self) -> ClockModel:
        res = float("nan") if self.residual_ns is None else float(self.residual_ns)
        return ClockModel(a=self.a, b=self.b, residual_ns=res, n_samples=self.n_samples)


@dataclass(frozen=True)
@_normalised
class MarkerColourModel:
    """Colour model of the robot's markers, used by the labeller to segment them.

    HSV as OpenCV computes it for float RGB in [0, 1]: hue in degrees [0, 360), saturation and
    value in [0, 1]. A pixel is a marker pixel when its hue is within hue_halfwidth_deg of
    hue_center_deg (circular) and sat/val lie in their ranges. `separation` says how well this
    separated marker pixels from background on the calibration frames.
    """

    hue_center_deg: float
    hue_halfwidth_deg: float
    sat_min: float
    sat_max: float = 1.0
    val_min: float = 0.0
    val_max: float = 1.0
    n_markers: int = 5
    marker_diameter_m: float | None = None
    separation: dict = field(default_factory=dict)  # tpr, fpr, d_prime, n_marker_px, n_background_px
    n_frames: int = 0
    method: str = "hsv_box"

    def mask(self, rgb: np.ndarray) -> np.ndarray:
        """HxWx3 uint8 RGB -> HxW bool marker mask."""
        import cv2

        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise CalibrationError(f"marker mask: expected HxWx3 RGB image, got shape {rgb.shape}")
        hsv = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)
        return self.mask_hsv(hsv)

    def mask_hsv(self, hsv: np.ndarray) -> np.ndarray:
        h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        dh = np.abs((h - self.hue_center_deg + 180.0) % 360.0 - 180.0)
        return ((dh <= self.hue_halfwidth_deg) & (s >= self.sat_min) & (s <= self.sat_max)
                & (v >= self.val_min) & (v <= self.val_max))


@dataclass(frozen=True)
@_normalised
class LatencyCal:
    """Camera latency: readout start -> host arrival, as the camera driver's clock line defines
    it (capture.cameras.realsense: the envelope lifted to `offset_quantile` of the delays above
    it). The driver recovers every frame's mid-exposure on the host clock up to this one
    constant, which one-way timing cannot see: measure it against an independent clock (an LED
    seen by the camera, a moving tendon's encoder, or on the simulated rig the fake's truth)."""

    camera_latency_s: float = 0.030
    offset_quantile: float = 0.0
    n_frames: int = 0
    rms_s: float | None = None               # scatter of the per-frame measurements
    method: str = "nominal"                  # nominal | sim_truth | led | encoder


_SECTION_TYPES: dict[str, type] = {
    "intrinsics": IntrinsicsCal, "depth": DepthCal, "extrinsics": ExtrinsicsCal,
    "encoders": EncoderCal, "clock": ClockCal, "markers": MarkerColourModel,
    "latency": LatencyCal,
}
# sections added after schema 1 was frozen: written only when present, so the files (and ids)
# of calibrations without them are unchanged
OPTIONAL_SECTIONS = ("latency",)


# --------------------------------------------------------------------------------------------
# the file


@dataclass(frozen=True)
class Calibration:
    rig_id: str
    created_ns: int
    intrinsics: IntrinsicsCal | None = None
    depth: DepthCal | None = None
    extrinsics: ExtrinsicsCal | None = None
    encoders: EncoderCal | None = None
    clock: ClockCal | None = None
    markers: MarkerColourModel | None = None
    latency: LatencyCal | None = None            # OPTIONAL_SECTIONS: absent from older files
    errors: dict = field(default_factory=dict)   # headline figures: name -> value (SI)
    notes: dict = field(default_factory=dict)    # free-form provenance (software version, args)
    schema_version: int = SCHEMA_VERSION

    @property
    def id(self) -> str:
        return content_id(self._content())

    def require(self, name: str):
        """The named section, or CalibrationError if this rig has not calibrated it."""
        if name not in _SECTION_TYPES:
            raise CalibrationError(f"unknown calibration section {name!r}; known: {SECTIONS + OPTIONAL_SECTIONS}")
        value = getattr(self, name)
        if value is None:
            raise CalibrationError(
                f"calibration {self.id[:12]} (rig {self.rig_id!r}) has no {name!r} section; "
                f"run `tdcr calibrate {name}` first")
        return value

    def with_(self, **sections) -> "Calibration":
        """A copy with some sections replaced (the id follows the content)."""
        return replace(self, **sections)

    # -- serialisation ------------------------------------------------------------------------

    def _content(self) -> dict:
        d: dict[str, Any] = {"schema_version": self.schema_version, "rig_id": self.rig_id}
        for name in SECTIONS:
            sec = getattr(self, name)
            d[name] = None if sec is None else _clean(asdict(sec))
        for name in OPTIONAL_SECTIONS:
            sec = getattr(self, name)
            if sec is not None:
                d[name] = _clean(asdict(sec))
        d["errors"] = _clean(dict(self.errors))
        d["notes"] = _clean(dict(self.notes))
        return d

    def to_dict(self) -> dict:
        content = self._content()
        body = {k: v for k, v in content.items() if k != "schema_version"}
        return {"schema_version": self.schema_version, "id": content_id(content),
                "created_ns": int(self.created_ns), **body}

    def to_json(self) -> bytes:
        return (_dumps(self.to_dict()) + "\n").encode()

    @classmethod
    def from_json(cls, data: bytes | str, source: str = "<bytes>") -> "Calibration":
        try:
            text = data.decode("utf-8") if isinstance(data, (bytes, bytearray)) else data
        except UnicodeDecodeError as exc:
            raise CalibrationError(f"{source}: not UTF-8 text at byte offset {exc.start}") from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            offset = len(text[:exc.pos].encode("utf-8"))
            raise CalibrationError(
                f"{source}: not valid JSON at byte offset {offset} (line {exc.lineno}): {exc.msg}") from None
        return cls.from_dict(doc, source)

    @classmethod
    def from_dict(cls, doc: Any, source: str = "<dict>") -> "Calibration":
        if not isinstance(doc, dict):
            raise CalibrationError(f"{source}: top level must be a JSON object, got {type(doc).__name__}")
        if "schema_version" not in doc:
            raise CalibrationError(f"{source}: field 'schema_version' is missing (not a calibration file?)")
        ver = doc["schema_version"]
        if not isinstance(ver, int) or isinstance(ver, bool):
            raise CalibrationError(f"{source}: field 'schema_version' must be an integer, got {ver!r}")
        if ver < SCHEMA_VERSION:
            raise CalibrationError(
                f"{source}: field 'schema_version' is {ver}, older than this software's "
                f"{SCHEMA_VERSION}; recalibrate with `tdcr calibrate` (no automatic migration)")
        if ver > SCHEMA_VERSION:
            raise CalibrationError(
                f"{source}: field 'schema_version' is {ver}, newer than this software's "
                f"{SCHEMA_VERSION}; update the toolkit")
        known = {"schema_version", "id", "created_ns", "rig_id", "errors", "notes", *SECTIONS,
                 *OPTIONAL_SECTIONS}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise CalibrationError(f"{source}: unknown field(s) {unknown}")
        rig_id = _req(doc, "rig_id", str, source)
        created = _req(doc, "created_ns", int, source)
        kwargs: dict[str, Any] = {}
        for name in SECTIONS + OPTIONAL_SECTIONS:
            raw = doc.get(name)
            kwargs[name] = None if raw is None else _section(_SECTION_TYPES[name], raw, name, source)
        for name in ("errors", "notes"):
            raw = doc.get(name, {})
            if not isinstance(raw, dict):
                raise CalibrationError(f"{source}: field {name!r} must be an object")
            kwargs[name] = raw
        cal = cls(rig_id=rig_id, created_ns=created, schema_version=ver, **kwargs)
        _validate(cal, source)
        if "id" in doc and doc["id"] != cal.id:
            raise CalibrationError(
                f"{source}: field 'id' is {doc['id']!r} but the content hashes to {cal.id!r} "
                "(file edited by hand or corrupted)")
        return cal


def _dumps(v: Any, indent: int = 0) -> str:
    """Indented JSON with arrays of scalars on one line (readable 4x4 matrices)."""
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(v, dict):
        if not v:
            return "{}"
        items = [f"{inner}{json.dumps(k)}: {_dumps(x, indent + 1)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(v, list) and any(isinstance(x, (dict, list)) for x in v):
        if all(isinstance(x, list) and not any(isinstance(y, (dict, list)) for y in x) for x in v):
            rows = [inner + json.dumps(x, allow_nan=False) for x in v]
        else:
            rows = [inner + _dumps(x, indent + 1) for x in v]
        return "[\n" + ",\n".join(rows) + "\n" + pad + "]"
    return json.dumps(v, allow_nan=False)


def content_id(content: dict) -> str:
    blob = json.dumps(content, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()


def save_calibration(cal: Calibration, path: str | os.PathLike) -> Path:
    """Write atomically (tdcr.atomic); the file gets the umask's mode."""
    path = Path(path)
    _validate(cal, str(path))
    data = cal.to_json()
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bytes_atomic(path, data)


def load_calibration(path: str | os.PathLike) -> Calibration:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read calibration file: {exc.strerror}") from None
    return Calibration.from_json(data, source=str(path))


# --------------------------------------------------------------------------------------------
# helpers


def _clean(v: Any) -> Any:
    """JSON-safe: tuples -> lists, numpy -> python, non-finite floats -> None."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def _req(doc: dict, key: str, typ: type, source: str, where: str = "") -> Any:
    name = f"{where}{key}"
    if key not in doc:
        raise CalibrationError(f"{source}: field {name!r} is missing")
    val = doc[key]
    if typ is int and (not isinstance(val, int) or isinstance(val, bool)):
        raise CalibrationError(f"{source}: field {name!r} must be an integer, got {val!r}")
    if typ is str and not isinstance(val, str):
        raise CalibrationError(f"{source}: field {name!r} must be a string, got {val!r}")
    return val


def _section(cls: type, raw: Any, name: str, source: str):
    if not isinstance(raw, dict):
        raise CalibrationError(f"{source}: field {name!r} must be an object or null")
    spec = {f.name: f for f in fields(cls)}
    unknown = sorted(set(raw) - set(spec))
    if unknown:
        raise CalibrationError(f"{source}: unknown field(s) in {name!r}: {unknown}")
    kw: dict[str, Any] = {}
    for fname, f in spec.items():
        full = f"{name}.{fname}"
        if fname not in raw:
            if f.default is f.default_factory is _MISSING:  # required
                raise CalibrationError(f"{source}: field {full!r} is missing")
            continue
        kw[fname] = _coerce(raw[fname], f.type, full, source)
    return cls(**kw)


def _coerce(val: Any, typ: Any, full: str, source: str) -> Any:
    t = str(typ)
    optional = "None" in t
    if val is None:
        if optional:
            return None
        raise CalibrationError(f"{source}: field {full!r} must not be null")
    base = t.replace(" | None", "")

    def num(x, i=None):
        where = full if i is None else f"{full}[{i}]"
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise CalibrationError(f"{source}: field {where!r} must be a number, got {x!r}")
        return float(x)

    def integer(x, i=None):
        where = full if i is None else f"{full}[{i}]"
        if isinstance(x, bool) or not isinstance(x, int):
            raise CalibrationError(f"{source}: field {where!r} must be an integer, got {x!r}")
        return int(x)

    if base == "float":
        return num(val)
    if base == "int":
        return integer(val)
    if base == "str":
        if not isinstance(val, str):
            raise CalibrationError(f"{source}: field {full!r} must be a string, got {val!r}")
        return val
    if base == "dict":
        if not isinstance(val, dict):
            raise CalibrationError(f"{source}: field {full!r} must be an object")
        return val
    if base.startswith("tuple[tuple"):
        if not isinstance(val, list) or len(val) != 4 or any(
                not isinstance(r, list) or len(r) != 4 for r in val):
            raise CalibrationError(f"{source}: field {full!r} must be a 4x4 array of numbers")
        return tuple(tuple(num(x, f"{i}][{j}") for j, x in enumerate(r)) for i, r in enumerate(val))
    if base.startswith("tuple["):
        if not isinstance(val, list):
            raise CalibrationError(f"{source}: field {full!r} must be an array")
        inner = base[len("tuple["):].split(",")[0].strip()
        conv = {"float": num, "int": integer}.get(inner)
        if conv is None:
            return tuple(str(x) for x in val)
        return tuple(conv(x, i) for i, x in enumerate(val))
    raise CalibrationError(f"{source}: field {full!r}: unsupported type {t}")  # pragma: no cover


def _validate(cal: Calibration, source: str) -> None:
    """Physical sanity, so a wrong file fails at load rather than as bad labels later."""
    def bad(field_: str, why: str):
        raise CalibrationError(f"{source}: field {field_!r} {why}")

    if not cal.rig_id:
        bad("rig_id", "must not be empty")
    i = cal.intrinsics
    if i is not None:
        if i.width <= 0 or i.height <= 0:
            bad("intrinsics.width", f"and height must be positive, got {i.width}x{i.height}")
        for k in ("fx", "fy"):
            if not getattr(i, k) > 0:
                bad(f"intrinsics.{k}", f"must be > 0, got {getattr(i, k)}")
        if len(i.coeffs) not in (4, 5, 8, 12, 14):
            bad("intrinsics.coeffs", f"must have 4, 5, 8, 12 or 14 entries, got {len(i.coeffs)}")
        if i.source not in INTRINSICS_SOURCES:
            bad("intrinsics.source", f"must be one of {INTRINSICS_SOURCES}, got {i.source!r}")
    d = cal.depth
    if d is not None and not (0 < d.depth_scale_m < 1):
        bad("depth.depth_scale_m", f"must be in (0, 1) metres per unit, got {d.depth_scale_m}")
    e = cal.extrinsics
    if e is not None:
        m = e.matrix()
        R = m[:3, :3]
        if not np.allclose(m[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
                or not np.isclose(np.linalg.det(R), 1.0, atol=1e-6):
            bad("extrinsics.base_T_camera", "is not a rigid transform (rotation not orthonormal)")
        if e.method not in EXTRINSICS_METHODS:
            bad("extrinsics.method", f"must be one of {EXTRINSICS_METHODS}, got {e.method!r}")
    n = cal.encoders
    if n is not None:
        for k in ("zero_counts", "counts_per_m", "sign"):
            if len(getattr(n, k)) != 4:
                bad(f"encoders.{k}", f"must have 4 entries, got {len(getattr(n, k))}")
        if any(s not in (1, -1) for s in n.sign):
            bad("encoders.sign", f"entries must be +1 or -1, got {list(n.sign)}")
        if any(not c > 0 for c in n.counts_per_m):
            bad("encoders.counts_per_m", f"entries must be > 0, got {list(n.counts_per_m)}")
    c = cal.clock
    if c is not None and not (0.99 < c.a < 1.01):
        bad("clock.a", f"must be within 1 +- 1 % (a drift, not a unit change), got {c.a}")
    mk = cal.markers
    if mk is not None:
        if not 0 < mk.hue_halfwidth_deg <= 180:
            bad("markers.hue_halfwidth_deg", f"must be in (0, 180], got {mk.hue_halfwidth_deg}")
        if not 0 <= mk.sat_min <= mk.sat_max <= 1:
            bad("markers.sat_min", "and sat_max must satisfy 0 <= sat_min <= sat_max <= 1")
        if not 0 <= mk.val_min <= mk.val_max <= 1:
            bad("markers.val_min", "and val_max must satisfy 0 <= val_min <= val_max <= 1")
    lt = cal.latency
    if lt is not None:
        if not 0 <= lt.camera_latency_s < 1.0:
            bad("latency.camera_latency_s", f"must be in [0, 1) s, got {lt.camera_latency_s}")
        if not 0 <= lt.offset_quantile < 1:
            bad("latency.offset_quantile", f"must be in [0, 1), got {lt.offset_quantile}")


def new_calibration(rig_id: str, host_clock=None, **sections) -> Calibration:
    """A calibration stamped now on the (injectable) host clock."""
    if host_clock is None:
        host_clock = HostClock()
    return Calibration(rig_id=rig_id, created_ns=int(host_clock.now_ns()), **sections)
