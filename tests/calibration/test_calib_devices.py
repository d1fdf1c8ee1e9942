"""Encoders, MCU clock and marker-based extrinsics against synthetic truths."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.clock import fit_clock
from calibration.encoders import fit_encoders, from_mechanism
from calibration.extrinsics import extrinsics_from_markers, kabsch, pose_difference
from tdcr.calibration_file import CalibrationError


def test_encoder_zero_sign_and_counts_per_metre():
    rng = np.random.default_rng(0)
    zero = np.array([1200, -340, 15, 70000])
    cpm = np.array([101_000.0, 98_500.0, 250_000.0, 40_000.0])
    sign = np.array([1, -1, 1, -1])
    q = rng.uniform(-0.01, 0.01, (25, 4))
    counts = np.round(zero + sign * cpm * (q + rng.normal(0, 5e-6, q.shape)))
    straight = np.round(zero + rng.normal(0, 1.0, (10, 4)))
    cal, fig = fit_encoders(counts, q, straight)
    assert cal.sign == tuple(sign)
    np.testing.assert_allclose(cal.counts_per_m, cpm, rtol=2e-3)
    np.testing.assert_allclose(cal.zero_counts, zero, atol=2)
    assert fig["encoder_residual_m"] < 2e-5
    # and it inverts: counts -> displacement
    np.testing.assert_allclose(cal.to_q(counts[0]), q[0], atol=3e-5)


def test_encoder_refusals():
    q = np.zeros((5, 4))
    with pytest.raises(CalibrationError, match="tendon 1 moved only"):
        fit_encoders(np.zeros((5, 4)), q)
    q = np.linspace(-0.01, 0.01, 20)[:, None].repeat(4, axis=1)
    slipping = 1e5 * q + 800 * np.sign(np.sin(np.arange(20)))[:, None]   # 8 mm of backlash
    with pytest.raises(CalibrationError, match="do not follow"):
        fit_encoders(slipping, q)
    cal = from_mechanism(4096, 19.0, 0.005)
    assert cal.counts_per_m[0] == pytest.approx(4096 * 19 / (2 * np.pi * 0.005))


def test_clock_offset_and_drift_recovered():
    rng = np.random.default_rng(1)
    a_true, drift = 1 + 35e-6, 35e-6
    host0 = 1_797_000_000_000_000_000
    send = host0 + np.sort(rng.uniform(0, 20e9, 400)).astype(np.int64)
    up = (150e3 + rng.exponential(300e3, 400)).astype(np.int64)     # USB latency, ns
    down = (150e3 + rng.exponential(300e3, 400)).astype(np.int64)
    at_mcu = send + up
    b_true = host0 - 5_000_000_000 * a_true      # the MCU booted 5 s before host0
    mcu_us = np.floor((at_mcu - b_true) / a_true / 1000).astype(np.int64)
    recv = at_mcu + down
    cal, fig = fit_clock(list(zip(send, recv, mcu_us)))
    assert cal.drift_ppm == pytest.approx(drift * 1e6, abs=3)
    # mapping error over the session, against the true instants at the MCU
    err = np.array([cal.to_clock_model().to_host_ns(int(m)) for m in mcu_us]) - at_mcu
    assert np.abs(np.median(err)) < 100e3 and np.abs(err).max() < 400e3
    assert fig["clock_residual_heldout_ns"] < 200e3
    with pytest.raises(CalibrationError, match="received before"):
        fit_clock([(10, 5, 1)] * 8)


def test_kabsch_recovers_pose_and_rejects_bad_fits():
    rng = np.random.default_rng(2)
    R = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.02, -0.3, 0.1]
    cam = rng.uniform(-0.05, 0.05, (12, 3)) + [0, 0, 0.35]
    base = cam @ R.T + T[:3, 3] + rng.normal(0, 2e-4, cam.shape)
    ext = extrinsics_from_markers(cam, base)
    dt, dr = pose_difference(ext.matrix(), T)
    # rotation error ~ noise / (spread * sqrt(n)) ~ 0.1 deg, times the 0.35 m lever arm
    assert dt < 2e-3 and dr < 0.3 and ext.residual_m < 4e-4
    with pytest.raises(CalibrationError, match="collinear"):
        kabsch(np.outer(np.linspace(0, 0.1, 5), [0, 0, 1]), np.outer(np.linspace(0, 0.1, 5), [0, 0, 1]))
    with pytest.raises(CalibrationError, match="residual"):
        extrinsics_from_markers(cam, base + rng.normal(0, 0.01, cam.shape))


def test_simulated_controller_encoders_and_clock_through_the_driver():
    """The fake controller's encoders have their own zero, scale and sign; the real serial
    driver reads them over a pty while the simulated motors (the dial gauge) say where the
    tendons really are."""
    fake_mod = pytest.importorskip("capture.motors.fake_controller")
    from sim.motors import MotorBank

    from calibration.sim_controller import calibrate_simulated_controller
    from tdcr.clock import HostClock

    class World:
        pass

    clock = HostClock()
    world = World()
    world.motors = MotorBank(clock=clock)
    truth = fake_mod.FakeControllerConfig(counts_per_m=(190e3, 205e3, 200e3, 180e3),
                                          zero_counts=(120, -40, 0, 33), sign=(1, -1, 1, -1),
                                          mcu_drift_ppm=-42.0)
    enc, clk, figs = calibrate_simulated_controller(world, clock, truth)
    assert enc.sign == truth.sign
    np.testing.assert_allclose(enc.counts_per_m, truth.counts_per_m, rtol=5e-4)
    np.testing.assert_allclose(enc.zero_counts, truth.zero_counts, atol=2)
    a, b = figs["_true_clock"]
    mcu_us = truth.mcu_offset_us + 10_000_000        # within the session
    err_ns = clk.to_clock_model().to_host_ns(mcu_us) - (a * mcu_us * 1000 + b)
    assert abs(err_ns) < 200_000, err_ns          # typically ~5 us; loaded machines are noisier
    assert abs(clk.drift_ppm - (1 / (1 + truth.mcu_drift_ppm * 1e-6) - 1) * 1e6) < 5
