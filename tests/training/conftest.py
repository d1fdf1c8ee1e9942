"""Fixtures of the training tests."""

from __future__ import annotations

import pytest

from tiny_dataset import write_tiny_dataset


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A valid export-format dataset: 1 session, 6 cycles of 40 frames, T=6, 32x32 images, markers 3,4,5."""
    return write_tiny_dataset(tmp_path_factory.mktemp("tiny") / "ds")


@pytest.fixture(scope="session")
def tiny_dataset_val(tmp_path_factory):
    """As tiny_dataset with a 'val' split."""
    return write_tiny_dataset(tmp_path_factory.mktemp("tinyval") / "ds", val=True, cycles=8)
