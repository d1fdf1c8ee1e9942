"""numpy vectors as the Python lists protobuf takes, the fast way."""

from __future__ import annotations

from typing import Any

import numpy as np

_F64, _I64 = np.dtype(np.float64), np.dtype(np.int64)


def floats(v: Any) -> list[float]:
    """A float vector as a list for protobuf; ndarray.tolist() gives the same floats ~3x faster
    (the driver's float64 arrays take the first test, the cheapest)."""
    if type(v) is np.ndarray and (v.dtype is _F64 or v.dtype.kind == "f"):
        return v.tolist()
    if isinstance(v, np.ndarray) and v.dtype.kind == "f":
        return v.tolist()
    return [float(x) for x in v]


def ints(v: Any) -> list[int]:
    if type(v) is np.ndarray and (v.dtype is _I64 or v.dtype.kind in "iu"):
        return v.tolist()
    if isinstance(v, np.ndarray) and v.dtype.kind in "iu":
        return v.tolist()
    return [int(x) for x in v]
