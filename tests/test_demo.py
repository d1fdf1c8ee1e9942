"""The demo end to end on a short program: calibrate, record, label, view, export, train,
evaluate, estimate."""

import json

import numpy as np

from tdcr_cli.demo import main


def test_short_demo_end_to_end(tmp_path, capsys):
    rec, out, ds = tmp_path / "rec", tmp_path / "out", tmp_path / "ds"
    argv = ["--out", str(out), "--recordings", str(rec), "--dataset", str(ds), "--quiet",
            "--program", "programs/smoke.yaml", "--loads", "free,fe1", "--split", "random", "--jobs", "1",
            "--models", "tfe,esn"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    for load in ("free", "fe1"):
        assert (out / f"preview_{load}.png").stat().st_size > 10_000
    assert (out / "calibration.json").exists()
    sessions = sorted(rec.glob("*.mcap"))
    raw = [s for s in sessions if not s.name.endswith((".labels.mcap", ".estimate.mcap"))]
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
    # the other models trained into run folders of their own
    for model in ("tfe", "esn"):
        assert json.loads((out / model / "run.json").read_text())["model"] == model
        assert (out / model / "predictions_test.npz").is_file()
    # tdcr evaluate of every demo run: the tables in the terminal, the report with ST-Net's attention
    for title in ("Table I: RMSE per coordinate, mm", "Table I: Max error per coordinate, mm",
                  "Table II: RMSE per load condition, mm"):
        assert title in printed, title
    report = json.loads((out / "report" / "report.json").read_text())
    assert {r["name"] for r in report["runs"]} == {"stnet", "tfe", "esn"}
    assert (out / "report" / "attention_stnet.png").is_file() and (out / "report" / "report.md").is_file()
    overall = next(ln for ln in printed.splitlines() if ln.strip().startswith("Overall"))
    assert all(np.isfinite(float(v)) for v in overall.split()[1:])
    # an offline estimate of a demo session with the demo's ST-Net, judged against the truth
    sidecars = [s for s in sessions if s.name.endswith(".estimate.mcap")]
    assert len(sidecars) == 1 and sidecars[0].stat().st_size > 0
    line = next(ln for ln in printed.splitlines() if "estimates of" in ln)
    assert int(line.split()[0]) > 0
    est_rmse = float(line.split("RMSE against /sim/truth ")[1].split(" mm")[0])
    assert np.isfinite(est_rmse) and est_rmse < 50
