"""Tendon encoders: zero (straight robot), sign/direction and counts per metre, per tendon.

q[i] = sign[i] * (counts[i] - zero_counts[i]) / counts_per_m[i], pull positive. Two sources:
- the mechanism (encoder counts per motor turn, gear ratio, spool radius): nominal, no error;
- measurements: encoder counts at several tendon displacements measured independently (a dial
  gauge on the tendon, or the simulator's truth), fitted by least squares per tendon, plus the
  counts with the robot straight for the zero.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from tdcr.calibration_file import CalibrationError, EncoderCal


def from_mechanism(counts_per_turn: float, gear_ratio: float, spool_radius_m: float,
                   sign: Sequence[int] = (1, 1, 1, 1),
                   zero_counts: Sequence[int] = (0, 0, 0, 0)) -> EncoderCal:
    if counts_per_turn <= 0 or gear_ratio <= 0 or spool_radius_m <= 0:
        raise CalibrationError("encoders: counts per turn, gear ratio and spool radius must be > 0")
    cpm = counts_per_turn * gear_ratio / (2 * math.pi * spool_radius_m)
    return EncoderCal(zero_counts=tuple(int(z) for z in zero_counts), counts_per_m=(cpm,) * 4,
                      sign=tuple(int(s) for s in sign), method="nominal")


def fit_encoders(counts: np.ndarray, displacement_m: np.ndarray,
                 straight_counts: np.ndarray | None = None,
                 max_residual_m: float = 2e-4) -> tuple[EncoderCal, dict]:
    """counts [N, 4] read at measured tendon displacements [N, 4] (m, pull positive, 0 = straight).

    straight_counts [M, 4]: counts read with the robot straight (the zero); without it the zero
    is the fit's intercept.
    """
    c = np.asarray(counts, dtype=float)
    q = np.asarray(displacement_m, dtype=float)
    if c.ndim != 2 or c.shape[1] != 4 or q.shape != c.shape:
        raise CalibrationError(f"encoders: counts {c.shape} and displacements {q.shape} must be [N, 4]")
    if len(c) < 3:
        raise CalibrationError(f"encoders: {len(c)} samples, need at least 3 per tendon")
    if straight_counts is not None:
        straight_counts = np.asarray(straight_counts, dtype=float).reshape(-1, 4)
    zero, cpm, sign, err, res = [], [], [], [], []
    for i in range(4):
        if np.ptp(q[:, i]) < 1e-3:
            raise CalibrationError(f"encoders: tendon {i + 1} moved only {np.ptp(q[:, i]) * 1e3:.2f} mm; "
                                   "pull each tendon at least 1 mm")
        A = np.stack([q[:, i], np.ones(len(q))], axis=1)
        (slope, icpt), *_ = np.linalg.lstsq(A, c[:, i], rcond=None)
        pred = A @ [slope, icpt]
        dof = max(len(q) - 2, 1)
        s2 = float(np.sum((c[:, i] - pred) ** 2) / dof)
        cov = s2 * np.linalg.inv(A.T @ A)
        z = float(np.median(straight_counts[:, i])) if straight_counts is not None else icpt
        zero.append(int(round(z)))
        sign.append(1 if slope > 0 else -1)
        cpm.append(abs(float(slope)))
        err.append(float(np.sqrt(cov[0, 0])))
        res.append(math.sqrt(s2) / abs(slope))
    cal = EncoderCal(zero_counts=tuple(zero), counts_per_m=tuple(cpm), sign=tuple(sign),
                     counts_per_m_err=tuple(err), method="measured")
    q_fit = np.stack([cal.to_q(row) for row in c])
    rms = float(np.sqrt(np.mean((q_fit - q) ** 2)))
    if rms > max_residual_m:
        raise CalibrationError(
            f"encoders refused: counts do not follow the displacement linearly (RMS {rms * 1e3:.3f} mm "
            f"> {max_residual_m * 1e3:.3f} mm); backlash or slipping spool?")
    return cal, {"encoder_residual_m": rms, "encoder_residual_per_tendon_m": res}
