"""The calibration file: round trip, content id, and clear errors for old or malformed files."""

import json
import os

import numpy as np
import pytest

from tdcr.calibration_file import (
    SCHEMA_VERSION, Calibration, CalibrationError, ClockCal, DepthCal, EncoderCal, ExtrinsicsCal,
    IntrinsicsCal, MarkerColourModel, load_calibration, new_calibration, save_calibration,
)


class FixedClock:
    factor = 1.0

    def now_ns(self):
        return 1_700_000_000_000_000_000


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [0.01, -0.2, 0.3]
    return T


def full_cal() -> Calibration:
    return new_calibration(
        "rig-A", host_clock=FixedClock(),
        intrinsics=IntrinsicsCal(640, 480, 615.2, 614.9, 321.0, 239.5, coeffs=(0.1, -0.2, 0, 0, 0.05),
                                 source="charuco", rms_px=0.21, per_view_rms_px=(0.2, 0.22), n_views=2),
        depth=DepthCal(1e-4, depth_bias_m=0.002, depth_bias_err_m=1e-4),
        extrinsics=ExtrinsicsCal.from_matrix(_rot_z(0.3), residual_px=0.3),
        encoders=EncoderCal(zero_counts=(10, -5, 0, 3), counts_per_m=(1e5,) * 4, sign=(1, -1, 1, 1)),
        clock=ClockCal(a=1 + 20e-6, b=-5e8, residual_ns=1500.0, n_samples=40),
        markers=MarkerColourModel(hue_center_deg=120, hue_halfwidth_deg=15, sat_min=0.5,
                                  separation={"tpr": 0.95, "fpr": 1e-4}),
        errors={"reproj_rms_px": 0.21},
    )


def test_round_trip_and_id_is_content_hash(tmp_path):
    cal = full_cal()
    path = save_calibration(cal, tmp_path / "cal.json")
    back = load_calibration(path)
    assert back == cal and back.id == cal.id
    assert json.loads(path.read_bytes())["id"] == cal.id
    # the id follows the content, not the time of creation
    later = Calibration(**{**cal.__dict__, "created_ns": cal.created_ns + 1})
    assert later.id == cal.id
    moved = cal.with_(depth=DepthCal(1e-4, depth_bias_m=0.003))
    assert moved.id != cal.id
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_sections_convert_to_the_device_contracts():
    cal = full_cal()
    intr = cal.intrinsics.to_intrinsics()
    assert intr.fx == 615.2 and intr.coeffs == (0.1, -0.2, 0.0, 0.0, 0.05)
    from capture.motors.base import ControllerConfig

    cfg = cal.encoders.controller_config(ControllerConfig())
    assert cfg.sign == (1, -1, 1, 1) and cfg.zero_counts == (10, -5, 0, 3)
    q = cal.encoders.to_q(np.array([10 + 1000, -5 + 1000, 0, 3]))
    np.testing.assert_allclose(q, [0.01, -0.01, 0, 0])
    cm = cal.clock.to_clock_model()
    assert cm.to_host_ns(1_000_000) == round((1 + 20e-6) * 1e9 - 5e8)
    np.testing.assert_allclose(cal.extrinsics.camera_T_base() @ cal.extrinsics.matrix(), np.eye(4), atol=1e-12)
    z = cal.depth.to_metres(np.array([0, 10000], dtype=np.uint16))
    assert np.isnan(z[0]) and z[1] == pytest.approx(0.998)


def test_missing_section_is_named():
    cal = Calibration(rig_id="r", created_ns=0)
    with pytest.raises(CalibrationError, match="'extrinsics'"):
        cal.require("extrinsics")


def _doc():
    return json.loads(full_cal().to_json())


def _load(tmp_path, doc_or_bytes):
    p = tmp_path / "bad.json"
    p.write_bytes(doc_or_bytes if isinstance(doc_or_bytes, bytes) else json.dumps(doc_or_bytes).encode())
    return load_calibration(p)


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(schema_version=SCHEMA_VERSION - 1), "schema_version"),
    (lambda d: d.update(schema_version=SCHEMA_VERSION + 1), "schema_version"),
    (lambda d: d.pop("schema_version"), "schema_version"),
    (lambda d: d.pop("rig_id"), "rig_id"),
    (lambda d: d["intrinsics"].pop("fx"), "intrinsics.fx"),
    (lambda d: d["intrinsics"].update(fy="600"), "intrinsics.fy"),
    (lambda d: d["intrinsics"].update(fx=-1.0), "intrinsics.fx"),
    (lambda d: d["intrinsics"].update(source="guess"), "intrinsics.source"),
    (lambda d: d["extrinsics"]["base_T_camera"][0].pop(), "extrinsics.base_T_camera"),
    (lambda d: d["extrinsics"]["base_T_camera"][0].__setitem__(0, 2.0), "extrinsics.base_T_camera"),
    (lambda d: d["encoders"].update(sign=[1, 0, 1, 1]), "encoders.sign"),
    (lambda d: d["encoders"].update(counts_per_m=[1.0, 2.0]), "encoders.counts_per_m"),
    (lambda d: d["encoders"]["zero_counts"].__setitem__(2, 1.5), "encoders.zero_counts[2]"),
    (lambda d: d["depth"].update(depth_scale_m=0), "depth.depth_scale_m"),
    (lambda d: d["markers"].update(bogus=1), "bogus"),
    (lambda d: d.update(extra=1), "extra"),
    (lambda d: d["clock"].update(a=1000.0), "clock.a"),
    (lambda d: d["depth"].update(depth_bias_m=0.5), "'id'"),   # edited by hand: id no longer matches
])
def test_malformed_or_old_files_name_the_field(tmp_path, edit, field):
    doc = _doc()
    edit(doc)
    with pytest.raises(CalibrationError) as info:
        _load(tmp_path, doc)
    msg = str(info.value)
    assert "bad.json" in msg and field in msg


def test_not_json_reports_byte_offset(tmp_path):
    data = full_cal().to_json()
    with pytest.raises(CalibrationError, match=r"bad.json: not valid JSON at byte offset 2 "):
        _load(tmp_path, data[:2] + b"@" + data[2:])
    with pytest.raises(CalibrationError, match=r"bad.json: not UTF-8 text at byte offset 5"):
        _load(tmp_path, data[:5] + b"\xff" + data[5:])
    with pytest.raises(CalibrationError, match="top level"):
        _load(tmp_path, b"[1, 2]")
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "nope.json")


def test_marker_mask_hue_wraps():
    red = MarkerColourModel(hue_center_deg=0, hue_halfwidth_deg=20, sat_min=0.5, val_min=0.2)
    img = np.array([[[255, 10, 30], [255, 40, 0], [30, 255, 30], [200, 190, 190]]], dtype=np.uint8)
    np.testing.assert_array_equal(red.mask(img)[0], [True, True, False, False])


def test_saved_file_gets_the_umask_mode(tmp_path):
    old = os.umask(0o027)
    try:
        path = save_calibration(full_cal(), tmp_path / "sub" / "cal.json")
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o640
    assert load_calibration(path) == full_cal()
