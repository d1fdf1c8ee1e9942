"""TDCR shape-sensing toolkit: shared core (CLI, clocks, message contracts)."""

__version__ = "0.1.0"
