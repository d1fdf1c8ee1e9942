"""PP: dropout (p = 0.5) and one fully connected layer to 3 n outputs.

The dropout mask can be given from outside: the trainer draws it for the whole global batch from
a generator seeded by (seed, epoch, step), so a run split over N processes drops the same units
as one process, and a resumed run the same as an uninterrupted one.
"""

from __future__ import annotations

import torch
from torch import nn


class Head(nn.Module):
    def __init__(self, in_features: int, n_points: int, p: float = 0.5) -> None:
        super().__init__()
        self.p = float(p)
        self.n_points = n_points
        self.fc = nn.Linear(in_features, 3 * n_points)

    def forward(self, x: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        """x [B, ...] -> [B, n, 3]; keep: optional 0/1 mask [B, in_features] (training only)."""
        x = x.flatten(1)
        if self.training and self.p > 0:
            if keep is None:
                x = nn.functional.dropout(x, self.p, training=True)
            else:
                x = x * keep.to(x.dtype) / (1.0 - self.p)
        return self.fc(x).view(x.shape[0], self.n_points, 3)
