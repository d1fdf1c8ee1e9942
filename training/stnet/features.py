"""The frozen SFE's feature maps, computed once per (dataset, encoder, split) and cached on disk.

With the encoder frozen after pretraining, the only image work of an epoch would be the same
forward passes again; caching them turns a TFE/FF/PP epoch into seconds on a CPU. The cache key
is the dataset's manifest hash, the encoder's weights and the input size, so a cache shared by
several runs (`--feature-cache`) never serves features of another encoder.
"""

from __future__ import annotations

import hashlib
import io
import logging
from pathlib import Path

import torch

from tdcr.atomic import write_bytes_atomic

from .ddp import Context

log = logging.getLogger(__name__)


def encoder_digest(state: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(k.encode())
        h.update(state[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@torch.no_grad()
def encode_all(model, images: torch.Tensor, device: torch.device, batch: int = 64) -> torch.Tensor:
    """uint8 [N, 3, S, S] -> float32 [N, C, h, w] (encoder in inference mode)."""
    was = model.sfe.training
    model.sfe.eval()
    out = [model.encode(images[i:i + batch].to(device)).float().cpu() for i in range(0, len(images), batch)]
    model.sfe.train(was)
    c, h, w = model.feature_shape()
    return torch.cat(out) if out else torch.zeros((0, c, h, w))


def cached_features(model, images: torch.Tensor, cache_dir: Path, manifest_sha: str, split: str,
                    ctx: Context) -> torch.Tensor:
    key = hashlib.sha256(f"{manifest_sha}|{encoder_digest(model.sfe.state_dict())}|"
                         f"{model.cfg.image_size}|{split}|{len(images)}".encode()).hexdigest()[:24]
    path = Path(cache_dir) / f"sfe-{split}-{key}.pt"
    if not path.is_file() and ctx.main:
        feats = encode_all(model, images, ctx.device)
        buf = io.BytesIO()
        torch.save(feats, buf)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(path, buf.getvalue())
        log.info("SFE features of %s: %d x %s computed, cached in %s", split, len(feats), list(feats.shape[1:]), path)
        ctx.barrier()
        return feats
    ctx.barrier()
    feats = torch.load(path, map_location="cpu", weights_only=True)
    log.debug("SFE features of %s read from %s", split, path)
    return feats
