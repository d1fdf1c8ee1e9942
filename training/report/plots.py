"""The report's PNG plots, drawn with OpenCV (already a dependency; no plotting library needed).

Line charts with axes, ticks and a legend; shapes as two orthographic side views (x-z and y-z of
robot_base, mm); attention maps blended over the input image. Each function returns the PNG bytes
(the caller writes them atomically).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]          # RGB
FONT = cv2.FONT_HERSHEY_SIMPLEX


def colour(i: int) -> tuple[int, int, int]:
    return COLOURS[i % len(COLOURS)]


def _png(img_rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not hi > lo:
        hi = lo + 1.0
    step = 10 ** math.floor(math.log10((hi - lo) / n))
    for m in (1, 2, 5, 10):
        if (hi - lo) / (step * m) <= n:
            step *= m
            break
    start = math.ceil(lo / step) * step
    return [start + i * step for i in range(int((hi - start) / step + 1e-9) + 1)]


def _label(v: float, step: float) -> str:
    decimals = max(0, -math.floor(math.log10(step) + 1e-9)) if step > 0 else 0
    return f"{v:.{decimals}f}"


def _dashed(img: np.ndarray, pts: np.ndarray, rgb, thickness: int, on: float = 7.0, off: float = 5.0) -> None:
    """A dashed polyline: dashes of `on` px every `on + off` px of its length."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0:
        return
    for a in np.arange(0.0, cum[-1], on + off):
        b = min(a + on, cum[-1])
        xs = np.interp([a, b], cum, pts[:, 0])
        ys = np.interp([a, b], cum, pts[:, 1])
        cv2.line(img, (int(round(xs[0])), int(round(ys[0]))), (int(round(xs[1])), int(round(ys[1]))), rgb,
                 thickness, cv2.LINE_AA)


class Axes:
    """A data rectangle inside an image region, with axes drawn."""

    def __init__(self, img: np.ndarray, box: tuple[int, int, int, int], xlim, ylim, xlabel="", ylabel="",
                 title="", equal: bool = False) -> None:
        self.img = img
        x0, y0, w, h = box
        self.px = (x0 + 55, y0 + 40, w - 70, h - 80)         # plot area inside the box
        (xa, xb), (ya, yb) = xlim, ylim
        if not xb > xa:
            xb = xa + 1.0
        if not yb > ya:
            yb = ya + 1.0
        if equal:                                          # same mm per pixel on both axes
            sx, sy = (xb - xa) / self.px[2], (yb - ya) / self.px[3]
            s = max(sx, sy)
            cx, cy = (xa + xb) / 2, (ya + yb) / 2
            xa, xb = cx - s * self.px[2] / 2, cx + s * self.px[2] / 2
            ya, yb = cy - s * self.px[3] / 2, cy + s * self.px[3] / 2
        self.xlim, self.ylim = (xa, xb), (ya, yb)
        px0, py0, pw, ph = self.px
        cv2.rectangle(img, (px0, py0), (px0 + pw, py0 + ph), (0, 0, 0), 1)
        xt, yt = _ticks(xa, xb), _ticks(ya, yb)
        xs = xt[1] - xt[0] if len(xt) > 1 else 1.0
        ys = yt[1] - yt[0] if len(yt) > 1 else 1.0
        for t in xt:
            u = int(self.u(t))
            cv2.line(img, (u, py0 + ph), (u, py0 + ph + 4), (0, 0, 0), 1)
            cv2.line(img, (u, py0), (u, py0 + ph), (230, 230, 230), 1)
            cv2.putText(img, _label(t, xs), (u - 10, py0 + ph + 17), FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        for t in yt:
            v = int(self.v(t))
            cv2.line(img, (px0 - 4, v), (px0, v), (0, 0, 0), 1)
            cv2.line(img, (px0, v), (px0 + pw, v), (230, 230, 230), 1)
            cv2.putText(img, _label(t, ys), (px0 - 42, v + 4), FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.rectangle(img, (px0, py0), (px0 + pw, py0 + ph), (0, 0, 0), 1)
        cv2.putText(img, xlabel, (px0 + pw // 2 - 4 * len(xlabel), py0 + ph + 35), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, ylabel, (x0 + 2, py0 - 8), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, title, (x0 + 8, y0 + 15), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        self.n_legend = 0

    def u(self, x):
        return self.px[0] + (np.asarray(x, float) - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * self.px[2]

    def v(self, y):
        return self.px[1] + self.px[3] - (np.asarray(y, float) - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * self.px[3]

    def line(self, x, y, rgb, dashed: bool = False, thickness: int = 2, label: str | None = None) -> None:
        """A polyline; a non-finite value breaks it (gaps in time)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        ok = np.isfinite(x) & np.isfinite(y)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
        for start, stop in zip(edges[::2], edges[1::2]):
            pts = np.stack([self.u(x[start:stop]), self.v(y[start:stop])], -1).round().astype(np.int32)
            if len(pts) == 1:
                cv2.circle(self.img, tuple(map(int, pts[0])), 2, rgb, -1, cv2.LINE_AA)
            elif dashed:
                _dashed(self.img, pts.astype(float), rgb, thickness)
            else:
                cv2.polylines(self.img, [pts], False, rgb, thickness, cv2.LINE_AA)
        if label:
            self.legend(label, rgb, dashed)

    def points(self, x, y, rgb, label: str | None = None, radius: int = 4) -> None:
        for a, b in zip(np.asarray(x, float), np.asarray(y, float)):
            if np.isfinite(a) and np.isfinite(b):
                cv2.circle(self.img, (int(round(float(self.u(a)))), int(round(float(self.v(b))))), radius, rgb, 1,
                           cv2.LINE_AA)
        if label:
            self.legend(label, rgb, False, marker=True)

    def legend(self, label: str, rgb, dashed: bool, marker: bool = False) -> None:
        px0, py0, pw, _ = self.px
        y = py0 + 14 + 15 * self.n_legend
        x = px0 + 8
        if marker:
            cv2.circle(self.img, (x + 10, y - 4), 4, rgb, 1, cv2.LINE_AA)
        elif dashed:
            for k in range(0, 20, 8):
                cv2.line(self.img, (x + k, y - 4), (x + k + 4, y - 4), rgb, 2)
        else:
            cv2.line(self.img, (x, y - 4), (x + 20, y - 4), rgb, 2)
        cv2.putText(self.img, label, (x + 26, y), FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        self.n_legend += 1


def _limits(arrays, pad: float = 0.05) -> tuple[float, float]:
    vals = np.concatenate([np.asarray(a, float).ravel() for a in arrays]) if arrays else np.zeros(1)
    vals = vals[np.isfinite(vals)]
    if not vals.size:
        return 0.0, 1.0
    lo, hi = float(vals.min()), float(vals.max())
    span = hi - lo if hi > lo else max(abs(hi), 1.0)
    return lo - pad * span, hi + pad * span


def line_chart(series: list[dict], xlabel: str, ylabel: str, title: str, size=(900, 520),
               ylim: tuple[float, float] | None = None) -> bytes:
    """series: dicts with x, y, label, colour index, dashed."""
    img = np.full((size[1], size[0], 3), 255, np.uint8)
    xl = _limits([s["x"] for s in series], 0.0)
    yl = ylim or (0.0, _limits([s["y"] for s in series])[1])
    ax = Axes(img, (0, 0, size[0], size[1]), xl, yl, xlabel, ylabel, title)
    for s in series:
        ax.line(s["x"], s["y"], colour(s.get("colour", 0)), s.get("dashed", False), label=s.get("label"))
    return _png(img)


def shapes(frames: list[dict], title: str, panel=(330, 330)) -> bytes:
    """Per frame two views (x-z over y-z): the true backbone, each model's Bezier, the points.

    frame: {"title", "truth": [M, 3] mm or None, "curves": [(label, [P, 3] mm, colour)],
    "points": [(label, [K, 3] mm, colour)]}.
    """
    n = max(len(frames), 1)
    W, H = panel
    img = np.full((2 * H + 30, n * W, 3), 255, np.uint8)
    cv2.putText(img, title, (10, 20), FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for i, fr in enumerate(frames):
        arrays = [c[1] for c in fr["curves"]] + [p[1] for p in fr["points"]]
        if fr.get("truth") is not None:
            arrays.append(fr["truth"])
        allp = np.concatenate([np.asarray(a, float).reshape(-1, 3) for a in arrays] + [np.zeros((1, 3))])
        for row, (ci, name) in enumerate(((0, "x"), (1, "y"))):
            ax = Axes(img, (i * W, 30 + row * H, W, H), _limits([allp[:, ci]]), _limits([allp[:, 2]]),
                      f"{name} (mm)", "z (mm)", fr["title"] if row == 0 else "", equal=True)
            if fr.get("truth") is not None:
                ax.line(fr["truth"][:, ci], fr["truth"][:, 2], (0, 0, 0), thickness=3,
                        label="truth" if row == 0 else None)
            for label, pts, c in fr["curves"]:
                ax.line(pts[:, ci], pts[:, 2], colour(c), dashed=True, label=label if row == 0 else None)
            for label, pts, c in fr["points"]:
                ax.points(pts[:, ci], pts[:, 2], colour(c), label=label if row == 0 else None)
    return _png(img)


def attention(images: list[np.ndarray], maps: list[np.ndarray], titles: list[str], header: str,
              side: int = 224) -> bytes:
    """Per sample a column: the input image over its attention map (upsampled, jet) blended on it."""
    tiles = []
    for img, m, t in zip(images, maps, titles):
        scale = side / max(img.shape[:2])
        img = cv2.resize(img, (round(img.shape[1] * scale), round(img.shape[0] * scale)),
                         interpolation=cv2.INTER_NEAREST if scale >= 1 else cv2.INTER_AREA)
        h, w = img.shape[:2]
        m = np.asarray(m, np.float32)
        lo, hi = float(m.min()), float(m.max())
        norm = (m - lo) / (hi - lo) if hi > lo else np.zeros_like(m)
        heat = cv2.applyColorMap((cv2.resize(norm, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255)
                                 .astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
        blend = (0.5 * img.astype(np.float32) + 0.5 * heat.astype(np.float32)).astype(np.uint8)
        pad = np.full((36, w, 3), 255, np.uint8)
        cv2.putText(pad, t, (4, 14), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(pad, f"M in [{lo:.2f}, {hi:.2f}]", (4, 30), FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        col = np.concatenate([pad, img, np.full((4, w, 3), 255, np.uint8), blend], axis=0)
        tiles.append(np.pad(col, ((0, 0), (0, 6), (0, 0)), constant_values=255))
    if not tiles:
        tiles = [np.full((50, 200, 3), 255, np.uint8)]
    height = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, height - t.shape[0]), (0, 0), (0, 0)), constant_values=255) for t in tiles]
    row = np.concatenate(tiles, axis=1)
    head = np.full((28, row.shape[1], 3), 255, np.uint8)
    cv2.putText(head, header, (4, 19), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return _png(np.concatenate([head, row], axis=0))
