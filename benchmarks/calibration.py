"""`tdcr bench calibration --json`: calibration accuracy on the simulated rig against its truth.

Each trial perturbs the simulated camera (intrinsics, distortion, pose, depth bias) by its own
seed, calibrates the rig through the whole simulated world (`calibration.sim`), and compares the
result with the SimCamera the code never read. Reported: the worst trial (the tolerances are
worst-case claims) and the median, plus the time one calibration takes.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

import numpy as np

KEYS = ("intrinsics_error_rel", "extrinsic_trans_mm", "extrinsic_rot_deg", "depth_bias_error_mm",
        "reproj_rms_px")
TOLERANCES = {"intrinsics_error_rel": 0.005, "extrinsic_trans_mm": 1.0, "extrinsic_rot_deg": 0.2,
              "depth_bias_error_mm": 0.5}


def run(trials: int, seed: int, with_world: bool = True, through_driver: bool = True) -> dict:
    from calibration.sim import SimCalibrationConfig, calibrate_simulated_rig, calibration_errors
    from sim.camera import SimCamera

    rows, times, markers = [], [], []
    enc_clock: dict = {}
    for k in range(trials):
        rng = np.random.default_rng([seed, k])
        base = SimCamera(dist=tuple(rng.normal(0, 1, 5) * [0.08, 0.15, 5e-4, 5e-4, 0.05]))
        cam = base.perturbed(rng, focal_rel=0.02, principal_px=5.0, rot_rad=0.02, trans_m=0.01,
                             depth_bias_m=0.003)
        if with_world:
            from sim.world import WorldConfig
            rig = WorldConfig(camera=cam, seed=seed + k)
        else:
            rig = cam
        t0 = time.perf_counter()
        cfg = SimCalibrationConfig(seed=seed + k, progress=False, through_driver=through_driver,
                                   controller=(k == 0))
        cal = calibrate_simulated_rig(rig, None, cfg)
        times.append(time.perf_counter() - t0)
        rows.append(calibration_errors(cal, rig))
        if cal.encoders is not None and cal.clock is not None:
            enc_clock = {"encoder_residual_m": cal.errors.get("encoder_residual_m"),
                         "clock_residual_ns": cal.clock.residual_ns,
                         "clock_drift_ppm": cal.clock.drift_ppm}
        if cal.markers is not None:
            markers.append(cal.markers.separation)
    out: dict = {}
    for key in KEYS:
        vals = np.array([r[key] for r in rows])
        out[key] = float(vals.max())
        out[f"{key}_median"] = float(np.median(vals))
    out["depth_bias_err_est_mm_median"] = float(np.median([r["depth_bias_err_est_mm"] for r in rows]))
    out["camera_distance_m"] = float(np.median([r["camera_distance_m"] for r in rows]))
    if markers:
        out["marker_tpr_min"] = float(min(m["tpr"] for m in markers))
        out["marker_fpr_max"] = float(max(m["fpr"] for m in markers))
        out["markers_found_min"] = float(min(m["markers_found"] for m in markers))
    out.update(enc_clock)
    out["within_tolerance"] = all(out[k] <= v for k, v in TOLERANCES.items())
    out["calibration_s_median"] = float(np.median(times))
    out["trials"] = trials
    out["renderer"] = ("sim.world via fake D435 + RealSense driver" if with_world and through_driver
                       else "sim.world" if with_world else "sim.render (board only)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr bench calibration", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object (the default output)")
    ap.add_argument("--trials", type=int, default=3, help="perturbed rigs to calibrate (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--direct", action="store_true",
                    help="render the world directly instead of through the fake D435 and the driver")
    ap.add_argument("--board-only", action="store_true",
                    help="render only the board (no robot, mount or table): faster, no marker model")
    args = ap.parse_args(argv)
    logging.getLogger().setLevel(logging.WARNING)
    print(json.dumps(run(args.trials, args.seed, not args.board_only, not args.direct)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
