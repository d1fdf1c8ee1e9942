"""`tdcr train` on bad input: one clear line, a non-zero exit, nothing half-written."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from training import train as train_cli

TINY = ["--image-size", "16", "--widths", "4,8", "--perceptual-weight", "0", "--pretrain-epochs", "1"]


def call(capsys, *argv):
    rc = train_cli.main(list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    return rc, [line for line in err if line.startswith("tdcr train")]


def test_help_lists_common_and_stnet_flags(capsys):
    with pytest.raises(SystemExit) as exc:
        train_cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--model", "--dataset", "--out", "--profile", "--seed", "--epochs", "--batch-size", "--lr",
                 "--val-fraction", "--device", "--overwrite", "--resume", "--test-splits", "--finetune-sfe",
                 "--pretrain-sfe", "--sfe-from"):
        assert flag in out, flag


def test_missing_dataset(tmp_path, capsys):
    rc, err = call(capsys, "--model", "tfe", "--dataset", str(tmp_path / "nope"), "--out", str(tmp_path / "r"))
    assert rc == 2 and len(err) == 1 and "not a dataset" in err[0]
    assert not (tmp_path / "r").exists()


def test_corrupt_dataset_fails_the_check(tmp_path, capsys, tiny_dataset):
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    arr = np.load(ds / "train" / "targets.npy")
    np.save(ds / "train" / "targets.npy", arr + 0.001)
    rc, err = call(capsys, "--model", "tfe", "--dataset", str(ds), "--out", str(tmp_path / "r"))
    assert rc == 1 and len(err) == 1 and "targets.npy" in err[0] and "sha256" in err[0]
    assert not (tmp_path / "r").exists()                   # nothing left behind


def test_existing_run_folder_needs_overwrite(tmp_path, capsys, tiny_dataset):
    out = tmp_path / "r"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    rc, err = call(capsys, "--model", "tfe", "--dataset", str(tiny_dataset), "--out", str(out), "--epochs", "1")
    assert rc == 1 and "exists" in err[0] and "--overwrite" in err[0]
    assert (out / "keep.txt").read_text() == "x"
    rc, _ = call(capsys, "--model", "tfe", "--dataset", str(tiny_dataset), "--out", str(out), "--epochs", "1",
                 "--overwrite")
    assert rc == 0 and not (out / "keep.txt").exists()


def test_resume_with_other_markers_or_settings(tmp_path, capsys, tiny_dataset):
    out = str(tmp_path / "r")
    base = ["--model", "tfe", "--dataset", str(tiny_dataset), "--out", out, "--epochs", "2"]
    assert call(capsys, *base)[0] == 0
    rc, err = call(capsys, *base, "--resume", "--markers", "4,5")
    assert rc == 1 and len(err) == 1 and "markers" in err[0]
    rc, err = call(capsys, *base[:-1], "3", "--resume")
    assert rc == 1 and "epochs" in err[0]
    assert call(capsys, *base, "--resume")[0] == 0          # a finished run resumes to itself


def test_resume_with_another_history_length(tmp_path, capsys, tiny_dataset):
    out = str(tmp_path / "r")
    assert call(capsys, "--model", "tfe", "--dataset", str(tiny_dataset), "--out", out, "--epochs", "1")[0] == 0
    from fixtures.tiny_dataset import write_tiny_dataset
    other = write_tiny_dataset(tmp_path / "t4", T=4)
    rc, err = call(capsys, "--model", "tfe", "--dataset", str(other), "--out", out, "--epochs", "1", "--resume")
    assert rc == 1 and "history T" in err[0]


def test_unknown_markers_and_bad_sizes(tmp_path, capsys, tiny_dataset):
    rc, err = call(capsys, "--model", "tfe", "--dataset", str(tiny_dataset), "--out", str(tmp_path / "a"),
                   "--markers", "1,2")
    assert rc == 1 and "markers [1, 2] are not in the dataset" in err[0]
    rc, err = call(capsys, "--model", "stnet", "--dataset", str(tiny_dataset), "--out", str(tmp_path / "b"),
                   "--image-size", "18", "--widths", "4,8,16")
    assert rc == 1 and "multiple of 4" in err[0]
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_nan_loss_stops_naming_the_step(tmp_path, capsys, tiny_dataset):
    rc, err = call(capsys, "--model", "tfe", "--dataset", str(tiny_dataset), "--out", str(tmp_path / "r"),
                   "--lr", "1e30", "--epochs", "5")
    assert rc == 1 and len(err) == 1
    assert "loss is nan" in err[0] or "loss is inf" in err[0]
    assert "epoch" in err[0] and "step" in err[0]
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    assert info["ended"] is None                           # the run did not claim to have finished
    assert info["failed"] == err[0].removeprefix("tdcr train: ")
