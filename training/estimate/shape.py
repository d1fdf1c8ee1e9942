"""The continuous shape from the predicted marker points: the paper's 4th-order Bezier, base fixed.

The fit itself is `training.bezier` (shared with evaluation):
`fit(points [B, K, 3], s [K] normalised arc lengths, base [3]) -> control [B, 5, 3]` and
`evaluate(control [B, 5, 3], s [M]) -> [B, M, 3]` (also found as `fit_bezier` / `sample_bezier`). The markers' arc lengths come from
the robot description (robot.json `marker_s`, normalised by `length`); the base point is the
origin of robot_base (the base disk's centre); a marker on the base (s = 0) is left out of the fit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .errors import EstimateError

CURVE_SAMPLES = 50


def _bezier() -> tuple[Callable, Callable]:
    """training.bezier's fit and sampler: `fit_bezier` / `sample_bezier`, or its `fit` / `evaluate`
    (the same signatures: points [N, K, 3], parameters [K], base [3] -> controls [N, 5, 3];
    controls, parameters [M] -> points [N, M, 3])."""
    try:
        import training.bezier as bz
    except ImportError as exc:
        raise EstimateError(f"the Bezier shape fit is missing (training.bezier: {exc}); "
                            f"this build cannot estimate shapes") from exc
    fit = getattr(bz, "fit_bezier", None) or getattr(bz, "fit", None)
    sample = getattr(bz, "sample_bezier", None) or getattr(bz, "evaluate", None)
    if fit is None or sample is None:
        raise EstimateError("training.bezier has neither fit_bezier/sample_bezier nor fit/evaluate; "
                            "this build cannot estimate shapes")
    return fit, sample


def marker_arc_lengths(robot: dict, markers: list[int], where: str) -> np.ndarray:
    """Normalised arc lengths s [K] in [0, 1] of the 1-based markers (0: a marker on the base)."""
    length, ms = robot.get("length"), robot.get("marker_s")
    if not isinstance(length, (int, float)) or not length > 0:
        raise EstimateError(f"{where}: robot.json field 'length' must be a positive number of metres, got {length!r}")
    if not isinstance(ms, (list, tuple)) or not ms:
        raise EstimateError(f"{where}: robot.json field 'marker_s' must list the markers' arc lengths, got {ms!r}")
    missing = [m for m in markers if not 1 <= m <= len(ms)]
    if missing:
        raise EstimateError(f"{where}: the model predicts markers {markers}, robot.json has {len(ms)} (marker_s)")
    s = np.array([float(ms[m - 1]) for m in markers]) / float(length)
    if not np.all((s >= 0) & (s <= 1.0 + 1e-9)) or np.any(np.diff(s) <= 0):
        raise EstimateError(f"{where}: robot.json marker arc lengths {s.tolist()} (normalised) are not increasing "
                            f"in [0, 1]")
    if not np.any(s > 0):
        raise EstimateError(f"{where}: the model's markers {markers} all sit on the base; no shape to fit")
    return np.minimum(s, 1.0)


@dataclass
class ShapeFit:
    """Fits the Bezier to one frame's points and samples it."""

    s: np.ndarray                    # [K] markers' normalised arc lengths
    curve_s: np.ndarray              # [M] where the curve is sampled
    base: np.ndarray                 # [3]

    def __post_init__(self) -> None:
        self._fit, self._sample = _bezier()
        self._use = self.s > 0          # a marker on the base adds nothing to a fit with the base fixed

    @classmethod
    def for_robot(cls, robot: dict, markers: list[int], where: str, samples: int = CURVE_SAMPLES) -> "ShapeFit":
        return cls(marker_arc_lengths(robot, markers, where), np.linspace(0.0, 1.0, samples), np.zeros(3))

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points [K, 3] -> (control points [5, 3], curve [M, 3])."""
        ctrl = np.asarray(self._fit(points[None, self._use], self.s[self._use], self.base), np.float64)
        curve = np.asarray(self._sample(ctrl, self.curve_s), np.float64)
        return ctrl[0], curve[0]
