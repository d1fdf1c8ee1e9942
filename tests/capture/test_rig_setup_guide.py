"""docs/rig-setup.md cannot rot: its commands run on the simulated rig, its hardware-only commands
parse with their tool's own parser, its troubleshooting messages are the ones the code prints."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GUIDE = ROOT / "docs" / "rig-setup.md"


def _blocks(kind: str) -> list[list[str]]:
    """The `tdcr` command lines (without `tdcr`) of the guide's ```kind blocks, in order."""
    text = GUIDE.read_text()
    cmds = []
    for body in re.findall(rf"^```{kind}\n(.*?)^```", text, flags=re.M | re.S):
        for line in body.splitlines():
            if line.strip():
                words = shlex.split(line)
                assert words[0] == "tdcr", f"{GUIDE}: a ```{kind} line that is no tdcr command: {line}"
                cmds.append(words[1:])
    return cmds


def _on_the_fake_rig(args: list[str]) -> list[str]:
    out = []
    for a in args:
        out.append("fake" if a == "rig.yaml" and out and out[-1] == "--rig" else a)
    if args[0] == "capture":
        out.append("--fast")                     # the simulated rig, faster than real time
    return out


@pytest.mark.slow
def test_the_guide_runs_on_the_simulated_rig(tmp_path):
    """~40 s on an idle 2-core machine (the simulated calibration is most of it)."""
    cmds = _blocks("console")
    assert [c[0] for c in cmds] == ["calibrate", "calibrate", "rig", "capture", "label", "view"]
    (tmp_path / "programs").symlink_to(ROOT / "programs")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OMP_NUM_THREADS="1")
    for args in cmds:
        argv = _on_the_fake_rig(args)
        res = subprocess.run([sys.executable, "-m", "tdcr_cli", "-q", *argv], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=240)
        assert res.returncode == 0, f"tdcr {shlex.join(argv)} exited {res.returncode}:\n{res.stdout}\n{res.stderr}"
    assert (tmp_path / "recordings" / "first" / "first.labels.mcap").is_file()
    assert (tmp_path / "recordings" / "first" / "first.rrd").is_file()


@pytest.mark.parametrize("args", _blocks("rig"), ids=lambda a: " ".join(a[:2]))
def test_hardware_commands_parse(args):
    """The commands that need the camera: their tool's parser takes them as written."""
    import importlib

    from tdcr_cli.main import COMMANDS

    module = importlib.import_module(COMMANDS[args[0]][0])
    module.build_parser().parse_args(args[1:])          # SystemExit(2) on a flag it lacks


def test_troubleshooting_messages_are_the_codes():
    text = GUIDE.read_text()
    table = text[text.index("## Troubleshooting"):]
    messages = re.findall(r"^\| `([^`]+)` \|", table, flags=re.M)
    assert len(messages) >= 8
    source = "\n".join(p.read_text() for d in ("capture", "calibration", "labeling", "tdcr", "training")
                       for p in (ROOT / d).rglob("*.py"))
    for msg in messages:
        # a quoted word in the guide may be an f-string field in the code ('markers' <- {name!r})
        pattern = re.sub(r"'\w+'", lambda m: r"(?:'\w+'|\{\w+!r\})", re.escape(msg).replace(r"\'", "'"))
        assert re.search(pattern, source), f"{GUIDE}: troubleshooting message {msg!r} is printed nowhere"
