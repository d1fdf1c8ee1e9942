import subprocess
import sys

import pytest

from tdcr_cli.main import COMMANDS, _available, main


def test_usage_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert f"  {name}" in out


def test_unknown_command_is_an_error(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err


@pytest.mark.parametrize("name", [n for n, (m, _) in COMMANDS.items() if _available(m)])
def test_every_available_command_has_help(name):
    res = subprocess.run([sys.executable, "-m", "tdcr_cli", name, "--help"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "usage" in res.stdout.lower()
