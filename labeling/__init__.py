"""Marker labelling: five markers per frame to 3D backbone points in robot_base, with QC flags.

Entry points: `labeling.pipeline.label_sessions(paths, jobs)` (what `tdcr label` and the demo
call) and `labeling.pipeline.label_session(path)`. See docs/labeling.md.
"""

from labeling._version import __version__  # noqa: F401
