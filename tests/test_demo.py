"""The demo end to end on a short program: calibrate, record, label, view, export."""

import json

import numpy as np

from tdcr_cli.demo import main


def test_short_demo_end_to_end(tmp_path, capsys):
    rec, out, ds = tmp_path / "rec", tmp_path / "out", tmp_path / "ds"
    argv = ["--out", str(out), "--recordings", str(rec), "--dataset", str(ds), "--quiet",
            "--program", "programs/smoke.yaml", "--loads", "free,fe1", "--split", "random", "--jobs", "1"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    for load in ("free", "fe1"):
        assert (out / f"preview_{load}.png").stat().st_size > 10_000
    assert (out / "calibration.json").exists()
    sessions = sorted(rec.glob("*.mcap"))
    raw = [s for s in sessions if not s.name.endswith(".labels.mcap")]
    assert len(raw) == 2 and all(s.with_name(s.name[:-5] + ".labels.mcap").exists() for s in raw)
    assert list(out.glob("*.rrd"))
    manifest = json.loads((ds / "manifest.json").read_text())
    counts = manifest["counts"]
    assert "demo done" in printed
    # the labels the demo printed are judged against the simulator's truth
    line = next(ln for ln in printed.splitlines() if "accuracy vs /sim/truth" in ln)
    rms = float(line.split("RMS ")[1].split(" mm")[0])
    assert np.isfinite(rms) and rms < 1.0
    assert counts["train"]["total"] > 0 and counts["test"]["total"] > 0
    assert set(counts["train"]["by_load"]) == {"free", "fe1"}
    # the short ST-Net training printed its test RMSE and left a run folder
    rmse = float(next(ln for ln in printed.splitlines() if "ST-Net RMSE" in ln).split("RMSE ")[1].split(" mm")[0])
    assert np.isfinite(rmse) and (out / "stnet" / "predictions_test.npz").is_file()
