"""FF: temporal features tiled over the spatial map and concatenated; optional spatial attention.

Attention (paper eq. for M): M = sigmoid(conv7x7([mean_c(F); max_c(F)])) in [0, 1]^{H x W},
F' = M * F, the channel statistics taken over the concatenated map (spatial and temporal).
"""

from __future__ import annotations

import torch
from torch import nn


def tile(h: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """[B, C] -> [B, C, H, W], the same vector at every position."""
    return h[:, :, None, None].expand(-1, -1, height, width)


class SpatialAttention(nn.Module):
    def __init__(self, kernel: int = 7) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel, padding=kernel // 2)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] -> attention map M [B, 1, H, W]."""
        stats = torch.cat([f.mean(dim=1, keepdim=True), f.amax(dim=1, keepdim=True)], dim=1)
        return torch.sigmoid(self.conv(stats))


class Fusion(nn.Module):
    """(spatial [B, Cs, H, W], temporal [B, Ct]) -> fused [B, Cs + Ct, H, W]."""

    def __init__(self, attention: bool = True, kernel: int = 7) -> None:
        super().__init__()
        self.attention = SpatialAttention(kernel) if attention else None
        self.last_map: torch.Tensor | None = None   # the latest M, for viewing attention

    def forward(self, spatial: torch.Tensor, temporal: torch.Tensor) -> torch.Tensor:
        f = torch.cat([spatial, tile(temporal.to(spatial.dtype), spatial.shape[2], spatial.shape[3])], dim=1)
        if self.attention is None:
            return f
        m = self.attention(f)
        self.last_map = m.detach()
        return m * f
