import math

import numpy as np
import pytest

from capture.program import ProgramError, bend_to_q, load_program, parse_program, q_to_bend


def test_cycles_is_the_papers_protocol():
    prog = load_program("programs/cycles.yaml")
    traj = prog.compile(tendon_radius_m=0.006)
    assert prog.name == "cycles" and prog.repeat == 5
    assert len(traj.cycle_starts) == 5
    frames = traj.duration_s * 30
    assert 860 <= frames <= 900, frames
    # bending within +-60 deg and several directions
    ts = np.linspace(0, traj.duration_s, 3000)
    bends = [q_to_bend(traj.q_at(t), 0.006) for t in ts]
    theta = np.degrees([b for b, _ in bends])
    assert theta.max() == pytest.approx(60.0, abs=1e-6)
    dirs = {round(math.degrees(d)) % 180 for b, d in bends if math.degrees(b) > 59.9}
    assert len(dirs) == 5                       # five bending planes (ten directions)
    assert len(prog.sha256) == 64


def test_constant_curvature_relation():
    r = 0.006
    q = bend_to_q(math.radians(30), math.radians(90), r)
    assert q == pytest.approx([0.0, r * math.radians(30), 0.0, -r * math.radians(30)], abs=1e-12)
    b, d = q_to_bend(bend_to_q(0.7, 2.1, r), r)
    assert (b, d) == pytest.approx((0.7, 2.1))


def test_trajectory_is_linear_in_tendon_space_and_respects_speed():
    prog = parse_program("""
name: t
steps:
  - {bend_deg: 40, direction_deg: 0, speed_deg_s: 20, dwell_s: 0.5}
""")
    traj = prog.compile(0.005)
    assert traj.duration_s == pytest.approx(2.5)
    assert traj.q_at(1.0)[0] == pytest.approx(0.005 * math.radians(20))
    assert traj.q_at(2.2)[0] == pytest.approx(0.005 * math.radians(40))
    assert traj.speed_at(0.5) == pytest.approx(0.005 * math.radians(20))
    assert traj.speed_at(2.2) == 0.0


@pytest.mark.parametrize("body, needle", [
    ("steps:\n  - {bend_deg: 75, speed_deg_s: 10}", "steps[0]: bend_deg 75 exceeds"),
    ("steps:\n  - {tendons: [0.002, 0, 0.002, 0], speed_m_s: 0.001}", "both pulled"),
    ("steps:\n  - {tendons: [-0.002, 0, -0.002, 0], speed_m_s: 0.001}", "both released"),
    ("steps:\n  - {tendons: [0.02, 0, -0.02, 0], speed_m_s: 0.001}", "tendon 1 target 20.000 mm exceeds"),
    ("steps:\n  - {bend_deg: 10, speed_deg_s: 10, wait: 1}", "unknown field(s) ['wait']"),
    ("steps:\n  - {bend_deg: 10}", "'speed_deg_s' is required"),
    ("steps:\n  - {bend_deg: 10, speed_deg_s: -1}", "must be > 0"),
    ("steps:\n  - {bend_deg: 60, speed_deg_s: 600}", "exceeds the limit"),
    ("steps:\n  - {bend_deg: 10, tendons: [0,0,0,0], speed_deg_s: 1}", "exactly one of"),
    ("steps: []", "non-empty list"),
])
def test_invalid_programs_are_refused_naming_file_and_field(body, needle):
    with pytest.raises(ProgramError) as ei:
        parse_program("name: bad\n" + body, "programs/bad.yaml").compile(0.006)
    assert needle in str(ei.value)
    assert "programs/bad.yaml" in str(ei.value)


def test_repeat_rotation_and_error_names_the_repeat():
    with pytest.raises(ProgramError, match=r"steps\[0\] \(repeat 1\)"):
        parse_program("name: x\nrepeat: 2\nsteps:\n  - {bend_deg: 61, speed_deg_s: 5}\n", "p.yaml")
    prog = parse_program("name: x\nrepeat: 2\nrotate_deg_per_repeat: 90\n"
                         "steps:\n  - {bend_deg: 30, direction_deg: 0, speed_deg_s: 30}\n")
    assert [s.direction_deg for s in prog.steps] == [0.0, 90.0]


def test_unreadable_and_bad_yaml(tmp_path):
    with pytest.raises(ProgramError, match="cannot read"):
        load_program(tmp_path / "missing.yaml")
    p = tmp_path / "x.yaml"
    p.write_text("name: [unclosed\n")
    with pytest.raises(ProgramError, match="not valid YAML"):
        load_program(p)


def test_q_at_is_np_interp_bit_for_bit():
    """q_at's cached tables give exactly np.interp per tendon: between, on and next to knots,
    outside the program (clamped), over a zero-length segment, and after t/q are replaced."""
    from capture.program import Trajectory

    def reference(tr, t_s):
        t_s = min(max(t_s, 0.0), tr.duration_s)
        return np.array([np.interp(t_s, tr.t, tr.q[:, i]) for i in range(4)])

    rng = np.random.default_rng(3)
    t = np.array([0.0, 0.5, 0.5, 1.25, 2.0, 3.5, 3.5])
    tr = Trajectory(t, rng.normal(0.0, 0.004, (len(t), 4)))
    ts = np.concatenate([rng.uniform(-0.5, 4.0, 3000), t, np.nextafter(t, -np.inf), np.nextafter(t, np.inf)])
    for x in ts:
        assert np.array_equal(tr.q_at(float(x)), reference(tr, float(x))), x
    assert np.isnan(tr.q_at(float("nan"))).all()
    tr.q = tr.q * 2.0                                  # a new array: the tables follow
    for x in ts[:200]:
        assert np.array_equal(tr.q_at(float(x)), reference(tr, float(x))), x
