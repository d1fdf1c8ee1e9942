"""`tdcr demo`: the main job end to end on the simulated rig.

For now one step: preview frames of the simulated rig in each load condition (colour with the
true markers | depth), written as PNGs and printed. Later steps (record, label, export, train,
evaluate) append to `STEPS`.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)

LOADS = ("free", "fe1", "fe2", "fe3")


def step_previews(out: Path, args) -> list[Path]:
    """One preview per load condition, the robot bent 40 degrees."""
    from tqdm import tqdm

    from sim.preview import render_preview, save_png

    paths = []
    for load in tqdm(LOADS, desc="previews", unit="load", disable=args.quiet):
        img, obs, _ = render_preview(load, bend_deg=40.0, direction_deg=args.direction)
        paths.append(save_png(out / f"preview_{load}.png", img))
        save_png(out / f"color_{load}.png", obs.color)
    return paths


STEPS = [("previews of the simulated rig", step_previews)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr demo", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--out", default="runs/demo", help="folder for everything the demo writes")
    ap.add_argument("--direction", type=float, default=30.0, help="bending direction of the previews, deg")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i, (title, step) in enumerate(STEPS, 1):
        t0 = time.perf_counter()
        print(f"[{i}/{len(STEPS)}] {title}")
        for p in step(out, args):
            print(f"    {p}")
        log.info("%s took %.1f s", title, time.perf_counter() - t0)
    print(f"demo done: outputs in {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
