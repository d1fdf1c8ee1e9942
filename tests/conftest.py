"""Fixtures every test folder may use; helpers shared between folders live in `tests/fixtures/`."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from fixtures.tiny_dataset import write_tiny_dataset

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent


@pytest.fixture
def child_env():
    """The environment of a Python child process that imports this tree and `fixtures`."""
    path = [str(ROOT), str(TESTS)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return dict(os.environ, PYTHONPATH=os.pathsep.join(path), OMP_NUM_THREADS="1")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A valid export-format dataset: 1 session, 6 cycles of 40 frames, T=6, 32x32 images, markers 3,4,5."""
    return write_tiny_dataset(tmp_path_factory.mktemp("tiny") / "ds")


@pytest.fixture(scope="session")
def tiny_dataset_val(tmp_path_factory):
    """As tiny_dataset with a 'val' split."""
    return write_tiny_dataset(tmp_path_factory.mktemp("tinyval") / "ds", val=True, cycles=8)
