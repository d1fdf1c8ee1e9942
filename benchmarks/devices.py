"""`tdcr bench devices --json`: the device drivers against their fakes, as one JSON object.

Motor controller (the real SerialController against the pty firmware emulator, motors moving):
  encoder_rate_hz            reports delivered per second of host time (between the first and
                             last delivered report, at the instants the firmware sampled them)
  encoder_loss               lost reports / reports sampled by the firmware in the window
  encoder_q_error_counts_max |q - true motor displacement| at the sampled instants, in counts
  encoder_latency_ms_p50/p95 parse time - mapped sample time (what the reader thread adds)
  clock_offset_error_us      |fitted - true| host time of the MCU clock, max over the window
  clock_drift_error_ppm      fitted drift - injected drift
  clock_residual_us          RMS residual of the fit
  driver_cpu_percent         CPU of the driver's reader thread, % of one core per wall second
  fake_controller_cpu_percent  the same for the emulator thread
Camera (capture.cameras.bench.camera_figures, the real RealSenseCamera against the fake D435):
  camera_fps, camera_drops and the camera_* details it reports.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

import numpy as np
import psutil

from capture.motors.base import ControllerConfig
from capture.motors.fake_controller import FakeController, FakeControllerConfig
from capture.motors.serial_controller import SerialController
from sim.motors import MotorBank, MotorConfig
from tdcr.clock import HostClock, ScaledClock

log = logging.getLogger(__name__)


def _thread_cpu_s(thread) -> float | None:
    """CPU seconds (user + system) of one Python thread, through its native id."""
    tid = getattr(thread, "native_id", None)
    if tid is None:
        return None
    for t in psutil.Process().threads():
        if t.id == tid:
            return t.user_time + t.system_time
    return None


def encoder_figures(duration_s: float = 5.0, report_hz: float = 500.0, factor: float = 1.0,
                    drift_ppm: float = 45.0, offset_us: int = 987_654_321, warmup_s: float = 2.5,
                    ping_hz: float = 10.0) -> dict:
    """Stream for warmup_s + duration_s of host time while the motors follow a slow pattern."""
    clock = HostClock() if factor == 1.0 else ScaledClock(factor)
    bank = MotorBank(MotorConfig(), clock)
    fake_cfg = FakeControllerConfig(report_hz=report_hz, mcu_drift_ppm=drift_ppm, mcu_offset_us=offset_us)
    fake = FakeController(bank, clock, fake_cfg)
    drv = SerialController(ControllerConfig(port=fake.start(), report_hz=report_hz, ping_hz=ping_hz), clock)
    wall0 = time.perf_counter()
    drv.open()
    try:
        t_warm = clock.now_ns() + int(warmup_s * 1e9)
        k = 0
        while clock.now_ns() < t_warm:
            clock.sleep(0.1)
        drv.drain()
        stats0 = drv.stats
        cpu0 = (_thread_cpu_s(drv._thread), _thread_cpu_s(fake._thread), time.perf_counter())
        t_end = clock.now_ns() + int(duration_s * 1e9)
        samples = []
        while clock.now_ns() < t_end:
            k += 1
            drv.move_to(0.004 * np.sin(0.7 * k + np.arange(4) * np.pi / 2))
            clock.sleep(0.25)
            samples += drv.drain()
        clock.sleep(0.05)
        samples += drv.drain()
        cpu1 = (_thread_cpu_s(drv._thread), _thread_cpu_s(fake._thread), time.perf_counter())
        stats = drv.stats
        model, truth = drv.clock_model(), fake.true_clock_model()
        sent = {s: (t, counts) for s, _, counts, t in fake.sent_reports()}
    finally:
        drv.close()
        fake.stop()
    if len(samples) < 2:
        raise RuntimeError("no encoder reports arrived")
    seqs = np.array([s.seq for s in samples])
    sampled = int(seqs[-1] - seqs[0] + 1)
    host = np.array([s.host_ns for s in samples], dtype=np.int64)
    mcu = np.array([s.mcu_time_us for s in samples])
    true_host = np.array([sent[s.seq][0] for s in samples], dtype=np.int64)
    off_err = np.abs([model.to_host_ns(int(m)) - truth.to_host_ns(int(m)) for m in mcu[::10]])
    cpm = np.asarray(fake_cfg.counts_per_m)
    q_err = np.array([np.abs(s.q - bank.position_at(int(t))) * cpm for s, t in zip(samples, true_host)])
    latency = np.array([s.arrival_ns - s.host_ns for s in samples]) / 1e6
    wall = cpu1[2] - cpu0[2]

    def pct(i: int) -> float | None:
        return None if cpu0[i] is None or cpu1[i] is None else 100.0 * (cpu1[i] - cpu0[i]) / wall
    return {
        "encoder_rate_hz": float((len(samples) - 1) / ((true_host[-1] - true_host[0]) * 1e-9)),
        "encoder_rate_config_hz": report_hz,
        "encoder_reports": len(samples),
        "encoder_loss": float(1.0 - len(samples) / sampled),
        "encoder_lost_reports_driver": int(stats["lost_reports"] - stats0["lost_reports"]),
        "encoder_crc_errors": int(stats["crc_errors"] - stats0["crc_errors"]),
        "encoder_q_error_counts_max": float(q_err.max()),
        "encoder_time_error_us_p95": float(np.percentile(np.abs(host - true_host), 95) / 1e3),
        "encoder_latency_ms_p50": float(np.percentile(latency, 50)),
        "encoder_latency_ms_p95": float(np.percentile(latency, 95)),
        "clock_offset_error_us": float(off_err.max() / 1e3),
        "clock_drift_error_ppm": float(model.drift_ppm - truth.drift_ppm),
        "clock_drift_injected_ppm": drift_ppm,
        "clock_residual_us": float(model.residual_ns / 1e3),
        "clock_samples": int(model.n_samples),
        "driver_cpu_percent": pct(0),
        "fake_controller_cpu_percent": pct(1),
        "encoder_clock_factor": factor,
        "encoder_duration_s": duration_s,
        "encoder_wall_s": time.perf_counter() - wall0,
    }


def camera_part(duration_s: float, factor: float, world: str = "pattern") -> dict:
    try:
        from capture.cameras.bench import camera_figures
    except ImportError as exc:
        return {"camera_fps": None, "camera_drops": None,
                "camera_note": f"capture.cameras.bench.camera_figures not available: {exc}"}
    if world == "sim":           # the fake D435 streaming the simulated world's renders
        from sim.world import SimWorld, WorldConfig
        clock = HostClock() if factor == 1.0 else ScaledClock(factor)
        return camera_figures(duration_s, world=SimWorld(WorldConfig(), clock), factor=factor, clock=clock)
    return camera_figures(duration_s, factor=factor)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr bench devices", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=5.0, help="host seconds measured per device (default 5)")
    ap.add_argument("--report-hz", type=float, default=500.0, help="encoder report rate (default 500)")
    ap.add_argument("--factor", type=float, default=1.0, help="ScaledClock factor, the fast capture mode")
    ap.add_argument("--drift-ppm", type=float, default=45.0, help="injected MCU clock drift")
    ap.add_argument("--no-camera", action="store_true", help="skip the camera figures")
    ap.add_argument("--camera-world", choices=("pattern", "sim"), default="pattern",
                    help="what the fake camera shows: a cheap pattern, measuring the driver (default), "
                         "or the SimWorld's renders")
    ap.add_argument("--json", action="store_true", help="print one JSON object (the output anyway)")
    args = ap.parse_args(argv)
    if args.duration <= 0 or args.report_hz <= 0 or args.factor <= 0:
        ap.error("--duration, --report-hz and --factor must be > 0")
    logging.basicConfig(level=logging.WARNING)
    figs = encoder_figures(args.duration, args.report_hz, args.factor, args.drift_ppm)
    if args.no_camera:
        figs.update(camera_fps=None, camera_drops=None, camera_note="skipped (--no-camera)")
    else:
        figs.update(camera_part(args.duration, args.factor, args.camera_world))
    print(json.dumps(figs, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
