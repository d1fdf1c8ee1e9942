"""`tdcr rig check` on the simulated rig: all green as it comes, and each injected fault turns its
own check (and only its own) red with a fix."""

from __future__ import annotations

import dataclasses
import re
import threading

import pytest

from tdcr.calibration_file import save_calibration
from capture import rig_check
from capture.rig_check import CheckConfig, run_checks

STREAM_S = 3.0
DAY_NS = 86_400 * 10**9


@pytest.fixture(scope="module")
def sim_cal():
    """The simulated rig's true camera calibration with a colour model fitted on its rendered
    marker pixels (labeling.simcal), stamped now: what a good calibration of this rig holds."""
    import time

    from labeling.simcal import sim_calibration
    from sim.world import SimWorld, WorldConfig

    cal = sim_calibration(SimWorld(WorldConfig()))
    return dataclasses.replace(cal, created_ns=time.time_ns())


def test_the_simulated_rig_is_ready(capsys, tmp_path, sim_cal):
    cal_path = save_calibration(sim_cal, tmp_path / "calibration.json")
    rc = rig_check.main(["check", "--rig", "fake", "--seconds", str(STREAM_S), "--out", str(tmp_path),
                         "--calibration", str(cal_path)])
    out = capsys.readouterr()
    assert rc == 0, out.out
    assert "FAIL" not in out.out and "the rig is ready" in out.err
    for name in ("camera found", "camera USB 3 link", "camera streams at rate", "depth aligned to colour",
                 "controller handshake", "encoder reports", "controller clock fit",
                 "e-stop and faults clear", "calibration matches the rig", "calibration age",
                 "markers visible", "disk space"):
        assert f"ok    {name}" in out.out, name
    assert "5 marker-coloured blobs of 5 markers" in out.out


def test_each_injected_fault_fails_its_check(tmp_path, sim_cal):
    # another rig's calibration, 90 days old, whose marker colour is the opposite hue
    markers = dataclasses.replace(sim_cal.markers, hue_center_deg=(sim_cal.markers.hue_center_deg + 180.0) % 360.0)
    cal = dataclasses.replace(sim_cal, rig_id="another-rig", created_ns=sim_cal.created_ns - 90 * DAY_NS,
                              markers=markers)
    cal_path = save_calibration(cal, tmp_path / "calibration.json")

    def before_open(rig):
        cam = rig.sim.camera                          # a D435 on a USB 2 port
        cam.fake = dataclasses.replace(cam.fake, usb_type="2.1")
        cam.unplug()
        cam.replug()

    fakes = {}

    def after_open(rig):
        fakes["camera"] = rig.sim.camera
        threading.Timer(1.0, rig.sim.camera.drop_frames, (3,)).start()     # once frames flow
        ctrl = rig.sim.controller
        threading.Timer(1.0, ctrl.drop_next, (7,)).start()
        ctrl.cfg = dataclasses.replace(ctrl.cfg, mcu_jitter_us=3000.0)    # a bad PING time stamp
        ctrl.press_estop()

    cfg = CheckConfig(stream_s=STREAM_S, calibration=str(cal_path), out_dir=str(tmp_path),
                      program_s=1e9)                   # no disk holds 4 PB
    checks = {c.name: c for c in run_checks(cfg, before_open, after_open)}
    failed = {n for n, c in checks.items() if not c.ok}
    assert failed == {"camera USB 3 link", "camera streams at rate", "encoder reports",
                      "controller clock fit", "e-stop and faults clear", "calibration matches the rig",
                      "calibration age", "markers visible", "disk space"}, {n: c.detail for n, c in checks.items()}
    assert all(checks[n].fix for n in failed)
    assert "USB 2.1" in checks["camera USB 3 link"].detail
    # the 3 injected, and any the fake skipped because a loaded host rendered them too late
    assert fakes["camera"].stats["dropped_injected"] == 3
    assert int(re.search(r"(\d+) dropped", checks["camera streams at rate"].detail)[1]) >= 3
    assert "7 lost" in checks["encoder reports"].detail
    # the jittered PING stamps show in the fit, unless a loaded host left too few fast exchanges
    # to fit at all (which fails the same check, for the reason it names)
    fit = re.search(r"residual ([0-9.]+) ms over (\d+) exchanges", checks["controller clock fit"].detail)
    assert float(fit[1]) > 0.5 or int(fit[2]) < cfg.min_clock_exchanges, checks["controller clock fit"].detail
    assert "ESTOP" in checks["e-stop and faults clear"].detail
    assert "'another-rig'" in checks["calibration matches the rig"].detail
    assert "90." in checks["calibration age"].detail and "tdcr calibrate check" in checks["calibration age"].fix
    assert checks["markers visible"].detail.startswith("0 marker-coloured blobs of 5")
    table = rig_check.format_table(list(checks.values()))
    assert table.count("FAIL") == len(failed) and table.count("fix:") == len(failed)


def test_a_controller_that_refuses_the_handshake(monkeypatch, tmp_path):
    """Another major protocol version: opening fails, the check says so and what to do."""
    from capture.motors import protocol as P

    def before_open(rig):
        monkeypatch.setattr(P, "PROTOCOL_MAJOR", 2)   # the emulator answers as a firmware 2.x

    checks = run_checks(CheckConfig(stream_s=STREAM_S, out_dir=str(tmp_path)), before_open)
    assert not checks[0].ok and checks[0].name == "devices open"
    assert "ERR_VERSION" in checks[0].detail and checks[0].fix
    assert rig_check.format_table(checks).startswith("FAIL")
