"""Bad robot / load / hysteresis configuration gets a ConfigError naming the field."""

import json

import pytest

from sim.hysteresis import HysteresisConfig
from tdcr.loads import LOAD_PRESETS, Load, load_preset
from tdcr.robot import ConfigError, RobotConfig


def test_defaults_validate_and_round_trip_through_json():
    rb = RobotConfig().validate()
    d = json.loads(json.dumps(rb.to_dict()))
    assert RobotConfig.from_dict(d) == rb
    assert rb.disk_s[-1] == pytest.approx(rb.length)
    assert len(rb.disk_s) == rb.n_disks


@pytest.mark.parametrize("key, value, field", [
    ("length", -0.1, "robot.length"),
    ("length", 0.0, "robot.length"),
    ("backbone_radius", float("nan"), "robot.backbone_radius"),
    ("youngs_modulus", "60e9", "robot.youngs_modulus"),
    ("poisson_ratio", 0.7, "robot.poisson_ratio"),
    ("n_disks", 0, "robot.n_disks"),
    ("n_disks", 2.5, "robot.n_disks"),
    ("tendon_offset", 0.0004, "robot.tendon_offset"),     # inside the rod
    ("tendon_offset", 0.008, "robot.tendon_offset"),      # outside the disks
    ("disk_thickness", 0.02, "robot.disk_thickness"),     # disks overlap
    ("tendon_angles", [0.0, 1.0, 2.0], "robot.tendon_angles"),
    ("marker_s", [0.0, 0.05, 0.12], "robot.marker_s[2]"),  # off the backbone
    ("marker_s", [0.0, -0.01], "robot.marker_s[1]"),
    ("marker_s", [0.0, 0.05, 0.04], "robot.marker_s[2]"),  # not increasing
    ("marker_s", [], "robot.marker_s"),
    ("tendon_stiffness", -1.0, "robot.tendon_stiffness"),
])
def test_bad_robot_field_is_named(key, value, field):
    d = RobotConfig().to_dict()
    d[key] = value
    with pytest.raises(ConfigError) as ei:
        RobotConfig.from_dict(d, source="rig.yaml")
    assert ei.value.field == field
    assert field in str(ei.value) and "rig.yaml" in str(ei.value)


def test_unknown_robot_key_is_named():
    with pytest.raises(ConfigError) as ei:
        RobotConfig.from_dict({"lenght": 0.1})
    assert ei.value.field == "robot.lenght"


def test_validate_direct_construction():
    with pytest.raises(ConfigError, match="robot.length"):
        RobotConfig(length=-1.0).validate()
    assert isinstance(ConfigError("x", "y"), ValueError)


def test_load_presets_are_distinct_10g_pulls():
    import numpy as np
    assert set(LOAD_PRESETS) == {"free", "fe1", "fe2", "fe3"}
    assert load_preset("free").is_free
    dirs = [np.asarray(load_preset(n).direction_world) for n in ("fe1", "fe2", "fe3")]
    for n in ("fe1", "fe2", "fe3"):
        ld = load_preset(n).validate(length=0.1)
        assert ld.mass_kg == pytest.approx(0.010)
        assert np.linalg.norm(ld.force_world()) == pytest.approx(0.010 * 9.81)
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.dot(dirs[i], dirs[j]) < 0.8       # at least ~37 deg apart


def test_bad_load_fields():
    with pytest.raises(ConfigError) as ei:
        load_preset("fe4")
    assert ei.value.field == "load" and "fe4" in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        Load.from_dict({"mass_kg": -0.01})
    assert ei.value.field == "load.mass_kg"
    with pytest.raises(ConfigError) as ei:
        Load.from_dict({"direction_world": [1.0, 1.0, 0.0]})
    assert ei.value.field == "load.direction_world"
    with pytest.raises(ConfigError) as ei:
        Load(mass_kg=0.01, attach_s=0.2).validate(length=0.1)
    assert ei.value.field == "load.attach_s"
    with pytest.raises(ConfigError) as ei:
        Load.from_dict({"mass": 0.01})
    assert ei.value.field == "load.mass"
    ld = Load.from_dict(load_preset("fe2").to_dict())
    assert ld == load_preset("fe2")


def test_bad_hysteresis_fields():
    with pytest.raises(ConfigError) as ei:
        HysteresisConfig.from_dict({"backlash_m": [0.0, 0.0, -1e-4, 0.0]})
    assert ei.value.field == "hysteresis.backlash_m[2]"
    with pytest.raises(ConfigError) as ei:
        HysteresisConfig.from_dict({"friction_elements": 0})
    assert ei.value.field == "hysteresis.friction_elements"
    with pytest.raises(ConfigError) as ei:
        HysteresisConfig.from_dict({"play": 1})
    assert ei.value.field == "hysteresis.play"
    assert HysteresisConfig.from_dict({"backlash_m": 0.0, "friction_m": 0.0}).is_zero
    cfg = HysteresisConfig()
    assert HysteresisConfig.from_dict(cfg.to_dict()) == cfg
