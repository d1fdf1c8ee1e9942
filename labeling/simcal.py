"""A labelling calibration for the simulated rig, from its truth.

The simulated camera's true intrinsics, extrinsics and depth scale/bias, plus an HSV-box marker
colour model fitted to the pixels the renderer labels as marker pixels (JPEG round trip
included, as the labeller sees them). The benchmark uses it so that the labeller's own error is
measured, not calibration's; the demo may use it where a measured calibration (with a `markers`
section, `calibration.sim.calibrate_simulated_rig`) is not at hand.
"""

from __future__ import annotations

import numpy as np


def sim_calibration(world):
    """Truth calibration of a SimWorld plus a colour model fitted on truth-labelled marker pixels."""
    from tdcr.calibration_file import Calibration, DepthCal, ExtrinsicsCal, IntrinsicsCal
    from sim.marker_colours import marker_colour_model

    tc = world.truth_calibration()
    markers = marker_colour_model(world.config)
    return Calibration(
        rig_id="sim", created_ns=0,
        intrinsics=IntrinsicsCal(**tc["intrinsics"], source="sim_truth"),
        depth=DepthCal(depth_scale_m=float(tc["depth_scale_m"]), depth_bias_m=float(tc["depth_bias_m"]),
                       method="sim_truth"),
        extrinsics=ExtrinsicsCal.from_matrix(np.asarray(tc["base_T_camera"], float), method="sim_truth"),
        markers=markers, notes={"by": "benchmarks.label", "markers": "fitted on truth-labelled pixels"})
