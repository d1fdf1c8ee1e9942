"""The optional camera latency of calibration.json: older files keep their id, the rig applies it."""

import numpy as np

from capture.rig import Rig, apply_calibration
from tdcr.calibration_file import Calibration, LatencyCal


class _Cam:
    def __init__(self):
        self.latency = None

    def open(self):
        pass

    def set_latency(self, s):
        self.latency = s

    def depth_scale(self):
        return 1e-4


class _Ctrl:
    def open(self):
        pass


def test_latency_section_is_optional_and_round_trips():
    base = Calibration(rig_id="r", created_ns=1)
    assert "latency" not in base.to_dict()          # files without it are byte-identical
    cal = base.with_(latency=LatencyCal(camera_latency_s=0.0312, offset_quantile=0.1, n_frames=300,
                                        method="led"))
    back = Calibration.from_json(cal.to_json())
    assert back.latency == cal.latency and back.id == cal.id != base.id


def test_rig_applies_calibrated_latency_on_open():
    cal = Calibration(rig_id="r", created_ns=1, latency=LatencyCal(camera_latency_s=0.0312))
    rig = Rig(rig_id="r", kind="real", clock=None, camera=_Cam(), controller=_Ctrl(), robot={},
              tendon_radius_m=0.006)
    apply_calibration(rig, cal, "cal.json")
    rig.open()
    assert np.isclose(rig.camera.latency, 0.0312)


def test_latency_out_of_range_is_refused():
    import pytest

    from tdcr.calibration_file import CalibrationError
    doc = Calibration(rig_id="r", created_ns=1, latency=LatencyCal()).to_dict()
    doc.pop("id")
    doc["latency"]["camera_latency_s"] = 2.0
    with pytest.raises(CalibrationError, match="latency.camera_latency_s"):
        Calibration.from_dict(doc, "x.json")
