"""The demo's ST-Net step: a short cpu-profile training on the demo dataset, its test RMSE."""

from __future__ import annotations

from pathlib import Path


def demo_step(dataset: str | Path, out: str | Path, quiet: bool = False) -> list[str]:
    """Train ST-Net briefly (SFE pretrained 2 epochs on 64 frames, 30 epochs) into `out`."""
    from training import train as train_cli
    from training.runs import RunFolder

    argv = ["--model", "stnet", "--dataset", str(dataset), "--out", str(out), "--overwrite",
            "--pretrain-epochs", "2", "--pretrain-samples", "64", "--epochs", "30", "--patience", "10"]
    if train_cli.main(argv) != 0:
        raise RuntimeError(f"tdcr train {' '.join(argv)} failed")
    info = RunFolder.open(out).info()
    res = info["results"]
    lines = [f"{out} (tdcr train {' '.join(argv)})",
             f"{res['epochs_run']} epochs in {info['train_s']:.0f} s, best epoch {res['best_epoch'] + 1}, "
             f"validation RMSE {res.get('val_rmse_mm', float('nan')):.2f} mm"]
    lines += [f"{split}: ST-Net RMSE {v['rmse_mm']:.2f} mm over {v['n']} samples (markers {info['markers']})"
              for split, v in res["test"].items()]
    return lines
