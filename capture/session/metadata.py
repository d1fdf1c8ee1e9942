"""The session's name and its `session` metadata record."""

from __future__ import annotations

import re
import socket
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from capture.program import Program, Trajectory
from capture.session.config import SessionConfig, check_session_name


def software_version() -> str:
    try:
        from importlib.metadata import version
        return version("tdcr-shape")
    except Exception:
        return "unknown"


def _component(text: str) -> str:
    """Free text (a load, a program's name) as part of a file name: unsafe characters -> '_'."""
    safe = re.sub(r"\.\.+", "_", re.sub(r"[^A-Za-z0-9._+-]", "_", text))
    return re.sub(r"_+", "_", safe).strip("._") or "_"


def session_name(cfg: SessionConfig, program: Program, t_ns: int) -> str:
    if cfg.session_name:
        return check_session_name(cfg.session_name)
    stamp = datetime.fromtimestamp(t_ns / 1e9, timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}_{_component(cfg.load)}_{_component(program.name)}"


def session_metadata(cfg: SessionConfig, rig: Any, program: Program, traj: Trajectory, name: str,
                     t_start: int, duration_s: float) -> dict[str, Any]:
    return {
        "session": name,
        "rig_id": rig.rig_id,
        "rig_kind": rig.kind,
        "load": rig.load_name,
        "load_detail": rig.load_detail,
        "program": program.name,
        "program_sha256": program.sha256,
        "program_file": Path(program.path).name,
        "program_duration_s": f"{traj.duration_s:.6f}",
        "program_cycles": str(len(traj.cycle_starts)),
        "tendon_radius_m": repr(rig.tendon_radius_m),
        "calibration_id": rig.calibration_id,
        "calibration_source": rig.calibration_source,
        "software_version": software_version(),
        "operator": cfg.operator,
        "note": cfg.note,
        "start_ns": str(t_start),
        "start_utc": datetime.fromtimestamp(t_start / 1e9, timezone.utc).isoformat(),
        "duration_s": f"{duration_s:.6f}",
        "fps": str(cfg.fps),
        "width": str(cfg.width),
        "height": str(cfg.height),
        "color_format": cfg.color_format,
        "jpeg_quality": str(cfg.jpeg_quality),
        "depth_scale_m": repr(rig.depth_scale_m),
        "clock": type(rig.clock).__name__,
        "clock_factor": repr(float(rig.clock.factor)),
        "host": socket.gethostname(),
        "format": "tdcr-recording/1",
    }
