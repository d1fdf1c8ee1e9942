"""The robot's hard limits: a motion program's `limits:` only tighten them, and nothing that
moves the rig (a session, live estimation's session, the controller calibration) goes beyond."""

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest

from capture.program import ProgramError, load_program, parse_program, robot_limits
from tdcr.robot import ConfigError, RobotConfig

from fixtures.capture_standins import stub_rig

ROOT = Path(__file__).parents[2]


def test_the_robot_description_carries_hard_limits_in_si():
    rb = RobotConfig()
    d = rb.to_dict()
    assert d["max_tendon_q"] == pytest.approx(0.015) and d["max_tendon_speed"] == pytest.approx(0.030)
    assert d["max_bend"] == pytest.approx(1.5707963, rel=1e-6)          # radians in the file
    assert RobotConfig.from_dict(d) == rb
    for key, value in (("max_tendon_q", 0.0), ("max_tendon_speed", -1.0), ("max_bend", float("inf"))):
        with pytest.raises(ConfigError, match=f"robot.{key}"):
            RobotConfig.from_dict({**d, key: value})
    assert robot_limits(rb) == pytest.approx({"max_bend_deg": 90.0, "max_q_m": 0.015, "max_speed_m_s": 0.030})


@pytest.mark.parametrize("path", sorted((ROOT / "programs").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_program_is_within_the_default_robot(path):
    rb = RobotConfig()
    prog = load_program(path).for_robot(rb)
    traj = prog.compile(rb.tendon_offset)
    assert abs(traj.q).max() <= rb.max_tendon_q


@pytest.mark.parametrize("limits, needle", [
    ("{max_bend_deg: 720, max_q_m: 0.5}", "max_bend_deg 720 deg is above the robot's hard limit of 90 deg"),
    ("{max_q_m: 0.5}", "max_q_m 0.5 m is above the robot's hard limit of 0.015 m"),
    ("{max_speed_m_s: 5}", "max_speed_m_s 5 m/s is above the robot's hard limit of 0.03 m/s"),
])
def test_a_program_cannot_raise_its_limits_above_the_robot(limits, needle):
    """The probe of issue 21: limits raised in the program itself were accepted and run."""
    src = f"name: wild\nlimits: {limits}\nsteps:\n  - {{bend_deg: 700, speed_deg_s: 50}}\n"
    if "max_bend_deg" not in limits:
        src = src.replace("bend_deg: 700", "bend_deg: 30")
    with pytest.raises(ProgramError, match="wild.yaml: limits: ") as ei:
        parse_program(src, "wild.yaml").compile(0.006)           # against the default robot
    assert needle in str(ei.value)
    with pytest.raises(ProgramError, match="above the robot's hard limit"):
        parse_program(src, "wild.yaml").for_robot(RobotConfig().to_dict())


def test_limits_the_program_leaves_out_are_the_robots_when_those_are_tighter():
    src = "name: p\nsteps:\n  - {bend_deg: 40, direction_deg: 0, speed_deg_s: 20}\n"
    prog = parse_program(src, "p.yaml")
    prog.for_robot(RobotConfig()).compile(0.006)                   # 4.2 mm: fine on the default robot
    small = RobotConfig(max_tendon_q=0.004)
    with pytest.raises(ProgramError) as ei:
        prog.for_robot(small).compile(0.006)
    msg = str(ei.value)
    assert "p.yaml: steps[0]" in msg and "4.000 mm" in msg and "robot's hard limit, robot.max_tendon_q" in msg
    stiff = RobotConfig(max_bend=0.5)                              # 28.6 deg
    with pytest.raises(ProgramError, match=r"steps\[0\]: bend_deg 40 exceeds the limit of \+-28.6479 deg "
                                           r"\(the robot's hard limit, robot.max_bend\)"):
        prog.for_robot(stiff).compile(0.006)
    # a program's own tighter limit stays in force
    tight = parse_program("name: p\nlimits: {max_q_m: 0.003}\nsteps:\n  - {bend_deg: 30, speed_deg_s: 20}\n", "t")
    assert tight.for_robot(RobotConfig()).limits.max_q_m == 0.003


def test_a_step_too_fast_for_the_robot_is_named():
    src = ("name: p\nsteps:\n  - {bend_deg: 10, speed_deg_s: 5}\n"
           "  - {bend_deg: 30, direction_deg: 90, speed_deg_s: 50}\n")
    parse_program(src, "p.yaml").for_robot(RobotConfig()).compile(0.006)      # 5.2 mm/s: fine
    slow = RobotConfig(max_tendon_speed=0.004)
    with pytest.raises(ProgramError, match=r"p.yaml: steps\[1\]: tendon speed .* exceeds the limit of 4.00 "
                                           r"mm/s \(the robot's hard limit"):
        parse_program(src, "p.yaml").for_robot(slow).compile(0.006)
    fast_tendons = "name: p\nsteps:\n  - {tendons: [0.002, 0, -0.002, 0], speed_m_s: 0.01}\n"
    with pytest.raises(ProgramError, match=r"steps\[0\]: speed_m_s 0.01 exceeds the limit of 0.004 m/s"):
        parse_program(fast_tendons, "p.yaml").for_robot(slow).compile(0.006)


def test_tendon_targets_beyond_the_robots_bend_are_refused():
    src = "name: p\nsteps:\n  - {tendons: [0.006, 0, -0.006, 0], speed_m_s: 0.005}\n"
    parse_program(src, "p.yaml").compile(0.006)                               # 57 deg: inside 60
    prog = parse_program(src.replace("name: p", "name: p\nlimits: {max_bend_deg: 80}"), "p.yaml")
    with pytest.raises(ProgramError, match=r"max_bend_deg 80 deg is above the robot's hard limit of 45.8366"):
        prog.for_robot(RobotConfig(max_bend=0.8))
    with pytest.raises(ProgramError, match=r"steps\[0\]: the tendon targets bend the robot by 57.3 deg, beyond "
                                           r"the limit of \+-45.8366 deg \(the robot's hard limit"):
        parse_program(src, "p.yaml").for_robot(RobotConfig(max_bend=0.8)).compile(0.006)


def test_the_session_refuses_a_program_beyond_the_rigs_robot_before_anything_moves(tmp_path):
    from capture.daemon import SessionConfig, record
    from tdcr.clock import ScaledClock
    rig = stub_rig(ScaledClock(4.0))
    rig.robot = {**rig.robot, **replace(RobotConfig(), max_tendon_q=0.002).to_dict()}
    closed, opened = [], []
    rig.on_open.append(lambda: opened.append(1))
    rig.on_close.append(lambda: closed.append(1))
    cfg = SessionConfig(program=str(ROOT / "programs/smoke.yaml"), out_dir=str(tmp_path / "rec"), fast=True,
                        min_free_mb=1.0, status=False)
    with pytest.raises(ProgramError, match=r"smoke.yaml: steps\[0\]: tendon 1 target 3.142 mm exceeds the limit "
                                           r"of \+-2.000 mm \(the robot's hard limit"):
        record(cfg, rig)
    assert rig.controller.commands == [] and not opened and closed
    assert not (tmp_path / "rec").exists()


def test_live_estimation_opens_no_session_for_a_program_beyond_the_robot(tmp_path, monkeypatch):
    """`tdcr estimate --rig` builds its session through capture.daemon.open_session."""
    from capture.daemon import SessionConfig, open_session
    from tdcr.clock import ScaledClock
    rig = stub_rig(ScaledClock(4.0))
    closed = []
    rig.on_close.append(lambda: closed.append(1))
    monkeypatch.setattr("capture.rig.make_rig", lambda cfg, clock=None: rig)
    wild = tmp_path / "wild.yaml"
    wild.write_text("name: wild\nlimits: {max_speed_m_s: 5}\nsteps:\n  - {bend_deg: 30, speed_deg_s: 50}\n")
    with pytest.raises(ProgramError, match="max_speed_m_s 5 m/s is above the robot's hard limit"):
        open_session(SessionConfig(program=str(wild), out_dir=str(tmp_path / "rec"), status=False))
    assert closed and rig.controller.commands == []
    got, _run = open_session(SessionConfig(program=str(ROOT / "programs/smoke.yaml"), out_dir=str(tmp_path),
                                           status=False))
    assert got is rig


def test_the_controller_calibration_stays_inside_the_robot():
    from calibration.sim_controller import ControllerCalibrationConfig, calibrate_simulated_controller
    from tdcr.calibration_file import CalibrationError
    world = SimpleNamespace(config=SimpleNamespace(robot=RobotConfig(max_tendon_q=0.003)), motors=None)
    with pytest.raises(CalibrationError, match=r"stroke_m must be in \(0, 0.003\] m .*robot.max_tendon_q"):
        calibrate_simulated_controller(world)          # the default 4 mm stroke: refused, nothing started
    with pytest.raises(CalibrationError, match="stroke_m"):
        calibrate_simulated_controller(SimpleNamespace(config=SimpleNamespace(robot=RobotConfig())),
                                       config=ControllerCalibrationConfig(stroke_m=0.02))
