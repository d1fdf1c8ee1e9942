"""`tdcr train`: train one model kind on an exported dataset into a run folder.

    tdcr train --model stnet --dataset datasets/free --out runs/stnet-free
    torchrun --nproc_per_node 4 -m tdcr_cli train --model stnet --device cuda --profile paper ...

The common flags are here; each model family adds its own (`add_args` of its train module) and
trains through `training.runs.trainer(model)(args, run)`. The run folder's format is the contract
of docs/training.md.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from training.runs import TRAINERS, RunError, RunFolder, trainer

log = logging.getLogger(__name__)

PROFILES = ("cpu", "paper")


def _markers(text: str) -> list[int]:
    try:
        m = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"markers must be comma-separated 1-based numbers, got {text!r}") from None
    if not m or min(m) < 1:
        raise argparse.ArgumentTypeError(f"markers must be 1-based numbers, got {text!r}")
    return m


def _families() -> list[str]:
    """The train modules of the model kinds, each once, in registry order."""
    seen: list[str] = []
    for spec in TRAINERS.values():
        mod = spec.partition(":")[0]
        if mod not in seen:
            seen.append(mod)
    return seen


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tdcr train", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--model", required=True, choices=list(TRAINERS), help="model kind")
    ap.add_argument("--dataset", required=True, help="dataset folder written by `tdcr export`")
    ap.add_argument("--out", required=True, help="run folder to create (runs/NAME)")
    ap.add_argument("--profile", choices=PROFILES, default="cpu", help="model size and schedule")
    ap.add_argument("--seed", type=int, default=0, help="seed of initialisation, batch order and dropout")
    ap.add_argument("--epochs", type=int, help="maximum epochs (default: the profile's)")
    ap.add_argument("--batch-size", type=int, help="global batch size (default 64)")
    ap.add_argument("--lr", type=float, help="learning rate (default 1e-3)")
    ap.add_argument("--val-fraction", type=float, help="share of training blocks carved out for validation when "
                    "the dataset has no 'val' split (default 0.1)")
    ap.add_argument("--markers", type=_markers, help="target markers, e.g. 3,4,5 (default: the dataset's)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (under torchrun: each process its local GPU)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    ap.add_argument("--resume", action="store_true", help="continue the run folder's interrupted run")
    ap.add_argument("--no-check", action="store_true", help="skip re-hashing the dataset's arrays before training")
    ap.add_argument("--test-splits", type=lambda s: [v for v in s.split(",") if v],
                    help="splits to predict after training (default: every split named test*)")
    for mod in _families():
        try:
            family = importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name and mod.startswith(exc.name):
                continue                                   # family not in this build
            raise
        if hasattr(family, "add_args"):
            family.add_args(ap)
    return ap


def _setup_processes(device: str) -> int:
    """Join torchrun's process group before the run folder exists (rank 0 creates it)."""
    world = int(os.environ.get("WORLD_SIZE", 1))
    if world <= 1:
        return 0
    import torch.distributed as dist
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return dist.get_rank()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.overwrite and args.resume:
        print("tdcr train: --overwrite and --resume exclude each other", file=sys.stderr)
        return 2
    from training.dataset_format import MANIFEST, DatasetError
    from training.stnet.loop import Interrupted, NonFiniteLoss
    from training.stnet.train import TrainError

    if not os.path.isfile(os.path.join(args.dataset, MANIFEST)):
        print(f"tdcr train: {args.dataset}: not a dataset (no {MANIFEST}); make one with `tdcr export`",
              file=sys.stderr)
        return 2
    from training.dataset_format import check_dataset
    if not args.no_check:            # before the run folder exists: a bad dataset leaves nothing behind
        problems = check_dataset(args.dataset)
        if problems:
            more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
            print(f"tdcr train: {args.dataset}: --check fails: {problems[0]}{more}", file=sys.stderr)
            return 1
    fresh = not args.resume and not os.path.exists(args.out)
    rank = 0
    try:
        rank = _setup_processes(args.device)
        if rank == 0:
            run = RunFolder.create(args.out, overwrite=args.overwrite, resume=args.resume)
        _barrier()
        if rank != 0:
            run = RunFolder(__import__("pathlib").Path(args.out))
        info = trainer(args.model)(args, run)
    except Interrupted as exc:
        print(f"tdcr train: {exc}", file=sys.stderr)
        return 130
    except (RunError, DatasetError, TrainError, NonFiniteLoss, ValueError) as exc:
        log.debug("train failed", exc_info=True)
        print(f"tdcr train: {exc}", file=sys.stderr)
        if isinstance(exc, NonFiniteLoss):
            if rank == 0:                   # the run's record says why it stopped
                RunFolder(__import__("pathlib").Path(args.out)).update_info(failed=str(exc))
        else:
            _remove_if_unstarted(args.out, fresh and rank == 0)
        return 1
    finally:
        _teardown()
    if rank == 0:
        tests = (info.get("results") or {}).get("test") or {}
        figures = ", ".join(f"{s} RMSE {v['rmse_mm']:.3f} mm" for s, v in tests.items() if "rmse_mm" in v)
        print(f"{args.out}: {args.model} trained in {info.get('train_s', 0):.0f} s" + (f"; {figures}" if figures else ""))
    return 0


def _remove_if_unstarted(out: str, ours: bool) -> None:
    """A folder this call created and that holds no metrics yet (bad input) is removed again."""
    import shutil
    from pathlib import Path
    p = Path(out)
    if ours and p.is_dir() and not (p / "metrics.jsonl").exists():
        shutil.rmtree(p, ignore_errors=True)


def _barrier() -> None:
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def _teardown() -> None:
    if "torch.distributed" in sys.modules:
        import torch.distributed as dist
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main())
