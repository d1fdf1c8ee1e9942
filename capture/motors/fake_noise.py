"""The fake controller's report noise: encoder counts, motor currents, timestamp jitter.

Drawn from its own generator in blocks, so report i's noise is a function of (seed, i) whatever
else draws random numbers, and a report costs no generator calls."""

from __future__ import annotations

import numpy as np


class ReportNoise:
    BLOCK = 512

    def __init__(self, seed: int, encoder_counts: float, current_ma: float, jitter_us: float) -> None:
        self._rng = np.random.default_rng([seed, 1])
        self._scale = (float(encoder_counts), float(current_ma), float(jitter_us) * 1000.0 if jitter_us > 0 else 0.0)
        self.rows: list[tuple] = []                    # the block's rows, handed out from i
        self.i = 0
        self.enc = np.zeros((0, 4))                    # the same block as arrays (burst path)
        self.cur = np.zeros((0, 4), dtype=np.int64)
        self.jit: list[float] = []

    def next(self) -> tuple:
        """(encoder noise [4] in counts, currents [4] in mA, jitter in ns) of the next report."""
        if self.i >= len(self.rows):
            self._new_block()
        i = self.i
        self.i = i + 1
        return self.rows[i]

    def left(self) -> int:
        """Reports left in the current block (the burst path takes them as arrays)."""
        return len(self.rows) - self.i

    def _new_block(self) -> None:
        enc_s, cur_s, jit_s = self._scale
        z = self._rng.standard_normal((self.BLOCK, 9))
        enc = z[:, :4] * enc_s
        cur = np.clip(np.round(150.0 + cur_s * z[:, 4:8]), -32767, 32767).astype(np.int64)
        jit = (z[:, 8] * jit_s).tolist()
        self.rows = list(zip(enc.tolist(), map(tuple, cur.tolist()), jit))
        self.enc, self.cur, self.jit = enc, cur, jit
        self.i = 0
