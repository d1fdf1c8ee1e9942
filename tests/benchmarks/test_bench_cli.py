"""`tdcr bench NAME`: the dispatcher over benchmarks/NAME.py."""

from benchmarks.cli import available, main


def test_bench_dispatcher_lists_unknown(capsys):
    assert "sim" in available() and "cli" not in available()
    assert main(["no-such-bench"]) == 2
    err = capsys.readouterr().err
    assert "no-such-bench" in err and "sim" in err
