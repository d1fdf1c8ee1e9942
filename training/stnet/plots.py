"""PNG figures of a run folder drawn with OpenCV: the loss curves and SFE reconstructions."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from tdcr.atomic import write_bytes_atomic


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    return write_bytes_atomic(path, buf.tobytes())


def image_grid(rows: list[np.ndarray], scale: int = 2) -> np.ndarray:
    """rows of uint8 [N, 3, H, W] -> one RGB image, each row one strip."""
    strips = [np.concatenate(list(r.transpose(0, 2, 3, 1)), axis=1) for r in rows]
    grid = np.concatenate(strips, axis=0)
    return cv2.resize(grid, (grid.shape[1] * scale, grid.shape[0] * scale), interpolation=cv2.INTER_NEAREST)


_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)]


def loss_curves(series: dict[str, list[tuple[int, float]]], title: str, size=(640, 400)) -> np.ndarray:
    """Log-scale loss against epoch, one line per series."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 30, 40
    pts = [(e, v) for s in series.values() for e, v in s if v > 0 and np.isfinite(v)]
    cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if not pts:
        return img
    e_lo, e_hi = min(p[0] for p in pts), max(p[0] for p in pts)
    v_lo, v_hi = np.log10(min(p[1] for p in pts)), np.log10(max(p[1] for p in pts))
    v_hi = v_hi if v_hi > v_lo else v_lo + 1.0
    e_hi = e_hi if e_hi > e_lo else e_lo + 1

    def xy(e, v):
        x = left + (e - e_lo) / (e_hi - e_lo) * (w - left - right)
        y = top + (v_hi - np.log10(v)) / (v_hi - v_lo) * (h - top - bottom)
        return int(round(x)), int(round(y))

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for frac in (0.0, 0.5, 1.0):
        v = v_lo + frac * (v_hi - v_lo)
        _, y = xy(e_lo, 10 ** v)
        cv2.putText(img, f"{10 ** v:.3g}", (5, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"epoch {e_lo + 1}", (left, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{e_hi + 1}", (w - right - 30, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (name, s) in enumerate(series.items()):
        c = _COLOURS[i % len(_COLOURS)]
        line = [xy(e, v) for e, v in s if v > 0 and np.isfinite(v)]
        if len(line) > 1:
            cv2.polylines(img, [np.array(line, np.int32)], False, c, 2, cv2.LINE_AA)
        cv2.putText(img, name, (w - right - 150, top + 18 * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, c, 1, cv2.LINE_AA)
    return img
