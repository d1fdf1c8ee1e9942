"""Fit the controller's microsecond clock onto the host clock from ping/pong exchanges.

Each exchange gives (host send, host receive, MCU time at reception). The MCU time is taken to
belong to the midpoint of the round trip; the error of that assumption is at most half the round
trip and its scatter grows with it, so only the fastest exchanges in each stretch of time are
kept, and host = a * mcu + b is fitted to them by least squares. Spreading the kept exchanges over
the whole window (time bins) is what makes the drift (a - 1) well determined.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from capture.motors.base import ClockModel

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClockSyncConfig:
    window: int = 600              # exchanges kept (at 10 Hz pings: one minute)
    bins: int = 8                  # the window is cut into this many time bins ...
    keep_fraction: float = 0.25    # ... and the fastest fraction of each bin is fitted
    min_samples: int = 6           # fewer exchanges: offset only (a = 1) from the fastest one
    min_span_s: float = 0.5        # MCU-time span needed before the drift is fitted
    max_rtt_s: float = 0.050       # slower exchanges are ignored outright


class ClockSync:
    """Thread-safe; `add` after every pong, `model` whenever a sample needs mapping."""

    def __init__(self, cfg: ClockSyncConfig | None = None) -> None:
        self.cfg = cfg or ClockSyncConfig()
        self._lock = threading.Lock()
        self._rows: deque[tuple[int, int, int]] = deque(maxlen=self.cfg.window)
        self._model = ClockModel(n_samples=0)

    def reset(self) -> None:
        with self._lock:
            self._rows.clear()
            self._model = ClockModel(n_samples=0)

    def add(self, host_send_ns: int, host_recv_ns: int, mcu_time_us: int) -> ClockModel:
        rtt = host_recv_ns - host_send_ns
        if rtt < 0 or rtt > self.cfg.max_rtt_s * 1e9:
            return self.model
        with self._lock:
            if self._rows and mcu_time_us < self._rows[-1][2]:
                log.warning("controller clock went backwards (%d -> %d us): clock fit restarted",
                            self._rows[-1][2], mcu_time_us)
                self._rows.clear()
            self._rows.append((int(host_send_ns), int(host_recv_ns), int(mcu_time_us)))
            self._model = self._fit()
            return self._model

    @property
    def model(self) -> ClockModel:
        with self._lock:
            return self._model

    @property
    def fitted(self) -> bool:
        return self.model.n_samples > 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._rows)

    def _fit(self) -> ClockModel:
        rows = np.array(self._rows, dtype=np.int64)
        send, recv, mcu_us = rows[:, 0], rows[:, 1], rows[:, 2]
        rtt = recv - send
        # integer reference point, so the fit runs on small numbers and keeps sub-ns precision
        host_ref, mcu_ref = int(send[0]), int(mcu_us[0]) * 1000
        y = ((send - host_ref) + rtt / 2.0)                # host midpoint, ns from the reference
        x = (mcu_us * 1000 - mcu_ref).astype(float)        # MCU time, ns from the reference
        span_s = (x[-1] - x[0]) * 1e-9
        if len(rows) < self.cfg.min_samples or span_s < self.cfg.min_span_s:
            i = int(np.argmin(rtt))
            a, c = 1.0, float(y[i] - x[i])
            keep = np.array([i])
        else:
            keep = self._select(x, rtt)
            a, c = np.polyfit(x[keep], y[keep], 1)
        resid = y[keep] - (a * x[keep] + c)
        # host = host_ref + c + a * (mcu_ns - mcu_ref) = a * mcu_ns + b
        b = float(host_ref - mcu_ref) + (c + (1.0 - a) * mcu_ref)
        return ClockModel(a=float(a), b=float(b), residual_ns=float(np.sqrt(np.mean(resid ** 2))),
                          n_samples=int(len(keep)))

    def _select(self, x: np.ndarray, rtt: np.ndarray) -> np.ndarray:
        edges = np.linspace(x[0], x[-1], self.cfg.bins + 1)
        which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, self.cfg.bins - 1)
        keep: list[np.ndarray] = []
        for b in range(self.cfg.bins):
            idx = np.flatnonzero(which == b)
            if idx.size:
                n = max(1, int(round(idx.size * self.cfg.keep_fraction)))
                keep.append(idx[np.argsort(rtt[idx], kind="stable")[:n]])
        return np.sort(np.concatenate(keep))
