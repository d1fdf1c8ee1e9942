"""Frame <-> encoder synchronisation: the tendon state at each frame's mid-exposure time.

Encoder samples arrive with their MCU time already mapped onto the host clock by the controller's
ClockModel; frames arrive with their mid-exposure host time from the camera driver. A frame's q is
the linear interpolation between the two samples that bracket it. A frame newer than the newest
sample waits (`resolve` returns None) until one follows, or until `max_wait_ns` passed; then it is
extrapolated from the last two samples by at most one sample period and flagged EXTRAPOLATED.

`CameraClockFit` keeps an online least-squares line host = a*camera + b over recent frames; its
residual at a frame is what /rig/frame_sync's `sync_residual_ns` reports (how far the driver's
timestamp is from a smooth clock mapping: jitter or a clock step).
"""

from __future__ import annotations

import bisect
import threading
from collections import deque
from dataclasses import dataclass
from itertools import islice

import numpy as np

from capture.motors.base import EncoderSample
from tdcr.messages import SYNC_FLAGS

GAP_PERIODS = 2.0          # bracketing samples further apart than this many periods: GAP
NO_ENCODER_PERIODS = 10.0  # nearest sample further than this: NO_ENCODER


@dataclass(frozen=True)
class SyncResult:
    q: np.ndarray             # [4] m
    before_seq: int
    after_seq: int
    before_ns: int
    after_ns: int
    flags: int


class EncoderHistory:
    """Time-ordered recent encoder samples (thread-safe: the serial reader adds, the encoder reads)."""

    def __init__(self, maxlen: int = 20000, nominal_period_ns: int = 2_000_000) -> None:
        self._t: deque[int] = deque(maxlen=maxlen)
        self._s: deque[EncoderSample] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._nominal = int(nominal_period_ns)
        self.count = 0
        self.reordered = 0          # samples whose host time did not increase (clock refit steps)
        self._dup_t: int | None = None

    def add(self, s: EncoderSample) -> bool:
        """Append; False (sample not used for interpolation, counted in `reordered`) when its
        host time does not increase: a clock-model step back, or a burst stamped alike."""
        with self._lock:
            t = int(s.host_ns)
            self.count += 1
            if t == self._dup_t:                  # more of a group stamped alike
                self.reordered += 1
                return False
            if self._t and t <= self._t[-1]:
                self.reordered += 1
                if t == self._t[-1]:              # two reports, one instant: neither time is the
                    self._dup_t = t               # sample's own (a burst stamped on release)
                    self._t.pop()
                    self._s.pop()
                    self.reordered += 1
                return False
            self._t.append(t)
            self._s.append(s)
            return True

    def latest_ns(self) -> int | None:
        with self._lock:
            return self._t[-1] if self._t else None

    def period_ns(self) -> int:
        """Median spacing of the recent samples (nominal until there are a few).

        Of the last 64 samples' 63 spacings (fewer at first), in plain Python: for so few
        numbers numpy's per-call overheads cost more than the sort; the same value (an even
        count takes the mean of the middle two, truncated, as int(np.median) did)."""
        with self._lock:
            if len(self._t) < 8:
                return self._nominal
            ts = list(islice(reversed(self._t), 64))      # newest first
        gaps = sorted(a - b for a, b in zip(ts, ts[1:]))
        m = len(gaps)
        if m % 2:
            return int(gaps[m // 2])
        return int((gaps[m // 2 - 1] + gaps[m // 2]) / 2)

    def resolve(self, t_ns: int, now_ns: int, max_wait_ns: int) -> SyncResult | None:
        """SyncResult for a frame at t_ns, or None if a bracketing sample may still arrive."""
        period = self.period_ns()
        with self._lock:
            n = len(self._t)
            if n == 0:
                if now_ns - t_ns < max_wait_ns:
                    return None
                return SyncResult(np.full(4, np.nan), 0, 0, 0, 0, SYNC_FLAGS["NO_ENCODER"])
            i = bisect.bisect_left(self._t, t_ns)   # deque supports indexing; O(n) worst, n small
            if i < n and self._t[i] == t_ns:
                s = self._s[i]
                return SyncResult(np.asarray(s.q, float), s.seq, s.seq, t_ns, t_ns, 0)
            if 0 < i < n:
                t0, t1, s0, s1 = self._t[i - 1], self._t[i], self._s[i - 1], self._s[i]
                w = (t_ns - t0) / (t1 - t0)
                q = (1 - w) * np.asarray(s0.q, float) + w * np.asarray(s1.q, float)
                flags = SYNC_FLAGS["GAP"] if t1 - t0 > GAP_PERIODS * period else 0
                return SyncResult(q, s0.seq, s1.seq, t0, t1, flags)
            if i == n and now_ns - t_ns < max_wait_ns:
                return None                          # newer than every sample: wait for one
            # outside the samples: extrapolate at most one period from the nearest two
            if i == n:
                a, b = (n - 2, n - 1) if n >= 2 else (n - 1, n - 1)
                edge = n - 1
            else:
                a, b = (0, 1) if n >= 2 else (0, 0)
                edge = 0
            te = self._t[edge]
            dt = t_ns - te
            flags = SYNC_FLAGS["EXTRAPOLATED"]
            if abs(dt) > NO_ENCODER_PERIODS * period:
                flags |= SYNC_FLAGS["NO_ENCODER"]
            q = np.asarray(self._s[edge].q, float)
            if a != b:
                ta, tb = self._t[a], self._t[b]
                v = (np.asarray(self._s[b].q, float) - np.asarray(self._s[a].q, float)) / (tb - ta)
                q = q + v * float(np.clip(dt, -period, period))
            seq = self._s[edge].seq
            return SyncResult(q, seq, seq, te, te, flags)

    def trim_before(self, t_ns: int) -> None:
        """Forget samples older than the one just before t_ns (frames only move forward)."""
        with self._lock:
            while len(self._t) > 2 and self._t[1] < t_ns:
                self._t.popleft()
                self._s.popleft()


class CameraClockFit:
    """Online line host = a*camera + b over the last `window` frames (centred for precision)."""

    def __init__(self, window: int = 300) -> None:
        self._cam: deque[int] = deque(maxlen=window)
        self._host: deque[int] = deque(maxlen=window)

    def residual_ns(self, camera_ns: int, host_ns: int) -> int:
        """Residual of this frame against the fit of the frames before it (0 until 10 frames)."""
        res = 0
        if len(self._cam) >= 10:
            cr, hr = self._cam[0], self._host[0]   # int offsets first: ns since 1970 overflow float precision
            c = np.asarray(self._cam, dtype=np.int64) - cr
            h = np.asarray(self._host, dtype=np.int64) - hr
            c = c.astype(np.float64)
            h = h.astype(np.float64)
            c0, h0 = c.mean(), h.mean()
            dc = c - c0
            denom = float(dc @ dc)
            a = float(dc @ (h - h0)) / denom if denom > 0 else 1.0
            pred = h0 + a * ((camera_ns - cr) - c0)
            res = int(round((host_ns - hr) - pred))
        self._cam.append(int(camera_ns))
        self._host.append(int(host_ns))
        return res
