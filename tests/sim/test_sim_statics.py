"""Cosserat statics against closed forms (arc, cantilever, distributed-load sag) and invariants."""

import math

import numpy as np
import pytest

from sim import checks
from sim.statics import StaticsModel
from tdcr.loads import Load
from tdcr.robot import ConfigError, RobotConfig

N = 16   # small discretisation keeps the suite fast; the benchmark reports the default


def _rz(deg):
    a = math.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return T


def test_unloaded_arc_tip_within_half_percent_of_length():
    assert checks.arc_error_rel(n_segments=N) < 0.005


def test_unloaded_arc_whole_backbone_and_frames():
    rb = RobotConfig()
    q = checks.bend_to_q(rb, math.radians(50.0), math.radians(30.0))
    shape = StaticsModel(rb, "free", gravity=0.0, n_segments=N).solve_displacements(q)
    tau = checks.arc_tensions_from_displacements(rb, q)
    u = checks.arc_curvature_from_tensions(rb, tau)
    s = np.linspace(0.0, rb.length, 41)                     # between nodes too (interpolation)
    expect = checks.arc_points(u, s)
    assert np.abs(shape.points_at(s) - expect).max() < 0.005 * rb.length
    np.testing.assert_allclose(shape.tension, tau, rtol=1e-6, atol=1e-9)
    R = shape.frames_at(s)
    np.testing.assert_allclose(R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-9)
    # tangent = derivative of the analytic arc
    d = checks.arc_points(u, s + 1e-6) - checks.arc_points(u, s - 1e-6)
    np.testing.assert_allclose(R[:, :, 2], d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-6)
    # the bend goes the commanded way: towards phi = 30 deg in the base xy plane
    assert math.degrees(math.atan2(shape.tip[1], shape.tip[0])) == pytest.approx(30.0, abs=0.01)


def test_small_tip_force_matches_cantilever_within_2_percent():
    assert checks.cantilever_error_rel(n_segments=N) < 0.02


def test_distributed_weight_sag_of_horizontal_rod():
    """Rod mounted horizontally (base z along world x): tip sag w L^4 / (8 E I), weightless disks."""
    rb = RobotConfig(disk_mass=0.0)
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]           # base z -> world +x, base x -> world -z
    shape = StaticsModel(rb, "free", world_T_base=T, n_segments=N).solve_tensions(np.zeros(4))
    w = rb.mass_per_length * 9.81
    sag = w * rb.length ** 4 / (8 * rb.bending_stiffness)
    tip_world = T[:3, :3] @ shape.tip
    assert -tip_world[2] == pytest.approx(sag, rel=0.02)


def test_load_direction_follows_world_frame():
    rb = RobotConfig()
    for yaw in (0.0, 90.0):
        T = _rz(yaw)
        model = StaticsModel(rb, "fe1", world_T_base=T, n_segments=N)
        tip_world = T[:3, :3] @ model.solve_tensions(np.zeros(4)).tip      # slack tendons: bare rod
        assert tip_world[0] > 5e-3                  # 10 g pull along +x world: ~11 mm
        assert abs(tip_world[1]) < 1e-6
        held = T[:3, :3] @ model.solve_displacements(np.zeros(4)).tip      # tendons held at zero
        assert 1e-3 < held[0] < 0.5 * tip_world[0]  # the stretched tendon stiffens the robot


def test_tendons_cannot_push_and_antagonist_resists():
    rb = RobotConfig()
    model = StaticsModel(rb, "free", gravity=0.0, n_segments=N)
    slack = model.solve_displacements([-1e-3, -2e-3, -1e-3, -0.5e-3])
    assert np.all(slack.tension == 0.0)
    np.testing.assert_allclose(slack.tip, [0, 0, rb.length], atol=1e-12)
    q = 3e-3
    paired = model.solve_displacements([q, 0, -q, 0])
    alone = model.solve_displacements([q, 0, 0, 0])            # tendon 3 left fixed: stretched
    assert paired.tension[2] == 0.0 and alone.tension[2] > 0.0
    # closed form: kappa = d k q / (EI + 2 d^2 k L) alone vs d k q / (EI + d^2 k L) paired
    EI, d, k, L = rb.bending_stiffness, rb.tendon_offset, rb.tendon_stiffness, rb.length
    for shape, kappa in ((alone, d * k * q / (EI + 2 * d * d * k * L)),
                         (paired, d * k * q / (EI + d * d * k * L))):
        np.testing.assert_allclose(shape.tip, checks.arc_points([0.0, kappa], [L])[0], atol=1e-6)
    np.testing.assert_allclose(alone.tension, checks.arc_tensions_from_displacements(rb, [q, 0, 0, 0]),
                               rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match="tau"):
        model.solve_tensions([1.0, -0.1, 0, 0])
    with pytest.raises(ValueError, match="q_eff"):
        model.solve_displacements([0.0, 0.0, 0.0])


def test_displacement_and_tension_inputs_agree_under_load():
    rb = RobotConfig()
    model = StaticsModel(rb, "fe2", n_segments=N)
    q = checks.bend_to_q(rb, math.radians(40.0), math.radians(200.0))
    a = model.solve_displacements(q)
    b = model.solve_tensions(a.tension)
    np.testing.assert_allclose(b.p, a.p, atol=1e-9)
    taut = a.tension > 1e-6
    np.testing.assert_allclose(b.q_eff[taut], q[taut], atol=1e-9)


def test_warm_start_gives_the_same_answer_as_cold():
    rb = RobotConfig()
    model = StaticsModel(rb, "fe1", n_segments=N)
    qs = checks.trajectory(rb, 40)
    warm = [model.solve_displacements(q).p for q in qs]
    for q, p in zip(qs[::13], warm[::13]):
        model.reset()
        np.testing.assert_allclose(model.solve_displacements(q).p, p, atol=1e-9)


def test_loads_change_the_shape_differently():
    rb = RobotConfig()
    q = checks.bend_to_q(rb, math.radians(30.0), math.radians(90.0))
    tips = {name: StaticsModel(rb, name, n_segments=N).solve_displacements(q).tip
            for name in ("free", "fe1", "fe2", "fe3")}
    for name in ("fe1", "fe2", "fe3"):
        assert np.linalg.norm(tips[name] - tips["free"]) > 0.5e-3
    assert np.linalg.norm(tips["fe1"] - tips["fe2"]) > 1e-3


def test_bad_model_configuration_names_the_field():
    with pytest.raises(ConfigError) as ei:
        StaticsModel(RobotConfig(), Load("x", 0.01, (1.0, 0, 0), attach_s=0.15))
    assert ei.value.field == "load.attach_s"
    with pytest.raises(ConfigError) as ei:
        StaticsModel(RobotConfig(), "heavy")
    assert ei.value.field == "load"
    with pytest.raises(ConfigError) as ei:
        StaticsModel(RobotConfig(length=-0.1))
    assert ei.value.field == "robot.length"
    with pytest.raises(ConfigError) as ei:
        StaticsModel(RobotConfig(), world_T_base=np.zeros((4, 4)))
    assert ei.value.field == "world_T_base"


def test_shooting_agrees_with_independent_energy_minimisation():
    """Loaded, out-of-plane bends (torsion appears): the moment-balance shooting solution and a
    potential-energy minimiser over piecewise-constant curvatures find the same shape; the test
    has the power to see the tendon-direction term (the tangent approximation is 10x off)."""
    case = (("fe2", 40.0, 30.0),)
    exact = checks.energy_error_mm(n_segments=N, ref_segments=20, cases=case)
    approx = checks.energy_error_mm(n_segments=N, ref_segments=20, cases=case,
                                    exact_tendon_direction=False)
    assert exact < 0.02
    assert approx > 2 * exact


def test_extensible_rod_arc_is_shortened_by_the_tendon_compression():
    """Cosserat with shear and extension: tendon tension tau compresses the rod by tau / EA and
    the arc keeps its curvature per reference length, tau d / EI."""
    rb = RobotConfig(youngs_modulus=2e9)               # a soft rod, so compression is visible
    tau = 0.5
    model = StaticsModel(rb, "free", gravity=0.0, n_segments=N, shear_extension=True)
    shape = model.solve_tensions([tau, 0.0, 0.0, 0.0])
    v3 = 1.0 - tau / rb.axial_stiffness
    kappa = tau * rb.tendon_offset / rb.bending_stiffness
    theta, rho = kappa * rb.length, v3 / kappa
    np.testing.assert_allclose(shape.tip, [rho * (1 - math.cos(theta)), 0.0, rho * math.sin(theta)],
                               atol=1e-9)
    rigid = StaticsModel(rb, "free", gravity=0.0, n_segments=N).solve_tensions([tau, 0, 0, 0])
    assert np.linalg.norm(shape.tip - rigid.tip) > 1e-6     # the option does something


def test_stationary_pulley_wire_points_at_the_pulley():
    """follow_pulley: the solved wire force points from the attachment to the fixed pulley, and
    the fixed-direction solver given that force finds the same shape."""
    import dataclasses

    from tdcr.loads import load_preset

    rb = RobotConfig()
    load = dataclasses.replace(load_preset("fe1"), follow_pulley=True, pulley_distance=0.08)
    model = StaticsModel(rb, load, n_segments=N)
    q = checks.bend_to_q(rb, math.radians(45.0), math.radians(60.0))
    shape = model.solve_displacements(q)
    w = model.pulley_base - shape.tip
    np.testing.assert_allclose(shape.load_force, load.mass_kg * 9.81 * w / np.linalg.norm(w), atol=1e-9)
    turned = math.degrees(math.acos(shape.load_force @ [1.0, 0.0, 0.0] / np.linalg.norm(shape.load_force)))
    assert turned > 10.0                                   # the wire really turned with the tip
    fixed = Load("fixed", load.mass_kg, tuple(shape.load_force / np.linalg.norm(shape.load_force)))
    again = StaticsModel(rb, fixed, n_segments=N).solve_displacements(q)
    np.testing.assert_allclose(again.p, shape.p, atol=1e-9)


def test_stationary_pulley_agrees_with_energy_minimisation():
    """The hanging mass's potential m g |pulley - p_att| in the energy reference."""
    import dataclasses

    from tdcr.loads import load_preset

    load = dataclasses.replace(load_preset("fe2"), follow_pulley=True, pulley_distance=0.06)
    assert checks.energy_error_mm(n_segments=N, ref_segments=20, cases=((load, 45.0, 100.0),)) < 0.02


def test_point_force_load_and_pickling():
    import pickle

    rb = RobotConfig(disk_mass=0.0, backbone_density=0.0)
    F = np.array([0.0, 2e-3, 0.0])
    load = Load.point_force(F, attach_s=0.05)
    np.testing.assert_allclose(load.force_world(), F)
    model = StaticsModel(rb, load, n_segments=N)
    tip = model.solve_tensions(np.zeros(4)).tip
    # force at mid-length a: tip deflection F a^2 (3 L - a) / (6 EI)
    a, L, EI = 0.05, rb.length, rb.bending_stiffness
    assert tip[1] == pytest.approx(2e-3 * a * a * (3 * L - a) / (6 * EI), rel=0.01)
    clone = pickle.loads(pickle.dumps(model))
    np.testing.assert_allclose(clone.solve_tensions(np.zeros(4)).tip, tip, atol=1e-12)
    with pytest.raises(ConfigError) as ei:
        Load.point_force([1.0, 0.0])
    assert ei.value.field == "load.force_world"


def test_high_tension_fight_agrees_with_energy_minimisation():
    """All four tendons pulled against each other (70-80 N): the tendon-direction term is large
    (tau d^2 ~ GJ), where a fixed-point iteration on it would diverge; still the same shape as
    the energy minimiser."""
    rb = RobotConfig()
    q = np.array([0.006, 0.004, 0.002, 0.003])
    shape = StaticsModel(rb, "fe1", n_segments=N).solve_displacements(q)
    assert shape.tension.min() > 50.0
    ref = checks.energy_reference(rb, "fe1", q, n_segments=20)
    assert np.linalg.norm(shape.tip - ref[-1]) < 2e-5
