"""Motion programs: YAML descriptions of what the tendons do during a session.

A program is a list of steps, each either a bending target (angle and direction of the
constant-curvature bend) or explicit tendon targets, reached at a given speed and held for a
dwell time. It is validated completely (limits, tendon antagonism, speeds) before anything moves,
then compiled into a piecewise-linear tendon trajectory that the daemon streams to the controller.

The robot description (tdcr.robot.RobotConfig: robot.json) carries hard limits on tendon
displacement, tendon speed and bend. A program's own `limits:` may only tighten them: a limit it
leaves out is the smaller of its default and the robot's, one it sets above the robot's is refused
(`Program.for_robot`), and every step is checked against the limits in force.

Bending maps to tendons by the constant-curvature relation q_i = r * theta * cos(phi - a_i),
a_i = (i-1) * 90 deg: linear in the bend vector (theta cos phi, theta sin phi), so interpolating
that vector linearly interpolates the tendon displacements linearly too.
"""

from __future__ import annotations

import bisect
import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from tdcr.robot import ConfigError, RobotConfig

N_TENDONS = 4
TENDON_ANGLES = np.deg2rad([0.0, 90.0, 180.0, 270.0])
DEFAULT_TENDON_RADIUS_M = 0.004


class ProgramError(ValueError):
    """An invalid motion program; the message names the file and the field."""


@dataclass(frozen=True)
class Limits:
    max_bend_deg: float = 60.0
    max_q_m: float = 0.010            # |tendon displacement| limit
    max_speed_m_s: float = 0.030      # per-tendon speed limit
    max_cocontraction_m: float = 0.0005  # q_i + q_opposite may not exceed this (both pulled)
    max_slack_m: float = 0.0005       # -(q_i + q_opposite) may not exceed this (both released)


# program limit -> (robot field, robot value -> program unit, unit)
_HARD = {"max_bend_deg": ("max_bend", math.degrees, "deg"),
         "max_q_m": ("max_tendon_q", float, "m"),
         "max_speed_m_s": ("max_tendon_speed", float, "m/s")}


def robot_limits(robot: RobotConfig | Mapping[str, Any] | None) -> dict[str, float]:
    """The robot's hard limits in the program's units (`Limits` field -> value)."""
    if robot is None:
        robot = RobotConfig()
    elif not isinstance(robot, RobotConfig):
        try:
            robot = RobotConfig.from_dict(robot)
        except ConfigError as exc:
            raise ProgramError(f"robot description: {exc}") from exc
    return {name: conv(getattr(robot, field_)) for name, (field_, conv, _) in _HARD.items()}


@dataclass(frozen=True)
class Step:
    """One target, reached at `speed` then held for `dwell_s`."""

    kind: str                          # "bend" | "tendons"
    bend_deg: float = 0.0
    direction_deg: float = 0.0
    q: tuple[float, ...] = ()
    speed: float = 0.0                 # deg/s for bend, m/s for tendons
    dwell_s: float = 0.0
    where: str = ""                    # "steps[3] (repeat 2)" for error messages


@dataclass
class Trajectory:
    """Piecewise-linear tendon displacement over time (seconds from program start)."""

    t: np.ndarray                      # [N] knot times, s, non-decreasing
    q: np.ndarray                      # [N, 4] knot displacements, m
    cycle_starts: list[float] = field(default_factory=list)
    segment_where: list[str] = field(default_factory=list)   # [N-1] the step each segment belongs to

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    def q_at(self, t_s: float) -> np.ndarray:
        """np.interp of each tendon at t_s (clamped to [0, duration]), bit for bit: the knots,
        rows and segment slopes are Python floats computed once, so a call (the program thread
        asks 50 times a second) is one bisect and four multiply-adds instead of four np.interp."""
        t_s = min(max(t_s, 0.0), self.duration_s)
        knots, rows, slopes = self._interp_tables()
        if t_s != t_s:                                # NaN: np.interp returns it
            return np.full(N_TENDONS, t_s)
        if t_s >= knots[-1]:
            return np.array(rows[-1])
        j = bisect.bisect_right(knots, t_s) - 1
        if j < 0:
            return np.array(rows[0])
        t0 = knots[j]
        if t0 == t_s:                                 # on a knot: its value (as np.interp)
            return np.array(rows[j])
        y0, y1 = rows[j], rows[j + 1]
        out = []
        for s, a, b in zip(slopes[j], y0, y1):
            v = s * (t_s - t0) + a
            if v != v:                                # np.interp's NaN fallbacks
                v = s * (t_s - knots[j + 1]) + b
                if v != v and a == b:
                    v = a
            out.append(v)
        return np.array(out)

    def _interp_tables(self) -> tuple[list[float], list[tuple[float, ...]], list[tuple[float, ...]]]:
        """(knot times, knot rows, per-segment slopes) of the current t and q, cached while
        those arrays stay the same objects (a Trajectory is built once and not mutated)."""
        cache = self.__dict__.get("_interp_cache")
        if cache is None or cache[0] is not self.t or cache[1] is not self.q:
            knots = [float(v) for v in self.t]
            rows = [tuple(float(v) for v in r) for r in self.q]
            slopes = []
            for j in range(len(knots) - 1):
                dt = knots[j + 1] - knots[j]
                # a zero-length segment is never interpolated in (t_s lands on its end knot)
                slopes.append(tuple((b - a) / dt if dt else 0.0 for a, b in zip(rows[j], rows[j + 1])))
            cache = (self.t, self.q, knots, rows, slopes)
            self.__dict__["_interp_cache"] = cache
        return cache[2], cache[3], cache[4]

    def speed_at(self, t_s: float) -> float:
        """Largest tendon speed (m/s) of the segment containing t_s; 0 while dwelling."""
        i = int(np.searchsorted(self.t, t_s, side="right")) - 1
        if i < 0 or i >= len(self.t) - 1:
            return 0.0
        dt = self.t[i + 1] - self.t[i]
        return 0.0 if dt <= 0 else float(np.max(np.abs(self.q[i + 1] - self.q[i])) / dt)

    def cycle_at(self, t_s: float) -> int:
        return max(0, int(np.searchsorted(self.cycle_starts, t_s, side="right")) - 1)


@dataclass
class Program:
    name: str
    description: str
    steps: list[Step]                  # already expanded over repeats
    limits: Limits
    start_dwell_s: float
    repeat: int
    rate_hz: float                     # how often targets are streamed to the controller
    tendon_radius_m: float | None      # None: take the robot description's
    source: bytes                      # the YAML as read (hashed, attached to recordings)
    path: str = "<string>"
    limits_given: frozenset[str] = frozenset()   # the `limits:` fields the YAML sets
    hard_limits: dict[str, float] | None = None  # the robot's (for_robot), program units

    def for_robot(self, robot: RobotConfig | Mapping[str, Any] | None) -> "Program":
        """This program with the limits in force on `robot`: a limit the YAML leaves out is the
        smaller of the default and the robot's; one it sets above the robot's is refused."""
        hard = robot_limits(robot)
        kw = {}
        for name, value in hard.items():
            mine = getattr(self.limits, name)
            unit = _HARD[name][2]
            if name in self.limits_given and mine > value * (1 + 1e-9):
                raise ProgramError(f"{self.path}: limits: {name} {mine:g} {unit} is above the robot's "
                                   f"hard limit of {value:g} {unit} (robot.{_HARD[name][0]}); a program's "
                                   f"limits may only tighten the robot's")
            kw[name] = min(mine, value)
        return dataclasses.replace(self, limits=dataclasses.replace(self.limits, **kw), hard_limits=hard)

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.source).hexdigest()

    def compile(self, tendon_radius_m: float | None = None) -> Trajectory:
        """Validated trajectory; `tendon_radius_m` overrides the program's (from the robot).

        Checked against `self.limits`; a program not yet bound to a robot (`for_robot`) is
        checked against the default robot's hard limits too."""
        if self.hard_limits is None:
            return self.for_robot(None).compile(tendon_radius_m)
        r = tendon_radius_m if tendon_radius_m is not None else self.tendon_radius_m
        if r is None:
            r = DEFAULT_TENDON_RADIUS_M
        if not (isinstance(r, (int, float)) and math.isfinite(r) and r > 0):
            raise ProgramError(f"{self.path}: tendon_radius_m must be > 0, got {r!r}")
        traj = _build_trajectory(self, float(r))
        _check_trajectory(self, traj, float(r))
        return traj


def bend_to_q(bend_rad: float, direction_rad: float, radius_m: float) -> np.ndarray:
    """Constant-curvature tendon displacements for a bend of `bend_rad` towards `direction_rad`."""
    return radius_m * bend_rad * np.cos(direction_rad - TENDON_ANGLES)


def q_to_bend(q: np.ndarray, radius_m: float) -> tuple[float, float]:
    """Inverse of bend_to_q for antagonistic q (least squares): (bend_rad >= 0, direction_rad)."""
    ux = (q[0] - q[2]) / (2 * radius_m)
    uy = (q[1] - q[3]) / (2 * radius_m)
    return math.hypot(ux, uy), math.atan2(uy, ux)


# ---------------------------------------------------------------- parsing

_TOP_KEYS = {"name", "description", "limits", "start_dwell_s", "repeat", "rotate_deg_per_repeat",
             "rate_hz", "tendon_radius_m", "steps"}
_STEP_KEYS = {"bend_deg", "direction_deg", "tendons", "speed_deg_s", "speed_m_s", "dwell_s"}


def load_program(path: str | Path) -> Program:
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ProgramError(f"{p}: cannot read motion program: {exc}") from exc
    return parse_program(data, str(p))


def parse_program(source: bytes | str, path: str = "<string>") -> Program:
    raw = source.encode() if isinstance(source, str) else bytes(source)
    try:
        doc = yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        raise ProgramError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(doc, dict):
        raise ProgramError(f"{path}: a motion program is a mapping with 'name' and 'steps'")
    unknown = set(doc) - _TOP_KEYS
    if unknown:
        raise ProgramError(f"{path}: unknown field(s) {sorted(unknown)}; known: {sorted(_TOP_KEYS)}")
    name = doc.get("name")
    if not isinstance(name, str) or not name:
        raise ProgramError(f"{path}: 'name' must be a non-empty string")
    limits_doc = doc.get("limits") or {}
    limits = _parse_limits(limits_doc, path)
    repeat = _num(doc, "repeat", path, default=1, integer=True, minimum=1)
    rotate = _num(doc, "rotate_deg_per_repeat", path, default=0.0)
    rate_hz = _num(doc, "rate_hz", path, default=50.0, minimum=1.0)
    start_dwell = _num(doc, "start_dwell_s", path, default=0.0, minimum=0.0)
    radius = doc.get("tendon_radius_m")
    if radius is not None:
        radius = _num(doc, "tendon_radius_m", path, minimum=1e-6)
    steps_doc = doc.get("steps")
    if not isinstance(steps_doc, list) or not steps_doc:
        raise ProgramError(f"{path}: 'steps' must be a non-empty list")
    steps: list[Step] = []
    for k in range(int(repeat)):
        for i, sd in enumerate(steps_doc):
            where = f"steps[{i}]" + (f" (repeat {k + 1})" if repeat > 1 else "")
            steps.append(_parse_step(sd, f"{path}: {where}", where, k * rotate, limits))
    return Program(name=name, description=str(doc.get("description") or ""), steps=steps,
                   limits=limits, start_dwell_s=start_dwell, repeat=int(repeat), rate_hz=rate_hz,
                   tendon_radius_m=radius, source=raw, path=path, limits_given=frozenset(limits_doc))


def _num(d: dict, key: str, where: str, default: Any = None, integer: bool = False,
         minimum: float | None = None) -> Any:
    v = d.get(key, default)
    if v is None:
        raise ProgramError(f"{where}: '{key}' is required")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ProgramError(f"{where}: '{key}' must be a finite number, got {v!r}{_yaml_text_hint(v)}")
    if integer and int(v) != v:
        raise ProgramError(f"{where}: '{key}' must be an integer, got {v!r}")
    if minimum is not None and v < minimum:
        raise ProgramError(f"{where}: '{key}' must be >= {minimum}, got {v!r}")
    return int(v) if integer else float(v)


def _yaml_text_hint(v: Any) -> str:
    """Why a number came out as text: YAML 1.1 (PyYAML) reads 1e9 (no '.') as a string."""
    if isinstance(v, str):
        try:
            x = float(v)
        except ValueError:
            return ""
        return (f" (YAML reads {v} as text, not a number: write it with a '.' and a signed "
                f"exponent, e.g. {x:.1e})")
    return ""


def _parse_limits(d: Any, path: str) -> Limits:
    if not isinstance(d, dict):
        raise ProgramError(f"{path}: 'limits' must be a mapping")
    known = set(Limits.__dataclass_fields__)
    unknown = set(d) - known
    if unknown:
        raise ProgramError(f"{path}: limits: unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
    kw = {k: _num(d, k, f"{path}: limits", minimum=0.0) for k in d}
    return Limits(**kw)


def _parse_step(sd: Any, where: str, short: str, rotate_deg: float, limits: Limits) -> Step:
    if not isinstance(sd, dict):
        raise ProgramError(f"{where}: a step is a mapping (bend_deg/direction_deg or tendons)")
    unknown = set(sd) - _STEP_KEYS
    if unknown:
        raise ProgramError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(_STEP_KEYS)}")
    dwell = _num(sd, "dwell_s", where, default=0.0, minimum=0.0)
    has_bend, has_q = "bend_deg" in sd, "tendons" in sd
    if has_bend == has_q:
        raise ProgramError(f"{where}: give exactly one of 'bend_deg' or 'tendons'")
    if has_bend:
        if "speed_m_s" in sd:
            raise ProgramError(f"{where}: a bend step takes 'speed_deg_s', not 'speed_m_s'")
        bend = _num(sd, "bend_deg", where)
        if abs(bend) > limits.max_bend_deg + 1e-9:
            raise ProgramError(f"{where}: bend_deg {bend:g} exceeds the limit of "
                               f"+-{limits.max_bend_deg:g} deg")
        direction = _num(sd, "direction_deg", where, default=0.0) + rotate_deg
        speed = _num(sd, "speed_deg_s", where)
        if speed <= 0:
            raise ProgramError(f"{where}: speed_deg_s must be > 0, got {speed:g}")
        return Step("bend", bend_deg=bend, direction_deg=direction, speed=speed, dwell_s=dwell, where=short)
    if "speed_deg_s" in sd or "direction_deg" in sd:
        raise ProgramError(f"{where}: a tendons step takes 'speed_m_s' (and no direction_deg)")
    q = sd["tendons"]
    if (not isinstance(q, list) or len(q) != N_TENDONS
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in q)):
        hint = next((h for h in map(_yaml_text_hint, q) if h), "") if isinstance(q, list) else ""
        raise ProgramError(f"{where}: 'tendons' must be a list of {N_TENDONS} numbers (m), got {q!r}{hint}")
    speed = _num(sd, "speed_m_s", where)
    if speed <= 0:
        raise ProgramError(f"{where}: speed_m_s must be > 0, got {speed:g}")
    return Step("tendons", q=tuple(float(x) for x in q), speed=speed, dwell_s=dwell, where=short)


# ---------------------------------------------------------------- compile + check

def _target(step: Step, r: float) -> np.ndarray:
    if step.kind == "bend":
        return bend_to_q(math.radians(step.bend_deg), math.radians(step.direction_deg), r)
    return np.array(step.q, dtype=float)


def _bend_vector(q: np.ndarray, r: float) -> np.ndarray:
    return np.array([(q[0] - q[2]) / (2 * r), (q[1] - q[3]) / (2 * r)])


def _build_trajectory(prog: Program, r: float) -> Trajectory:
    t, q = [0.0], [np.zeros(N_TENDONS)]
    where: list[str] = []                  # the step of each segment (t[j] -> t[j + 1])
    if prog.start_dwell_s > 0:
        t.append(prog.start_dwell_s)
        q.append(q[-1])
        where.append("start_dwell_s")
    cycle_starts = [0.0]
    per_cycle = len(prog.steps) // prog.repeat
    for i, step in enumerate(prog.steps):
        if i and i % per_cycle == 0:
            cycle_starts.append(t[-1])
        target = _target(step, r)
        if step.kind == "bend":
            dist = math.degrees(float(np.linalg.norm(_bend_vector(target, r) - _bend_vector(q[-1], r))))
            # timed by the bend; a pure co-contraction change (after a tendons step) at the
            # tendon speed limit, so it never jumps
            dist_q = float(np.max(np.abs(target - q[-1])))
            if dist > 1e-12:
                dt = dist / step.speed
            else:
                dt = dist_q / prog.limits.max_speed_m_s if prog.limits.max_speed_m_s > 0 else 0.0
        else:
            dt = float(np.max(np.abs(target - q[-1]))) / step.speed
        if dt > 0:
            t.append(t[-1] + dt)
            q.append(target)
            where.append(step.where)
        if step.dwell_s > 0:
            t.append(t[-1] + step.dwell_s)
            q.append(target)
            where.append(step.where)
    if len(t) == 1:
        t.append(0.0)
        q.append(q[0])
        where.append("")
    return Trajectory(np.array(t), np.array(q), cycle_starts, where)


def _whose(prog: Program, name: str) -> str:
    """' (the robot's hard limit)' when the limit in force on `name` is the robot's."""
    hard = (prog.hard_limits or {}).get(name)
    if hard is not None and getattr(prog.limits, name) >= hard:
        return f" (the robot's hard limit, robot.{_HARD[name][0]})"
    return ""


def _check_trajectory(prog: Program, traj: Trajectory, r: float) -> None:
    lim = prog.limits
    for step in prog.steps:  # targets first, so an error names the step
        target = _target(step, r)
        where = f"{prog.path}: {step.where}"
        if step.kind == "bend" and abs(step.bend_deg) > lim.max_bend_deg + 1e-9:
            raise ProgramError(f"{where}: bend_deg {step.bend_deg:g} exceeds the limit of "
                               f"+-{lim.max_bend_deg:g} deg{_whose(prog, 'max_bend_deg')}")
        worst = float(np.max(np.abs(target)))
        if worst > lim.max_q_m + 1e-12:
            i = int(np.argmax(np.abs(target)))
            raise ProgramError(f"{where}: tendon {i + 1} target {target[i] * 1e3:.3f} mm exceeds the "
                               f"limit of +-{lim.max_q_m * 1e3:.3f} mm{_whose(prog, 'max_q_m')} "
                               f"(tendon_radius_m={r:g})")
        bend_deg = math.degrees(q_to_bend(target, r)[0])
        if step.kind == "tendons" and bend_deg > lim.max_bend_deg + 1e-9:
            raise ProgramError(f"{where}: the tendon targets bend the robot by {bend_deg:.1f} deg, beyond "
                               f"the limit of +-{lim.max_bend_deg:g} deg{_whose(prog, 'max_bend_deg')} "
                               f"(tendon_radius_m={r:g})")
        for a, b in ((0, 2), (1, 3)):
            s = target[a] + target[b]
            if s > lim.max_cocontraction_m + 1e-12:
                raise ProgramError(f"{where}: antagonistic tendons {a + 1} and {b + 1} are both pulled "
                                   f"(q{a + 1}+q{b + 1} = {s * 1e3:.3f} mm > "
                                   f"{lim.max_cocontraction_m * 1e3:.3f} mm): they would fight")
            if -s > lim.max_slack_m + 1e-12:
                raise ProgramError(f"{where}: antagonistic tendons {a + 1} and {b + 1} are both released "
                                   f"(q{a + 1}+q{b + 1} = {s * 1e3:.3f} mm < "
                                   f"-{lim.max_slack_m * 1e3:.3f} mm): the robot would be unconstrained")
        if step.kind == "tendons" and step.speed > lim.max_speed_m_s + 1e-12:
            raise ProgramError(f"{where}: speed_m_s {step.speed:g} exceeds the limit of "
                               f"{lim.max_speed_m_s:g} m/s{_whose(prog, 'max_speed_m_s')}")
    dt = np.diff(traj.t)
    moving = dt > 0
    if np.any(moving):
        speeds = np.max(np.abs(np.diff(traj.q, axis=0)[moving]), axis=1) / dt[moving]
        k = int(np.argmax(speeds))
        if speeds[k] > lim.max_speed_m_s * (1 + 1e-9):
            t0 = traj.t[:-1][moving][k]
            seg = int(np.flatnonzero(moving)[k])
            step_where = traj.segment_where[seg] if seg < len(traj.segment_where) else ""
            raise ProgramError(f"{prog.path}: {step_where + ': ' if step_where else ''}tendon speed "
                               f"{speeds[k] * 1e3:.2f} mm/s at t={t0:.2f} s exceeds the limit of "
                               f"{lim.max_speed_m_s * 1e3:.2f} mm/s{_whose(prog, 'max_speed_m_s')}: "
                               f"lower speed_deg_s")
