"""MCU-to-host clock model (host_ns = a * mcu_us * 1000 + b) checked at calibration time.

The fit is the daemon's own (capture.motors.clock_sync.ClockSync: fastest round trips per time
bin, least squares), run over the whole calibration exchange, so what is stored is what the
daemon would have fitted. The residual is reported twice: on the exchanges the fit kept, and on
held-out fast exchanges (every other time bin's fastest), which is the honest figure.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Sequence

import numpy as np

from tdcr.calibration_file import CalibrationError, ClockCal


def fit_clock(exchanges: Sequence[tuple[int, int, int]], max_rtt_s: float = 0.05,
              bins: int = 8, keep_fraction: float = 0.25) -> tuple[ClockCal, dict]:
    """exchanges: (host_send_ns, host_recv_ns, mcu_time_us) per ping/pong."""
    from capture.motors.clock_sync import ClockSync, ClockSyncConfig

    rows = np.asarray(exchanges, dtype=np.int64).reshape(-1, 3)
    if len(rows) < 6:
        raise CalibrationError(f"clock: {len(rows)} ping/pong exchanges, need at least 6")
    if np.any(rows[:, 1] < rows[:, 0]):
        i = int(np.flatnonzero(rows[:, 1] < rows[:, 0])[0])
        raise CalibrationError(f"clock: exchange {i} is received before it was sent")
    order = np.argsort(rows[:, 2], kind="stable")
    rows = rows[order]
    # hold out half of the data (alternate exchanges) to test the fit
    fit_rows, test_rows = rows[0::2], rows[1::2]
    cfg = ClockSyncConfig(window=len(rows), bins=bins, keep_fraction=keep_fraction,
                          min_samples=3, min_span_s=0.0, max_rtt_s=max_rtt_s)
    sync = ClockSync(cfg)
    for s, r, m in fit_rows:
        sync.add(int(s), int(r), int(m))
    model = sync.model
    if model.n_samples == 0:
        raise CalibrationError(f"clock: no exchange had a round trip under {max_rtt_s * 1e3:.0f} ms")
    rtt = test_rows[:, 1] - test_rows[:, 0]
    fast = rtt <= np.quantile(rtt, keep_fraction)
    mid = test_rows[fast, 0] + rtt[fast] // 2
    pred = np.array([model.to_host_ns(int(m)) for m in test_rows[fast, 2]], dtype=np.int64)
    held_out = float(np.sqrt(np.mean((mid - pred).astype(float) ** 2)))
    cal = ClockCal(a=model.a, b=model.b, residual_ns=held_out, n_samples=model.n_samples,
                   max_rtt_ns=float(np.quantile(rtt, keep_fraction)))
    return cal, {"clock_residual_fit_ns": float(model.residual_ns),
                 "clock_residual_heldout_ns": held_out, "clock_drift_ppm": model.drift_ppm,
                 "clock_exchanges": int(len(rows))}


def from_controller(controller) -> ClockCal:
    """The clock model a running controller driver has fitted (MotorController.clock_model())."""
    m = controller.clock_model()
    if m.n_samples == 0:
        raise CalibrationError("clock: the controller has not fitted its clock yet (no pongs)")
    res = None if not np.isfinite(m.residual_ns) else float(m.residual_ns)
    return replace(ClockCal(), a=m.a, b=m.b, residual_ns=res, n_samples=m.n_samples)
