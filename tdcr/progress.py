"""Progress bars that belong on a terminal and nowhere else.

In a log file or CI a redrawn bar becomes hundreds of lines; there the bar is off and the caller's
summary line is what remains. `TDCR_PROGRESS=1` forces bars on, `=0` off.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from tqdm import tqdm


def interactive() -> bool:
    """Whether progress should be drawn: standard error is a terminal (or forced by TDCR_PROGRESS)."""
    forced = os.environ.get("TDCR_PROGRESS", "").strip()
    if forced in ("0", "1"):
        return forced == "1"
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):   # replaced or closed stderr
        return False


def bar(iterable: Any = None, *, enabled: bool = True, **kwargs: Any) -> tqdm:
    """`tqdm(...)` drawn only when `enabled` and `interactive()`; otherwise a silent counter."""
    return tqdm(iterable, disable=not (enabled and interactive()), **kwargs)
