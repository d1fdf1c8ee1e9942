"""`tdcr bench estimate` without the ST-Net in the build says so instead of failing."""

from __future__ import annotations

import importlib.util
import json

from benchmarks import estimate as bench


def test_bench_skips_without_stnet(monkeypatch, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "training.stnet" else real(name, *a))
    assert bench.main(["--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert "training.stnet" in out["skipped"]
