"""ST-Net and its ablations: one module whose parts are switched on by `ModelConfig` (not copies).

- stnet: SFE + TFE + FF with spatial attention + PP
- ff:    SFE + TFE + FF without attention + PP
- sfe:   SFE + PP (the encoder's map flattened)
- tfe:   TFE + PP (the LSTM's last hidden state)

Inputs: `image` uint8 [B, 3, S, S] at the model's `image_size` (see `prepare_images`), or
`features` (the SFE's output, cached when the SFE is frozen); `history` [B, T, 4] normalised.
Output [B, n, 3], normalised targets.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn

from .config import ModelConfig
from .fusion import Fusion
from .head import Head
from .sfe import Encoder
from .tfe import TFE


def prepare_images(images: np.ndarray, size: int) -> np.ndarray:
    """uint8 [N, H, W, 3] (the dataset's images) -> uint8 [N, 3, size, size] (area resampling)."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images must be uint8 [N, H, W, 3], got {images.dtype}{list(images.shape)}")
    if images.shape[1:3] != (size, size):
        interp = cv2.INTER_AREA if images.shape[1] >= size else cv2.INTER_LINEAR
        images = np.stack([cv2.resize(im, (size, size), interpolation=interp) for im in images]) \
            if len(images) else np.zeros((0, size, size, 3), np.uint8)
    return np.ascontiguousarray(images.transpose(0, 3, 1, 2))


class STNet(nn.Module):
    def __init__(self, cfg: ModelConfig, image_mean=(0.0, 0.0, 0.0), image_std=(1.0, 1.0, 1.0)) -> None:
        super().__init__()
        if not (cfg.sfe or cfg.tfe):
            raise ValueError("a model needs the SFE, the TFE or both")
        if cfg.attention and not (cfg.sfe and cfg.tfe):
            raise ValueError("spatial attention fuses both streams: it needs the SFE and the TFE")
        self.cfg = cfg
        self.register_buffer("image_mean", torch.tensor(image_mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(image_std, dtype=torch.float32).view(1, 3, 1, 1))
        self.sfe = Encoder(cfg.widths, cfg.norm) if cfg.sfe else None
        self.tfe = TFE(cfg.inputs, cfg.hidden, cfg.lstm_layers) if cfg.tfe else None
        self.fusion = Fusion(cfg.attention, cfg.attention_kernel) if (cfg.sfe and cfg.tfe) else None
        self.head = Head(self.head_features(), cfg.n_points, cfg.dropout)

    def feature_shape(self) -> tuple[int, int, int]:
        return self.sfe.out_shape(self.cfg.image_size) if self.sfe is not None else (0, 0, 0)

    def head_features(self) -> int:
        c, h, w = self.feature_shape() if self.cfg.sfe else (0, 1, 1)
        return (c + (self.cfg.hidden if self.cfg.tfe else 0)) * h * w

    def image_input(self, image: torch.Tensor) -> torch.Tensor:
        """uint8 [B, 3, S, S] -> the encoder's input, normalised with the dataset's statistics."""
        return (image.float() / 255.0 - self.image_mean) / self.image_std

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        return self.sfe(self.image_input(image))

    def forward(self, history: torch.Tensor | None = None, image: torch.Tensor | None = None,
                features: torch.Tensor | None = None, keep: torch.Tensor | None = None) -> torch.Tensor:
        spatial = None
        if self.sfe is not None:
            spatial = features if features is not None else self.encode(image)
        temporal = self.tfe(history) if self.tfe is not None else None
        if spatial is not None and temporal is not None:
            x = self.fusion(spatial, temporal)
        else:
            x = spatial if spatial is not None else temporal
        return self.head(x, keep)


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
