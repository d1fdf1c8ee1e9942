"""`tdcr bench export` prints one JSON object with the figures the issue asks for."""

from __future__ import annotations

import json

from benchmarks import export as bench


def test_bench_prints_its_figures(capsys, tmp_path):
    rc = bench.main(["--json", "--sessions", "1", "--cycles", "2", "--cycle-s", "0.6", "--image-size", "32",
                     "--history", "4", "--batch-size", "8", "--keep", str(tmp_path)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("samples_per_s", "bytes_per_sample", "load_samples_per_s"):
        assert out[key] > 0
    assert out["bytes_per_sample"] >= 32 * 32 * 3 + 4 * 4 * 4 + 5 * 3 * 4


def test_bench_on_recordings_that_cannot_be_exported(capsys, tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"nope")
    assert bench.main(["--recordings", str(junk), "--keep", str(tmp_path / "w")]) == 1
    assert "junk.mcap" in capsys.readouterr().err
