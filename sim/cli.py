"""`tdcr sim ...`: look at the simulated rig and solve shapes from the command line."""

from __future__ import annotations

import argparse
import json
import logging
import sys

import numpy as np

log = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tdcr sim", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    pv = sub.add_parser("preview", help="render one frame: colour + true markers | depth colour map",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    pv.add_argument("--load", default="fe1", help="load preset: free, fe1, fe2, fe3")
    pv.add_argument("--out", default="preview.png", help="PNG to write")
    pv.add_argument("--bend-deg", type=float, default=40.0, help="bend angle of the tendon input")
    pv.add_argument("--dir-deg", type=float, default=30.0, help="bending direction about the base z axis")
    pv.add_argument("--q", type=float, nargs=4, metavar="Q", help="motor displacements in mm (overrides --bend-deg)")
    pv.add_argument("--markers", choices=("identical", "distinct"), default="identical", help="marker colours")
    pv.add_argument("--seed", type=int, default=0)
    pv.add_argument("--no-noise", action="store_true", help="no colour or depth noise")
    pv.add_argument("--raw", help="also write the bare colour image (what the camera delivers) here")
    so = sub.add_parser("solve", help="solve one shape and print tip and marker positions as JSON",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    so.add_argument("--load", default="free")
    so.add_argument("--bend-deg", type=float, default=30.0)
    so.add_argument("--dir-deg", type=float, default=0.0)
    so.add_argument("--q", type=float, nargs=4, metavar="Q", help="effective tendon displacements in mm")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from tdcr.robot import ConfigError
    try:
        if args.cmd == "preview":
            return _preview(args)
        return _solve(args)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"tdcr sim {args.cmd}: {exc}", file=sys.stderr)
        return 2


def _preview(args) -> int:
    from sim.camera import SimCamera
    from sim.depth_noise import DepthNoiseConfig
    from sim.preview import render_preview, save_png
    from sim.render import RenderOptions
    from sim.scene import SceneStyle
    from sim.world import WorldConfig

    cam = SimCamera(color_noise_std=0.0 if args.no_noise else 2.0,
                    depth_noise=DepthNoiseConfig(enabled=not args.no_noise))
    cfg = WorldConfig(camera=cam, scene=SceneStyle(marker_colors=args.markers), seed=args.seed,
                      render=RenderOptions(color_noise=not args.no_noise, depth_noise=not args.no_noise))
    q = None if args.q is None else np.asarray(args.q) * 1e-3
    img, obs, _ = render_preview(args.load, args.bend_deg, args.dir_deg, q, cfg)
    out = save_png(args.out, img)
    if args.raw:
        save_png(args.raw, obs.color)
    vis = "".join("1" if v else "0" for v in obs.truth.marker_visible)
    print(f"{out}  (load {args.load}, markers visible {vis})")
    return 0


def _solve(args) -> int:
    from sim.checks import bend_to_q
    from tdcr.robot import RobotConfig
    from sim.statics import StaticsModel

    rb = RobotConfig()
    q = bend_to_q(rb, np.radians(args.bend_deg), np.radians(args.dir_deg)) if args.q is None \
        else np.asarray(args.q) * 1e-3
    shape = StaticsModel(rb, args.load).solve_displacements(q)
    out = {"load": args.load, "q_m": q.tolist(), "tip_m": shape.tip.tolist(),
           "markers_base_m": shape.points_at(rb.marker_s).tolist(), "tension_n": shape.tension.tolist()}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
