"""Robot description of a TDCR: geometry, material, tendons, markers (the real rig's and the simulator's).

`RobotConfig.to_dict()` is the "robot description" attached to recordings and read by the
labeller, so it is plain JSON (SI units, angles in radians). Every bad value raises `ConfigError`
naming the dotted field (and the source file when known), because a typo in a rig file should
say where it is, not surface as a NaN shape three modules later.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np


class ConfigError(ValueError):
    """A configuration value is wrong; `.field` is its dotted name (e.g. `robot.marker_s[4]`)."""

    def __init__(self, field: str, message: str, source: str | None = None) -> None:
        self.field = field
        self.source = source
        where = f" (in {source})" if source else ""
        super().__init__(f"{field}: {message}{where}")


_QUARTER = math.pi / 2.0


@dataclass(frozen=True)
class RobotConfig:
    """A single-section, 2-DoF TDCR with straight tendon routing. SI units, angles in radians.

    Defaults: a 100 mm superelastic NiTi rod of 1 mm diameter (EI ~ 2.9e-3 N m^2, so a 10 g tip
    load deflects the straight robot by ~11 mm: loads are clearly visible), ten 3D-printed PLA
    spacer disks of 14 mm diameter, tendons on a 6 mm radius, five markers evenly along it.
    """

    length: float = 0.100                 # backbone length, base disk to tip disk, m
    backbone_radius: float = 0.0005       # NiTi rod radius, m
    youngs_modulus: float = 60e9          # Pa (superelastic NiTi, austenite, ~40-75 GPa)
    poisson_ratio: float = 0.33
    shear_modulus: float | None = None    # Pa; None -> E / (2 (1 + nu))
    backbone_density: float = 6450.0      # kg/m^3 (NiTi)
    n_disks: int = 10                     # spacer disks, evenly spaced, the last at the tip
    disk_radius: float = 0.007            # m
    disk_thickness: float = 0.002         # m
    disk_mass: float = 0.0003             # kg (PLA disk of the size above, with holes)
    tendon_offset: float = 0.006          # radial distance of the tendon holes, m
    tendon_angles: tuple[float, ...] = (0.0, _QUARTER, 2 * _QUARTER, 3 * _QUARTER)  # rad about z
    tendon_stiffness: float = 20000.0     # axial stiffness of one tendon, motor to tip, N/m
    # midway between spacer disks (10 mm pitch) so the disks and base plate do not hide the beads
    marker_s: tuple[float, ...] = (0.005, 0.025, 0.045, 0.065, 0.085)  # marker arc lengths, m
    marker_radius: float = 0.003          # spherical bead markers centred on the backbone, m
    # hard limits of the robot: no motion program (its own `limits:` only tighten them) and no
    # calibration procedure may command beyond them. 15 mm of tendon is a 143 deg bend on the
    # 6 mm tendon radius, well inside the firmware's soft limits (+-25 mm); 90 deg keeps the
    # NiTi rod far from its strain limit (r_rod * kappa = 0.5 mm * (pi/2) / 100 mm = 0.8 %)
    max_tendon_q: float = 0.015           # |tendon displacement| from straight, m
    max_tendon_speed: float = 0.030       # per-tendon speed, m/s
    max_bend: float = _QUARTER            # bending angle of the backbone, rad

    # ------------------------------------------------------------------ derived quantities
    @property
    def area(self) -> float:
        return math.pi * self.backbone_radius ** 2

    @property
    def second_moment(self) -> float:
        """I of the round rod, m^4."""
        return math.pi * self.backbone_radius ** 4 / 4.0

    @property
    def shear(self) -> float:
        if self.shear_modulus is not None:
            return float(self.shear_modulus)
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def bending_stiffness(self) -> float:
        """EI, N m^2."""
        return self.youngs_modulus * self.second_moment

    @property
    def torsional_stiffness(self) -> float:
        """GJ with J = 2 I for a round rod, N m^2."""
        return self.shear * 2.0 * self.second_moment

    @property
    def axial_stiffness(self) -> float:
        """EA, N."""
        return self.youngs_modulus * self.area

    @property
    def shear_stiffness(self) -> float:
        """k G A with Cowper's coefficient for a solid circle, N."""
        nu = self.poisson_ratio
        return 6.0 * (1.0 + nu) / (7.0 + 6.0 * nu) * self.shear * self.area

    @property
    def mass_per_length(self) -> float:
        return self.backbone_density * self.area

    @property
    def disk_s(self) -> np.ndarray:
        """Arc lengths of the spacer disks (evenly spaced, the last at the tip), m."""
        return self.length * np.arange(1, self.n_disks + 1) / self.n_disks

    @property
    def tendon_offsets(self) -> np.ndarray:
        """(4, 3) tendon hole positions in the disk (body) frame, m."""
        a = np.asarray(self.tendon_angles, dtype=float)
        return np.stack([self.tendon_offset * np.cos(a), self.tendon_offset * np.sin(a),
                         np.zeros_like(a)], axis=1)

    # ------------------------------------------------------------------ validation / io
    def validate(self, source: str | None = None, prefix: str = "robot") -> "RobotConfig":
        """Raise ConfigError naming the first bad field; returns self so calls chain."""

        def bad(name: str, msg: str) -> ConfigError:
            return ConfigError(f"{prefix}.{name}" if prefix else name, msg, source)

        def positive(name: str, value: Any, allow_zero: bool = False) -> None:
            if not _is_number(value) or not math.isfinite(value):
                raise bad(name, f"must be a finite number, got {value!r}")
            if value < 0 or (value == 0 and not allow_zero):
                raise bad(name, f"must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")

        for name in ("length", "backbone_radius", "youngs_modulus", "disk_radius",
                     "disk_thickness", "tendon_offset", "tendon_stiffness", "marker_radius",
                     "max_tendon_q", "max_tendon_speed", "max_bend"):
            positive(name, getattr(self, name))
        positive("backbone_density", self.backbone_density, allow_zero=True)
        positive("disk_mass", self.disk_mass, allow_zero=True)
        if not _is_number(self.poisson_ratio) or not -1.0 < self.poisson_ratio <= 0.5:
            raise bad("poisson_ratio", f"must be in (-1, 0.5], got {self.poisson_ratio!r}")
        if self.shear_modulus is not None:
            positive("shear_modulus", self.shear_modulus)
        if isinstance(self.n_disks, bool) or not isinstance(self.n_disks, (int, np.integer)) \
                or self.n_disks < 1:
            raise bad("n_disks", f"must be an integer >= 1, got {self.n_disks!r}")
        if self.backbone_radius >= self.tendon_offset:
            raise bad("tendon_offset", f"must exceed backbone_radius ({self.backbone_radius} m), "
                      f"got {self.tendon_offset} m")
        if self.tendon_offset >= self.disk_radius:
            raise bad("tendon_offset", f"tendon holes must lie inside the disks "
                      f"(disk_radius {self.disk_radius} m), got {self.tendon_offset} m")
        if self.disk_thickness >= self.length / self.n_disks:
            raise bad("disk_thickness", f"disks would overlap: thickness {self.disk_thickness} m "
                      f">= spacing {self.length / self.n_disks:.6g} m")
        angles = self.tendon_angles
        if not isinstance(angles, (tuple, list)) or len(angles) != 4:
            raise bad("tendon_angles", f"must hold 4 angles (rad), got {angles!r}")
        for i, a in enumerate(angles):
            if not _is_number(a) or not math.isfinite(a):
                raise bad(f"tendon_angles[{i}]", f"must be a finite angle in rad, got {a!r}")
        ms = self.marker_s
        if not isinstance(ms, (tuple, list)) or len(ms) == 0:
            raise bad("marker_s", f"must be a non-empty list of arc lengths, got {ms!r}")
        for i, s in enumerate(ms):
            if not _is_number(s) or not math.isfinite(s):
                raise bad(f"marker_s[{i}]", f"must be a finite arc length in m, got {s!r}")
            if s < 0.0 or s > self.length * (1 + 1e-12):
                raise bad(f"marker_s[{i}]", f"marker is off the backbone: s = {s} m not in "
                          f"[0, length = {self.length} m]")
            if i and s <= ms[i - 1]:
                raise bad(f"marker_s[{i}]", f"arc lengths must increase, got {ms[i - 1]} then {s}")
        return self

    def to_dict(self) -> dict:
        """JSON-able robot description (SI, radians)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = [float(x) for x in v] if isinstance(v, tuple) else v
        out["n_disks"] = int(self.n_disks)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str | None = None,
                  prefix: str = "robot") -> "RobotConfig":
        """Build and validate from a mapping; missing keys take defaults, unknown keys are errors."""
        if not isinstance(d, Mapping):
            raise ConfigError(prefix or "robot", f"must be a mapping, got {type(d).__name__}", source)
        known = {f.name for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in known:
                raise ConfigError(name, f"unknown key (known: {', '.join(sorted(known))})", source)
            if key in ("tendon_angles", "marker_s"):
                if not isinstance(value, (list, tuple)):
                    raise ConfigError(name, f"must be a list of numbers, got {value!r}", source)
                value = tuple(value)
            kwargs[key] = value
        return cls(**kwargs).validate(source=source, prefix=prefix)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
