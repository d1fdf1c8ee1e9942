"""SFE pretraining (paper section II-B): an autoencoder on the training images, no labels.

Loss per image: MSE + alpha * perceptual (VGG16 features) + beta * (1 - SSIM), alpha = beta = 0.5.
The decoder reconstructs from the encoder's output alone (no skip connections, see sfe.py), so
the features the pose predictor later reads are the ones that had to carry the robot's
silhouette through the bottleneck. The encoder of the epoch with the lowest validation loss is
kept (`checkpoints/sfe_pretrain.pt`); `reconstructions.png` shows validation images (top) and
their reconstructions (bottom).
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from pytorch_msssim import ssim
from torch import nn

from training.runs import RunFolder

from .config import ModelConfig, TrainConfig
from .ddp import Context
from .loop import Stage, StopFlag, fit
from .perceptual import Perceptual, load_perceptual
from .plots import image_grid, write_png
from .sfe import AutoEncoder, Decoder, Encoder

log = logging.getLogger(__name__)

CHECKPOINT = "sfe_pretrain"


def ssim_window(size: int) -> int:
    """pytorch-msssim's 11-pixel Gaussian window, smaller (odd) for images under 11 pixels a side."""
    return max(3, min(11, size if size % 2 else size - 1))


def reconstruction_loss(pred: torch.Tensor, target: torch.Tensor, perceptual: Perceptual | None,
                        alpha: float, beta: float) -> torch.Tensor:
    """pred, target [B, 3, H, W] in [0, 1] -> per-image loss [B]."""
    pred = pred.float()
    loss = ((pred - target) ** 2).flatten(1).mean(1)
    if beta:
        s = ssim(pred, target, data_range=1.0, size_average=False, win_size=ssim_window(target.shape[-1]))
        loss = loss + beta * (1.0 - s)
    if alpha and perceptual is not None:
        loss = loss + alpha * perceptual(pred, target)
    return loss


def pretrain_sfe(run: RunFolder, ctx: Context, cfg: ModelConfig, tcfg: TrainConfig, train_images: torch.Tensor,
                 val_images: torch.Tensor, image_mean: np.ndarray, image_std: np.ndarray, *, seed: int,
                 stop: StopFlag) -> tuple[dict, dict]:
    """(best encoder state_dict, summary); images uint8 [N, 3, S, S]."""
    torch.manual_seed(seed)
    ae = AutoEncoder(Encoder(cfg.widths, cfg.norm), Decoder(cfg.widths, cfg.norm)).to(ctx.device)
    perceptual, line = load_perceptual() if tcfg.perceptual_weight else (None, "perceptual term off: weight 0")
    log.info("SFE pretraining: %s", line)
    if perceptual is not None:
        perceptual = perceptual.to(ctx.device)
    mean = torch.as_tensor(image_mean, dtype=torch.float32, device=ctx.device).view(1, 3, 1, 1)
    std = torch.as_tensor(image_std, dtype=torch.float32, device=ctx.device).view(1, 3, 1, 1)
    wrapped = ae
    if ctx.distributed:
        if ctx.device.type == "cuda":
            ae = nn.SyncBatchNorm.convert_sync_batchnorm(ae)
        wrapped = nn.parallel.DistributedDataParallel(ae, device_ids=[ctx.device] if ctx.device.type == "cuda" else None)
    opt = torch.optim.Adam(ae.parameters(), lr=tcfg.pretrain_lr)

    def batch(images: torch.Tensor):
        x = images.to(ctx.device, non_blocking=True).float() / 255.0
        return (x - mean) / std, x

    def step_loss(rows, lo, hi, n_global, gen):
        inp, target = batch(train_images[torch.from_numpy(rows)])
        return reconstruction_loss(wrapped(inp), target, perceptual, tcfg.perceptual_weight, tcfg.ssim_weight)

    @torch.no_grad()
    def validate():
        ae.eval()
        total = 0.0
        for i in range(0, len(val_images), 64):
            inp, target = batch(val_images[i:i + 64])
            total += float(reconstruction_loss(ae(inp), target, perceptual, tcfg.perceptual_weight,
                                               tcfg.ssim_weight).sum())
        return {"val_loss": total / max(len(val_images), 1)}

    stage = Stage("pretrain", CHECKPOINT + "_last", CHECKPOINT + "_ae", tcfg.pretrain_epochs, tcfg.patience,
                  tcfg.pretrain_batch_size, len(train_images), stream=1)
    summary = fit(run, ctx, stage, ae, wrapped, opt, step_loss, validate, seed=seed, stop=stop)
    best = run.load_checkpoint(stage.best, map_location=str(ctx.device))["model"]
    ae.load_state_dict(best)
    encoder_state = {k[len("encoder."):]: v for k, v in best.items() if k.startswith("encoder.")}
    if ctx.main:
        run.save_checkpoint(CHECKPOINT, {"encoder": encoder_state, "widths": list(cfg.widths), "norm": cfg.norm,
                                         "image_size": cfg.image_size, "perceptual": line,
                                         "best_epoch": summary["best_epoch"], "val_loss": summary["best_val"]})
        ae.eval()
        with torch.no_grad():
            show = val_images[torch.from_numpy(np.unique(np.linspace(0, len(val_images) - 1, 8).round().astype(np.int64)))]
            recon = ae(batch(show)[0]).clamp(0, 1).mul(255).round().byte().cpu().numpy()
        write_png(run.path / "reconstructions.png", image_grid([show.numpy(), recon]))
    summary["perceptual"] = line
    return encoder_state, summary


def load_encoder_state(run: RunFolder, cfg: ModelConfig) -> dict:
    """The pretrained encoder of a run folder, checked against the model's widths and input size."""
    ck = run.load_checkpoint(CHECKPOINT)
    if list(ck["widths"]) != list(cfg.widths) or int(ck["image_size"]) != cfg.image_size or ck["norm"] != cfg.norm:
        from training.runs import RunError
        raise RunError(f"{run.checkpoint(CHECKPOINT)}: SFE of widths {ck['widths']} at {ck['image_size']} px "
                       f"({ck['norm']} norm), this model needs {list(cfg.widths)} at {cfg.image_size} px "
                       f"({cfg.norm} norm)")
    return ck["encoder"]
