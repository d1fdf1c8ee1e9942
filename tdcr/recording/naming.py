"""File names of a session: the recording, its in-progress `.part`, its sidecars, its recovery."""

from __future__ import annotations

from pathlib import Path

PART_SUFFIX = ".part"
RECORDING_SUFFIX = ".mcap"
LABELS_SUFFIX = ".labels.mcap"
SIDECAR_KINDS = ("labels", "estimate")     # <session>.<kind>.mcap beside the recording


def session_stem(path: str | Path) -> str:
    """`x.mcap` and `x.mcap.part` -> `x`; any other name is its own stem (`x.bag` -> `x.bag`,
    so that `x.bag` and `x.mcap` never share a sidecar)."""
    name = Path(path).name
    for suffix in (RECORDING_SUFFIX + PART_SUFFIX, RECORDING_SUFFIX):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


def sidecar_path(path: str | Path, kind: str = "labels") -> Path:
    """The sidecar of a recording beside it: `x.mcap` -> `x.labels.mcap` (kind `labels`),
    `x.estimate.mcap` (kind `estimate`)."""
    p = Path(path)
    return p.with_name(f"{session_stem(p)}.{kind}{RECORDING_SUFFIX}")


def is_sidecar(path: str | Path) -> bool:
    """A labels or estimate sidecar, not a recording (globs of `*.mcap` match both)."""
    return Path(path).name.endswith(tuple(f".{k}{RECORDING_SUFFIX}" for k in SIDECAR_KINDS))


def part_path(path: str | Path) -> Path:
    """Where a recording is written until it is complete: `x.mcap` -> `x.mcap.part`."""
    p = Path(path)
    return p.with_name(p.name + PART_SUFFIX)


def recovered_path(path: str | Path) -> Path:
    """`tdcr recover`'s default output: `x.mcap[.part]` -> `x.recovered.mcap`."""
    p = Path(path)
    return p.with_name(f"{session_stem(p)}.recovered{RECORDING_SUFFIX}")
