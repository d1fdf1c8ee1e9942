"""`tdcr estimate`: the shape of the robot from a trained model, live on the rig or offline.

Modules: `model` (a run folder made ready: predictor, history and image rules, calibration
check), `history` (the dataset's tendon window, built frame by frame), `shape` (the Bezier),
`sidecar` (`<session>.estimate.mcap`), `source` (reading recordings), `offline`, `loop` (the
live worker: newest frame first, skipped frames counted), `live` (the capture session),
`live_view` (Rerun), `cli`.
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from .cli import main as _main
    return _main(argv)
