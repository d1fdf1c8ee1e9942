"""`torchrun --nproc_per_node 2` (gloo on CPU) trains the same model as one process.

Each process takes its share of the same global batch and the loss is scaled so DDP's gradient
average is the global batch's gradient; dropout masks are drawn for the global batch. So the
two runs differ only by float summation order: validation losses agree to 1e-5 (relative) and
predictions to 1e-6 m. Group norm here: batch norm on CPU normalises with each process's
statistics (SyncBatchNorm is used on CUDA).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from training import train as train_cli
from training.runs import RunFolder

ARGS = ["--model", "stnet", "--image-size", "16", "--widths", "4,8", "--norm", "group", "--perceptual-weight", "0",
        "--pretrain-epochs", "2", "--epochs", "3", "--batch-size", "25"]  # odd: unequal shares


@pytest.mark.timeout(120)
def test_two_gloo_processes_equal_one(tmp_path, tiny_dataset):
    one, two = tmp_path / "one", tmp_path / "two"
    assert train_cli.main([*ARGS, "--dataset", str(tiny_dataset), "--out", str(one)]) == 0
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[2]), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "tdcr_cli", "-q", "train", *ARGS, "--dataset", str(tiny_dataset), "--out", str(two)],
                          env=env, capture_output=True, text=True, timeout=110)
    assert proc.returncode == 0, proc.stderr[-2000:]
    a, b = RunFolder.open(one), RunFolder.open(two)
    assert b.info()["world_size"] == 2 and a.info()["world_size"] == 1
    ma, mb = a.metrics(), b.metrics()
    assert [(r["stage"], r["epoch"]) for r in ma] == [(r["stage"], r["epoch"]) for r in mb]
    np.testing.assert_allclose([r["val_loss"] for r in mb], [r["val_loss"] for r in ma], rtol=1e-5)
    np.testing.assert_allclose([r["train_loss"] for r in mb], [r["train_loss"] for r in ma], rtol=1e-5)
    np.testing.assert_allclose(b.load_predictions()["points"], a.load_predictions()["points"], atol=1e-6)
