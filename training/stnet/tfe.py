"""TFE: a stacked LSTM over the tendon history; its last layer's final hidden state is the feature."""

from __future__ import annotations

import torch
from torch import nn


class TFE(nn.Module):
    """[B, T, inputs] normalised history -> [B, hidden]."""

    def __init__(self, inputs: int = 4, hidden: int = 100, layers: int = 2) -> None:
        super().__init__()
        self.hidden = hidden
        self.lstm = nn.LSTM(inputs, hidden, num_layers=layers, batch_first=True)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        _, (h, _) = self.lstm(history)
        return h[-1]
