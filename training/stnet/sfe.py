"""SFE: the U-Net-style image encoder of ST-Net, and the decoder used only to pretrain it.

Levels of two 3x3 conv + norm + ReLU, a 2x2 max-pool between levels (U-Net's contracting path
with its bottleneck: widths 64..1024 give four pools, a 256x256 image becomes 16x16x1024).
The pretraining decoder is bottleneck-only (no skip connections): a U-Net decoder fed by the
encoder's skips can copy the image through the first level and leave the deep features
untrained, so here every pixel of the reconstruction has to pass through the encoder's output.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(min(8, channels), channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r} (batch, group, none)")


def conv_block(cin: int, cout: int, norm: str = "batch") -> nn.Sequential:
    bias = norm == "none"
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=bias), _norm(norm, cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=bias), _norm(norm, cout), nn.ReLU(inplace=True))


class Encoder(nn.Module):
    """[B, 3, S, S] normalised image -> [B, widths[-1], S / 2**(L-1), S / 2**(L-1)]."""

    def __init__(self, widths: Sequence[int], norm: str = "batch", in_channels: int = 3) -> None:
        super().__init__()
        self.widths = tuple(int(w) for w in widths)
        chans = (in_channels,) + self.widths
        self.blocks = nn.ModuleList(conv_block(a, b, norm) for a, b in zip(chans[:-1], chans[1:]))
        self.pool = nn.MaxPool2d(2)

    @property
    def reduction(self) -> int:
        return 2 ** (len(self.widths) - 1)

    def out_shape(self, size: int) -> tuple[int, int, int]:
        if size % self.reduction:
            raise ValueError(f"image size {size} is not a multiple of {self.reduction} "
                             f"({len(self.widths)} levels)")
        s = size // self.reduction
        return self.widths[-1], s, s

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, block in enumerate(self.blocks):
            if i:
                x = self.pool(x)
            x = block(x)
        return x


class Decoder(nn.Module):
    """Encoder output -> [B, 3, S, S] image in [0, 1]; upsampling only, no skips (see module doc)."""

    def __init__(self, widths: Sequence[int], norm: str = "batch") -> None:
        super().__init__()
        rev = tuple(int(w) for w in widths)[::-1]
        self.ups = nn.ModuleList(nn.ConvTranspose2d(a, b, 2, stride=2) for a, b in zip(rev[:-1], rev[1:]))
        self.blocks = nn.ModuleList(conv_block(b, b, norm) for b in rev[1:])
        self.out = nn.Conv2d(rev[-1], 3, 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        for up, block in zip(self.ups, self.blocks):
            z = block(up(z))
        return torch.sigmoid(self.out(z))


class AutoEncoder(nn.Module):
    def __init__(self, encoder: Encoder, decoder: Decoder) -> None:
        super().__init__()
        self.encoder, self.decoder = encoder, decoder

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))
