import json

import numpy as np
import pytest

from capture.daemon import SessionConfig
from capture.rig import RigError, load_rig_yaml, make_rig
from tdcr.calibration_file import Calibration, EncoderCal, ExtrinsicsCal, save_calibration


def _cal(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [0.0, -0.3, 0.05]
    cal = Calibration(rig_id="lab", created_ns=1, extrinsics=ExtrinsicsCal.from_matrix(T),
                      encoders=EncoderCal(counts_per_m=(100_000.0,) * 4, zero_counts=(5, 6, 7, 8)))
    return save_calibration(cal, tmp_path / "calib" / "lab.json"), cal


def test_rig_yaml_builds_devices_without_opening_them(tmp_path):
    path, cal = _cal(tmp_path)
    rig_yaml = tmp_path / "rig.yaml"
    rig_yaml.write_text("rig_id: lab\ncamera: {serial: '123456789012', fps: 60}\n"
                        "controller: {port: /dev/ttyNOPE0}\ncalibration: calib/lab.json\n"
                        "robot: {tendon_offset: 0.005, length: 0.12}\n")
    rig = load_rig_yaml(rig_yaml, SessionConfig(rig=str(rig_yaml), load="fe1"))
    assert rig.kind == "real" and rig.rig_id == "lab" and rig.tendon_radius_m == 0.005
    assert rig.robot["length"] == 0.12
    assert rig.camera.cfg.serial == "123456789012" and rig.camera.cfg.fps == 60
    assert rig.controller.cfg.port == "/dev/ttyNOPE0"
    assert rig.controller.cfg.counts_per_m == (100_000.0,) * 4 and rig.controller.cfg.zero_counts == (5, 6, 7, 8)
    assert rig.calibration_id == cal.id and json.loads(rig.calibration_json)["rig_id"] == "lab"
    assert np.allclose(rig.base_T_camera[:3, 3], [0.0, -0.3, 0.05])
    assert json.loads(rig.load_detail)["mass_kg"] > 0


@pytest.mark.parametrize("text, needle", [
    ("camera: {}\n", "'rig_id' must be a non-empty string"),
    ("rig_id: x\nmotor: {}\n", "unknown field(s) ['motor']"),
    ("rig_id: x\ncontroller: {baud: 1}\n", "controller: unknown field(s) ['baud']"),
    ("rig_id: x\nrobot: {tendon_offset: -1}\n", "robot"),
    ("rig_id: x\ncalibration: missing.json\n", "missing.json"),
    ("rig_id: [\n", "not valid YAML"),
])
def test_bad_rig_yaml_names_the_file_and_field(tmp_path, text, needle):
    p = tmp_path / "rig.yaml"
    p.write_text(text)
    with pytest.raises(ValueError) as ei:
        load_rig_yaml(p, SessionConfig(rig=str(p)))
    assert needle in str(ei.value) and ("rig.yaml" in str(ei.value) or "missing.json" in str(ei.value))


def test_fast_is_for_the_simulated_rig_only(tmp_path):
    with pytest.raises(RigError, match="--fast"):
        make_rig(SessionConfig(rig=str(tmp_path / "rig.yaml"), fast=True))


def test_fast_clock_stands_while_the_world_is_built(monkeypatch):
    """A cold numba cache compiles for ~20 s inside SimWorld(); a paced clock must not run on
    meanwhile (at 8x that was minutes of simulated time, past the motors' kept history)."""
    import time

    import sim.world
    from capture.sim_rig import make_fake_rig

    built = {}
    real_init = sim.world.SimWorld.__init__

    def slow_init(self, config=None, clock=None):
        real_init(self, config, clock)
        if clock is not None:                     # the session's world (not the marker-colour one)
            built["t"] = clock.now_ns()
        time.sleep(0.3)                           # stands in for the compiler

    monkeypatch.setattr(sim.world.SimWorld, "__init__", slow_init)
    rig = make_fake_rig(SessionConfig(rig="fake", fast=True, fast_factor=50.0, status=False))
    try:
        assert rig.clock.factor == 50.0
        # 0.3 s of wall time at 50x would be 15 s of simulated time; standing, it is ~none
        assert rig.clock.now_ns() - built["t"] < 2e9
    finally:
        for fn in rig.on_close:
            fn()


def test_the_real_rig_never_loads_the_simulator(tmp_path):
    """capture.rig builds a real rig without importing sim/ (a lab machine needs no renderer),
    and the rig has none of the simulated rig's extras."""
    import subprocess
    import sys

    rig_yaml = tmp_path / "rig.yaml"
    rig_yaml.write_text("rig_id: lab\ncontroller: {port: /dev/ttyNOPE0}\nrobot: {tendon_offset: 0.005}\n")
    code = ("import sys\nfrom capture.daemon import SessionConfig\nfrom capture.rig import load_rig_yaml\n"
            f"rig = load_rig_yaml({str(rig_yaml)!r}, SessionConfig(rig={str(rig_yaml)!r}, load='fe1'))\n"
            "assert rig.sim is None and rig.truth is None and rig.settle is None\n"
            "print(sorted(m for m in sys.modules if m == 'sim' or m.startswith('sim.')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
