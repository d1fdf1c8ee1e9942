"""The labeller's exception: every message names the file, topic or field at fault."""

from __future__ import annotations


class LabelError(Exception):
    """A recording (or its calibration) that cannot be labelled."""
