"""External loads: a mass on a wire over a stationary pulley, pulling along a fixed world direction.

The paper loads its robot with a 10 g mass through a stationary pulley in three orientations
(F_e1..F_e3). By default (the founders' contract) the pulley is taken as far enough away that the
wire keeps its world direction while the tip moves, so the force is m*g along `direction_world`.
With `follow_pulley=True` the wire instead pulls towards the stationary pulley at
`pulley_world(unbent attach point)` (where the renderer draws it), so its direction turns as the
tip moves; the statics then solves for the force direction too. The presets (robot upright,
base at the world origin, gravity -z world):

- `free`: no external load.
- `fe1`: horizontal pull along +x world (across the unbent backbone; the largest effect).
- `fe2`: oblique pull, 45 deg below the horizontal, towards -y world (sideways and down).
- `fe3`: near-axial pull, upwards, tilted 15 deg from +z towards -x world (pulley above the
  robot; the wire mostly straightens the robot, the smallest effect).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from tdcr.robot import ConfigError

STANDARD_GRAVITY = 9.81  # m/s^2


@dataclass(frozen=True)
class Load:
    """A point force of magnitude mass_kg * g along direction_world, applied at arc length attach_s."""

    name: str = "free"
    mass_kg: float = 0.0
    direction_world: tuple[float, float, float] = (1.0, 0.0, 0.0)   # unit vector, world frame
    attach_s: float | None = None        # arc length of the wire attachment, m; None -> tip
    pulley_distance: float = 0.12        # m from the attachment (unbent robot) to the pulley
    follow_pulley: bool = False          # True: the wire pulls towards the stationary pulley

    def validate(self, length: float | None = None, source: str | None = None) -> "Load":
        if not isinstance(self.mass_kg, (int, float)) or isinstance(self.mass_kg, bool) \
                or not math.isfinite(self.mass_kg) or self.mass_kg < 0:
            raise ConfigError("load.mass_kg", f"must be a finite mass >= 0 kg, got {self.mass_kg!r}", source)
        d = np.asarray(self.direction_world, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or abs(np.linalg.norm(d) - 1.0) > 1e-6:
            raise ConfigError("load.direction_world",
                              f"must be a unit 3-vector, got {self.direction_world!r}", source)
        if self.attach_s is not None:
            ok = isinstance(self.attach_s, (int, float)) and math.isfinite(self.attach_s) \
                and self.attach_s >= 0 and (length is None or self.attach_s <= length * (1 + 1e-12))
            if not ok:
                span = f"[0, {length}] m" if length is not None else ">= 0 m"
                raise ConfigError("load.attach_s", f"must be an arc length in {span}, "
                                  f"got {self.attach_s!r}", source)
        if not isinstance(self.pulley_distance, (int, float)) or not self.pulley_distance > 0:
            raise ConfigError("load.pulley_distance", f"must be > 0 m, got {self.pulley_distance!r}", source)
        if not isinstance(self.follow_pulley, bool):
            raise ConfigError("load.follow_pulley", f"must be true or false, got {self.follow_pulley!r}", source)
        return self

    @classmethod
    def point_force(cls, force_world, attach_s: float | None = None, gravity: float = STANDARD_GRAVITY,
                    name: str = "force") -> "Load":
        """A given force vector (N, world) at attach_s, e.g. to compare with published models
        that take a tip force: stored as the equivalent mass and direction."""
        f = np.asarray(force_world, dtype=float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ConfigError("load.force_world", f"must be a finite 3-vector (N), got {force_world!r}")
        mag = float(np.linalg.norm(f))
        direction = tuple(float(x) for x in f / mag) if mag > 0 else (1.0, 0.0, 0.0)
        return cls(name, mag / gravity, direction, attach_s).validate()

    def force_world(self, gravity: float = STANDARD_GRAVITY) -> np.ndarray:
        """The wire force on the robot, N, world frame."""
        return self.mass_kg * gravity * np.asarray(self.direction_world, dtype=float)

    def attach_arc(self, length: float) -> float:
        return float(length if self.attach_s is None else self.attach_s)

    def pulley_world(self, attach_rest_world: np.ndarray) -> np.ndarray:
        """Where to draw the pulley: `pulley_distance` along the wire from the unbent attach point."""
        return np.asarray(attach_rest_world, float) + self.pulley_distance * np.asarray(self.direction_world)

    @property
    def is_free(self) -> bool:
        return self.mass_kg == 0.0

    def to_dict(self) -> dict:
        return {"name": self.name, "mass_kg": float(self.mass_kg),
                "direction_world": [float(x) for x in self.direction_world],
                "attach_s": None if self.attach_s is None else float(self.attach_s),
                "pulley_distance": float(self.pulley_distance),
                "follow_pulley": bool(self.follow_pulley)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str | None = None) -> "Load":
        if not isinstance(d, Mapping):
            raise ConfigError("load", f"must be a mapping or a preset name, got {d!r}", source)
        known = {"name", "mass_kg", "direction_world", "attach_s", "pulley_distance", "follow_pulley"}
        for key in d:
            if key not in known:
                raise ConfigError(f"load.{key}", f"unknown key (known: {', '.join(sorted(known))})", source)
        kw = dict(d)
        if "direction_world" in kw:
            v = kw["direction_world"]
            if not isinstance(v, (list, tuple)) or len(v) != 3:
                raise ConfigError("load.direction_world", f"must be a unit 3-vector, got {v!r}", source)
            kw["direction_world"] = tuple(float(x) for x in v)
        return cls(**kw).validate(source=source)


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    return tuple(float(x) for x in a / np.linalg.norm(a))


_S45 = math.sqrt(0.5)
_T15 = math.radians(15.0)

LOAD_PRESETS: dict[str, Load] = {
    "free": Load("free", 0.0, (1.0, 0.0, 0.0)),
    "fe1": Load("fe1", 0.010, (1.0, 0.0, 0.0)),
    "fe2": Load("fe2", 0.010, _unit((0.0, -_S45, -_S45))),
    "fe3": Load("fe3", 0.010, _unit((-math.sin(_T15), 0.0, math.cos(_T15)))),
}


def load_preset(name: str) -> Load:
    """The named preset; unknown names raise ConfigError(field='load')."""
    try:
        return LOAD_PRESETS[name]
    except (KeyError, TypeError):
        raise ConfigError("load", f"unknown load preset {name!r} (known: "
                          f"{', '.join(LOAD_PRESETS)})") from None


def as_load(value: "Load | str | Mapping[str, Any] | None", source: str | None = None) -> Load:
    """Accept a Load, a preset name, a mapping, or None (free)."""
    if value is None:
        return LOAD_PRESETS["free"]
    if isinstance(value, Load):
        return value.validate(source=source)
    if isinstance(value, str):
        return load_preset(value)
    return Load.from_dict(value, source=source)
