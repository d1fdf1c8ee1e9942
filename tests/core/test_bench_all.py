"""`tdcr bench all` runs every benchmark but the hour-long `paper` one, and says so in its help."""

import json

import benchmarks.cli as bench_cli


def test_all_leaves_out_the_paper_bench(monkeypatch, capsys):
    ran = []
    monkeypatch.setattr(bench_cli, "_run_one_isolated", lambda name, timeout: ran.append(name) or {"ok": 1})
    assert bench_cli.main(["all", "--json"]) == 0
    results = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "paper" in bench_cli.available() and "paper" not in ran
    assert set(ran) == set(results) == set(bench_cli.available()) - {"paper"}
    assert bench_cli.main(["--help"]) == 0
    assert "except paper" in capsys.readouterr().out
