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
    min_span_s: float = 2.0        # MCU-time span needed before the drift is fitted
    max_rtt_s: float = 0.050       # slower exchanges are ignored outright
    max_drift_ppm: float = 2000.0  # a fitted drift beyond this is a bad fit: offset only
    reject_sigma: float = 3.0      # kept exchanges this far off the line (robust sigma) are dropped


class ClockSync:
    """Thread-safe; `add` after every pong, `model` whenever a sample needs mapping."""

    def __init__(self, cfg: ClockSyncConfig | None = None) -> None:
        self.cfg = cfg or ClockSyncConfig()
        self._lock = threading.Lock()
        # the window's exchanges (send, recv, mcu_us, burst) as rows of a buffer twice its size:
        # rows [_lo, _hi) are the window, kept contiguous so a fit reads them as one view (the
        # deque of tuples it was rebuilt from cost a quarter of each fit)
        self._buf = np.zeros((2 * max(1, self.cfg.window), 4), dtype=np.int64)
        self._lo = self._hi = 0
        self._model = ClockModel(n_samples=0)
        self.restarts = 0               # times the MCU clock went backwards (a controller reset)

    def reset(self) -> None:
        with self._lock:
            self._lo = self._hi = 0
            self._model = ClockModel(n_samples=0)

    def add(self, host_send_ns: int, host_recv_ns: int, mcu_time_us: int, burst: bool = False) -> ClockModel:
        """One exchange. `burst`: taken in the connect burst, whose link delays differ from the
        streaming ones (an idle link is asymmetric in other ways); such exchanges only seed the
        offset and leave the drift fit once enough streaming exchanges span min_span_s."""
        rtt = host_recv_ns - host_send_ns
        if rtt < 0 or rtt > self.cfg.max_rtt_s * 1e9:
            return self.model
        with self._lock:
            if self._hi > self._lo and mcu_time_us < self._buf[self._hi - 1, 2]:
                log.warning("controller clock went backwards (%d -> %d us): clock fit restarted",
                            int(self._buf[self._hi - 1, 2]), mcu_time_us)
                self._lo = self._hi = 0
                self.restarts += 1
            self._append(int(host_send_ns), int(host_recv_ns), int(mcu_time_us), int(burst))
            self._model = self._fit()
            return self._model

    def _append(self, *row: int) -> None:
        """Append a row, dropping the oldest beyond `window` (a deque's maxlen)."""
        window = max(1, self.cfg.window)
        if self._hi == len(self._buf):           # buffer end: move the newest window-1 rows down
            keep = min(window - 1, self._hi - self._lo)
            self._buf[:keep] = self._buf[self._hi - keep:self._hi]
            self._lo, self._hi = 0, keep
        self._buf[self._hi] = row
        self._hi += 1
        if self._hi - self._lo > window:
            self._lo = self._hi - window

    @property
    def model(self) -> ClockModel:
        with self._lock:
            return self._model

    @property
    def current(self) -> ClockModel:
        """`model` without taking the lock, for the one thread that calls `add` and `reset`
        (the driver's reader, once per encoder report): nobody else writes it, and reading a
        reference is atomic."""
        return self._model

    @property
    def fitted(self) -> bool:
        return self.model.n_samples > 0

    def __len__(self) -> int:
        with self._lock:
            return self._hi - self._lo

    def _fit(self) -> ClockModel:
        rows = self._buf[self._lo:self._hi]
        steady = rows[rows[:, 3] == 0]
        if len(steady) >= self.cfg.min_samples and \
                (steady[-1, 2] - steady[0, 2]) * 1e-6 >= self.cfg.min_span_s:
            rows = steady
        send, recv, mcu_us = rows[:, 0], rows[:, 1], rows[:, 2]
        rtt = recv - send
        # integer reference point, so the fit runs on small numbers and keeps sub-ns precision
        host_ref, mcu_ref = int(send[0]), int(mcu_us[0]) * 1000
        y = ((send - host_ref) + rtt / 2.0)                # host midpoint, ns from the reference
        x = (mcu_us * 1000 - mcu_ref).astype(float)        # MCU time, ns from the reference
        span_s = (x[-1] - x[0]) * 1e-9
        if len(rows) < self.cfg.min_samples or span_s < self.cfg.min_span_s:
            a, c, keep = self._offset_only(x, y, rtt)
        else:
            keep = self._select(x, rtt)
            a, c, keep = self._robust_line(x, y, rtt, keep)
            if abs(a - 1.0) * 1e6 > self.cfg.max_drift_ppm:
                log.debug("clock fit drift %.0f ppm rejected; offset only", (a - 1.0) * 1e6)
                a, c, keep = self._offset_only(x, y, rtt)
        resid = y[keep] - (a * x[keep] + c)
        # host = host_ref + c + a * (mcu_ns - mcu_ref) = a * mcu_ns + b
        b = float(host_ref - mcu_ref) + (c + (1.0 - a) * mcu_ref)
        # np.mean's own reduction and division (its Python wrapper cost more than the sum)
        return ClockModel(a=float(a), b=float(b),
                          residual_ns=float(np.sqrt(np.add.reduce(resid * resid) / len(resid))),
                          n_samples=int(len(keep)))

    @staticmethod
    def _offset_only(x, y, rtt):
        """a = 1 through the fastest recent exchange: recent, so an unknown drift costs little."""
        recent = np.flatnonzero(x >= x[-1] - 0.5e9)
        i = int(recent[np.argmin(rtt[recent])])
        return 1.0, float(y[i] - x[i]), np.array([i])

    def _robust_line(self, x, y, rtt, keep):
        """Weighted least squares (the midpoint error scales with the round trip), then drop
        exchanges far off the line and refit: one slow-but-kept exchange must not tilt it."""
        for _ in range(3):
            w = 1.0 / (rtt[keep] + max(1.0, float(rtt[keep].min()))).astype(float)
            a, c = _weighted_line(x[keep], y[keep], w)
            r = y[keep] - (a * x[keep] + c)
            sigma = 1.4826 * _median(np.abs(r - _median(r)))
            ok = np.abs(r) <= max(self.cfg.reject_sigma * sigma, 2_000.0)
            if ok.all() or ok.sum() < 3:
                break
            keep = keep[ok]
        return float(a), float(c), keep

    def _select(self, x: np.ndarray, rtt: np.ndarray) -> np.ndarray:
        """The fastest keep_fraction (at least one) of each of `bins` equal stretches of MCU
        time, as indices in time order; ties in rtt go to the earlier exchange. One sort by
        (bin, rtt) instead of a sort per bin."""
        bins = self.cfg.bins
        # np.linspace(x[0], x[-1], bins + 1) and np.clip written out as their ufuncs (the same
        # edges: arange * step + start, the last set to stop), a fifth of a fit's time less
        first, last = x[0], x[-1]
        edges = np.arange(bins + 1, dtype=np.float64) * ((last - first) / bins) + first
        edges[-1] = last
        which = np.searchsorted(edges, x, side="right") - 1
        np.maximum(which, 0, out=which)
        np.minimum(which, bins - 1, out=which)
        order = np.lexsort((rtt, which))                   # stable: by bin, then rtt, then index
        count = np.bincount(which, minlength=bins)
        start = count.cumsum() - count                   # first position of each bin in `order`
        take = np.maximum(1, np.rint(count * self.cfg.keep_fraction).astype(np.int64))
        b = which[order]
        rank = np.arange(len(order)) - start[b]
        kept = order[rank < take[b]]
        kept.sort()
        return kept


def _median(v: np.ndarray) -> float:
    """np.median of a 1-D float array (mean of the middle two for an even length), through one
    partition instead of np.median's generic machinery."""
    n = len(v)
    h = n // 2
    if n % 2:
        return float(np.partition(v, h)[h])
    p = np.partition(v, (h - 1, h))
    return float((p[h - 1] + p[h]) / 2.0)


def _weighted_line(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """(a, c) minimising sum((w * (y - a x - c))^2): np.polyfit(x, y, 1, w=w) in closed form.
    Centred on the weighted means, so the sums stay small and the precision is polyfit's."""
    ww = w * w
    sw = ww.sum()
    xm = float((ww * x).sum() / sw)
    ym = float((ww * y).sum() / sw)
    dx = x - xm
    a = float((ww * dx * (y - ym)).sum() / (ww * dx * dx).sum())
    return a, ym - a * xm
