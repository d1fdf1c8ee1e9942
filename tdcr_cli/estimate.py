"""`tdcr estimate`: training.estimate's command with the rig opened by the capture daemon.

Offline estimation needs nothing but training; live estimation opens the rig as `tdcr capture`
does (capture.daemon.open_session), which training, beside capture in the stages layer, does not
import itself.
"""

from __future__ import annotations

from typing import Any, Callable


def capture_rig(settings: dict) -> tuple[Any, Callable]:
    """training.estimate.live.OpenRig over the capture daemon."""
    from capture.daemon import SessionConfig, open_session

    return open_session(SessionConfig(**settings))


def main(argv: list[str] | None = None) -> int:
    from training.estimate.cli import main as estimate_main

    return estimate_main(argv, open_rig=capture_rig)
