"""`tdcr bench devices` runs and prints one JSON object with the contract's keys."""

from __future__ import annotations

import json

from benchmarks import devices


def test_encoder_figures_short_run():
    figs = devices.encoder_figures(duration_s=0.6, warmup_s=0.3)
    assert figs["encoder_loss"] == 0.0 and figs["encoder_lost_reports_driver"] == 0
    assert abs(figs["encoder_rate_hz"] - 500.0) < 1.0
    assert figs["encoder_q_error_counts_max"] < 4.0


def test_main_prints_one_json_object(capsys, monkeypatch):
    monkeypatch.setattr(devices, "encoder_figures", lambda *a, **k: {"encoder_rate_hz": 500.0,
                        "encoder_loss": 0.0, "clock_offset_error_us": 1.0, "clock_drift_error_ppm": 0.5})
    assert devices.main(["--json", "--no-camera", "--duration", "0.1"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("encoder_rate_hz", "encoder_loss", "clock_offset_error_us", "clock_drift_error_ppm",
                "camera_fps", "camera_drops"):
        assert key in out
