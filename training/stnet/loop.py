"""The epoch loop shared by SFE pretraining and supervised training.

What it guarantees: the best checkpoint is chosen on validation only; `last` is written after
every epoch with everything a resumed run needs (weights, optimiser, scaler, early-stopping
counters, RNG states), and the batch order and dropout masks are functions of (seed, epoch,
step), so a resumed run repeats the uninterrupted one; Ctrl-C ends after the epoch's checkpoint;
a non-finite loss stops the run naming the step.
"""

from __future__ import annotations

import logging
import random
import signal
import sys
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn

from training.runs import RunFolder

from .ddp import Context, epoch_order, global_batches, my_share

log = logging.getLogger(__name__)


class Interrupted(Exception):
    """Ctrl-C: the epoch finished and its checkpoint is saved."""


class NonFiniteLoss(Exception):
    pass


class StopFlag:
    """SIGINT sets a flag read at the end of the epoch; a second SIGINT interrupts at once."""

    def __init__(self) -> None:
        self.set = False
        self._old = None

    def __enter__(self) -> "StopFlag":
        try:
            self._old = signal.signal(signal.SIGINT, self._handle)
        except ValueError:          # not the main thread: no handler, Ctrl-C behaves as usual
            self._old = None
        return self

    def _handle(self, signum, frame) -> None:
        if self.set:
            raise KeyboardInterrupt
        self.set = True
        log.warning("Ctrl-C: stopping after this epoch's checkpoint (again to abort now)")

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


@dataclass(frozen=True)
class Stage:
    name: str                 # "pretrain" or "train": the metrics rows' `stage`
    last: str                 # checkpoint names
    best: str
    epochs: int
    patience: int
    batch_size: int
    n_train: int
    stream: int = 0           # a different permutation stream per stage


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])


def step_seed(seed: int, stream: int, epoch: int, step: int) -> int:
    return (int(seed) * 999_983 + stream * 104_729 + epoch * 10_007 + step) % (2 ** 63)


def fit(run: RunFolder, ctx: Context, stage: Stage, model: nn.Module, wrapped: nn.Module,
        optimizer: torch.optim.Optimizer, step_loss: Callable[..., torch.Tensor],
        validate: Callable[[], dict], *, seed: int, stop: StopFlag, amp: bool = False) -> dict:
    """Train until `epochs` or `patience` epochs without a better validation loss.

    step_loss(rows, lo, hi, n_global, gen) -> per-sample losses [len(rows)] for this process's
    share `rows` (global-batch offsets lo:hi) of a global batch of `n_global`, `gen` a torch
    Generator seeded for this step (for dropout masks of the global batch).
    """
    scaler = torch.amp.GradScaler(ctx.device.type, enabled=amp)
    start, best_val, best_epoch, bad = 0, float("inf"), -1, 0
    if run.checkpoint(stage.last).is_file():
        ck = run.load_checkpoint(stage.last, map_location=str(ctx.device))
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        scaler.load_state_dict(ck["scaler"])
        set_rng_state(ck["rng"])
        start, best_val, best_epoch, bad = ck["epoch"] + 1, ck["best_val"], ck["best_epoch"], ck["bad_epochs"]
        if ctx.main:
            run.truncate_metrics(lambda r: r.get("stage") != stage.name or r.get("epoch", -1) < start)
        if ck.get("done"):
            log.info("%s: finished before (epoch %d, best %d); not repeated", stage.name, ck["epoch"], best_epoch)
            return {"best_epoch": best_epoch, "best_val": best_val, "epochs": start, "s_per_epoch": None}
        log.info("%s: resuming after epoch %d", stage.name, start - 1)
    batches = global_batches(stage.n_train, stage.batch_size)
    times = []
    show = ctx.main and sys.stderr.isatty()
    from tqdm import tqdm

    epoch = start - 1
    for epoch in range(start, stage.epochs):
        t0 = time.perf_counter()
        order = epoch_order(stage.n_train, seed, epoch, stage.stream)
        model.train()
        total, count = 0.0, 0
        bar = tqdm(batches, desc=f"{stage.name} {epoch + 1}/{stage.epochs}", unit="batch",
                   disable=not show, leave=False)
        for step, (lo, hi) in enumerate(bar):
            a, b = my_share(lo, hi, ctx)
            rows = order[lo + a:lo + b]
            gen = torch.Generator(device=ctx.device).manual_seed(step_seed(seed, stage.stream, epoch, step))
            with torch.autocast(ctx.device.type, dtype=torch.float16, enabled=amp):
                per = step_loss(rows, a, b, hi - lo, gen)
            loss = per.float().sum() / (hi - lo) * ctx.world
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            g = ctx.sum([float(per.detach().float().sum()), float(len(rows))])
            if not np.isfinite(g[0].item()):
                raise NonFiniteLoss(f"{stage.name}: loss is {g[0].item()} at epoch {epoch + 1}, step "
                                    f"{step + 1} of {len(batches)} (learning rate too high, or bad inputs)")
            scaler.step(optimizer)
            scaler.update()
            total, count = total + g[0].item(), count + int(g[1].item())
            bar.set_postfix(loss=f"{total / max(count, 1):.4g}")
        bar.close()
        train_loss = total / max(count, 1)
        val = validate()
        improved = val["val_loss"] < best_val
        if improved:
            best_val, best_epoch, bad = val["val_loss"], epoch, 0
        else:
            bad += 1
        done = bad >= stage.patience or epoch + 1 >= stage.epochs
        epoch_s = time.perf_counter() - t0
        times.append(epoch_s)
        if ctx.main:
            if improved:
                run.save_checkpoint(stage.best, {"model": model.state_dict(), "epoch": epoch, "val_loss": best_val})
            run.save_checkpoint(stage.last, {
                "model": model.state_dict(), "optimizer": optimizer.state_dict(), "scaler": scaler.state_dict(),
                "epoch": epoch, "best_val": best_val, "best_epoch": best_epoch, "bad_epochs": bad,
                "done": done, "rng": rng_state()})
            run.append_metrics({"stage": stage.name, "epoch": epoch, "train_loss": train_loss, **val,
                                "best": improved, "epoch_s": round(epoch_s, 4), "lr": optimizer.param_groups[0]["lr"]})
        level = logging.INFO if (improved or done or epoch == start or (epoch + 1) % 10 == 0) else logging.DEBUG
        log.log(level, "%s epoch %d/%d: train %.4g, val %.4g%s (%.1f s)", stage.name, epoch + 1, stage.epochs,
                train_loss, val["val_loss"], " best" if improved else "", epoch_s)
        ctx.barrier()
        if ctx.any(stop.set):
            raise Interrupted(f"interrupted after {stage.name} epoch {epoch + 1}: checkpoint saved in "
                              f"{run.checkpoint(stage.last)}; continue with --resume")
        if done:
            if bad >= stage.patience:
                log.info("%s: early stop, no better validation loss for %d epochs (best epoch %d)",
                         stage.name, bad, best_epoch + 1)
            break
    return {"best_epoch": best_epoch, "best_val": best_val, "epochs": epoch + 1,
            "s_per_epoch": float(np.median(times)) if times else None}
