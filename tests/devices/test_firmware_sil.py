"""The reference firmware on the PC: its codec check, and what only a firmware with a timer
interrupt and a main loop does (a late loop sends late and loses nothing; its 32-bit clock wraps).
The host driver's tests against it are the `make_controller` tests of test_serial_driver.py and
test_serial_fake.py."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from fixtures.firmware_sil import MICROS_START
from fixtures.waiting import wait_until


def test_codec_matches_the_protocol_document(firmware_build):
    """firmware/host_test.cpp: CRC check value, the document's byte dumps, garbage and fuzzing."""
    res = subprocess.run([str(firmware_build / "host_test")], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stdout + res.stderr


@pytest.mark.parametrize("controller_kind", ["firmware"], indirect=True)
def test_a_late_main_loop_sends_late_and_loses_nothing(make_controller):
    """The interrupt samples on its grid while loop() stalls; the samples go out late, none lost,
    none re-timed, across the MCU's micros() wrap (2.5 s after boot); a stall longer than the
    sample ring (256 samples, 0.5 s at 500 Hz) loses the overflow, counted and flagged."""
    clock, c, drv = make_controller()
    assert c.sil is not None
    clock.sleep(0.3)
    drv.drain()
    c.sil.stall_loop(0.3)
    assert wait_until(clock, lambda: drv.latest().mcu_time_us > 2**32 + 200_000, 4.0)    # past the wrap
    samples = drv.drain()
    assert drv.stats["lost_reports"] == 0 and drv.stats["disconnects"] == 0
    mcu = np.array([s.mcu_time_us for s in samples])
    assert MICROS_START < mcu[0] < 2**32 < mcu[-1]       # the wrap, extended to 64 bits
    assert np.abs(np.diff(mcu) - 2000).max() < 100, np.diff(mcu)
    # the stall shows as late arrival, never as a gap
    late = np.array([s.arrival_ns - s.host_ns for s in samples])
    assert late.max() > 0.25e9 and np.median(late) < 5e6
    c.sil.stall_loop(0.8)
    assert wait_until(clock, lambda: drv.stats["lost_reports"] > 0, 2.0)
    clock.sleep(0.1)
    lost = drv.stats["lost_reports"]
    assert 100 <= lost <= 200, lost                     # 0.8 s x 500 Hz less the 255 the ring holds
    flagged = [s for s in drv.recent(500) if s.status & (1 << 6)]     # TX_OVERFLOW
    assert flagged
    assert drv.stats["disconnects"] == 0
