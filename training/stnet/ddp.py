"""Processes of one run under `torchrun`: rank, world size, device, and the global-batch split.

Every process walks the same permutation of the training set (seeded by run seed and epoch) and
takes its contiguous share of each global batch; losses are scaled so that DDP's gradient
average equals the gradient of the global batch mean. So N processes train the same model as
one (up to float summation order), which `torch.utils.data.DistributedSampler` (a different
shard per rank, padded) does not give.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Context:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def sum(self, values: list[float] | torch.Tensor) -> torch.Tensor:
        """Element-wise sum over processes (a float64 CPU tensor back)."""
        t = torch.as_tensor(values, dtype=torch.float64)
        if self.distributed:
            t = t.to(self.device) if dist.get_backend() == "nccl" else t
            dist.all_reduce(t)
            t = t.cpu()
        return t

    def any(self, flag: bool) -> bool:
        return bool(self.sum([1.0 if flag else 0.0])[0] > 0)


def env_world() -> tuple[int, int, int]:
    """(rank, world, local rank) from torchrun's environment; (0, 1, 0) outside it."""
    return (int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
            int(os.environ.get("LOCAL_RANK", 0)))


def init(device: str) -> Context:
    """Join the process group torchrun set up (gloo on CPU, nccl on CUDA); one process: no group."""
    rank, world, local = env_world()
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda: no CUDA device is available to this process")
        dev = torch.device("cuda", local if device == "cuda" else torch.device(device).index or 0)
        torch.cuda.set_device(dev)
    else:
        dev = torch.device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", rank=rank, world_size=world)
    return Context(rank, world, dev)


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def epoch_order(n: int, seed: int, epoch: int, stream: int = 0) -> np.ndarray:
    """The training permutation of one epoch: a function of (seed, epoch, stream) only."""
    g = torch.Generator().manual_seed((int(seed) * 1_000_003 + int(stream) * 7919 + int(epoch)) % (2 ** 63))
    return torch.randperm(n, generator=g).numpy()


def global_batches(n: int, batch_size: int) -> list[tuple[int, int]]:
    return [(a, min(a + batch_size, n)) for a in range(0, n, batch_size)]


def my_share(lo: int, hi: int, ctx: Context) -> tuple[int, int]:
    """This process's contiguous rows [a, b) of the global batch [lo, hi) (offsets into it)."""
    bounds = np.linspace(0, hi - lo, ctx.world + 1).round().astype(int)
    return int(bounds[ctx.rank]), int(bounds[ctx.rank + 1])
