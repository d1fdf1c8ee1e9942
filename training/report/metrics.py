"""The paper's error measures on predicted marker points, and the shape errors against the truth.

Table I (per coordinate): RMSE = sqrt(mean over frames of (p - g)^2) and Max = max |p - g| for each
coordinate x_m, y_m, z_m of each predicted marker m; "Overall" RMSE is the root mean square over
all coordinates of all markers (the paper's 0.269 mm of TFE-Net is the RMS of its nine per-
coordinate RMSEs) and "Overall" Max the largest coordinate error. Table II: the overall RMSE of
the frames of each load condition. All inputs in metres; results in millimetres.
"""

from __future__ import annotations

import numpy as np

from .. import bezier

MM = 1000.0


def coordinate_names(markers: list[int]) -> list[str]:
    return [f"{c}{m}" for m in markers for c in "xyz"]


def point_errors(pred: np.ndarray, ref: np.ndarray, markers: list[int]) -> dict:
    """Table I's numbers of predictions [N, K, 3] against references [N, K, 3] (rows with NaN skipped)."""
    pred = np.asarray(pred, np.float64)
    ref = np.asarray(ref, np.float64)
    ok = np.isfinite(ref).all((1, 2)) & np.isfinite(pred).all((1, 2))
    d = (pred - ref)[ok]
    n = int(ok.sum())
    if n == 0:
        return {"n": 0, "per_coord": {}, "overall": {"rmse_mm": None, "max_mm": None, "mean_euclid_mm": None},
                "per_marker": {}}
    flat = d.reshape(n, -1)
    rmse = np.sqrt(np.mean(flat ** 2, axis=0)) * MM
    mx = np.max(np.abs(flat), axis=0) * MM
    eu = np.linalg.norm(d, axis=-1) * MM                   # [n, K]
    names = coordinate_names(markers)
    return {
        "n": n,
        "per_coord": {k: {"rmse_mm": float(r), "max_mm": float(m)} for k, r, m in zip(names, rmse, mx)},
        "overall": {"rmse_mm": float(np.sqrt(np.mean(flat ** 2)) * MM), "max_mm": float(mx.max()),
                    "mean_euclid_mm": float(eu.mean()), "max_euclid_mm": float(eu.max())},
        "per_marker": {str(m): {"mean_euclid_mm": float(eu[:, k].mean()), "max_euclid_mm": float(eu[:, k].max()),
                                "rmse_mm": float(np.sqrt(np.mean(d[:, k] ** 2)) * MM)}
                       for k, m in enumerate(markers)},
    }


def by_load(pred: np.ndarray, ref: np.ndarray, load: np.ndarray, load_names: list[str],
            markers: list[int]) -> dict:
    """Overall RMSE and Max per load condition (Table II)."""
    out = {}
    for li, name in enumerate(load_names):
        sel = np.asarray(load) == li
        if sel.any():
            e = point_errors(pred[sel], ref[sel], markers)
            out[name] = {"n": e["n"], **e["overall"]}
    return out


def euclid_errors(pred: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per frame, the mean Euclidean error over markers [N], m (NaN where the reference is)."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(ref, np.float64), axis=-1).mean(-1)


def shape_errors(points: np.ndarray, marker_s: list[float], length: float, truth_s: np.ndarray,
                 truth_backbone: np.ndarray, iterations: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(controls [N, 5, 3], backbone errors [N, M] m) of the Bezier shapes through `points`.

    Frames whose truth is NaN are dropped from the errors (rows of NaN).
    """
    t = bezier.parameters(np.asarray(marker_s, np.float64), length)
    control = bezier.fit(np.asarray(points, np.float64), t, iterations=iterations)
    ok = np.isfinite(truth_backbone).all((1, 2)) & np.isfinite(truth_s).all(1)
    err = np.full(truth_backbone.shape[:2], np.nan)
    if ok.any():
        err[ok] = bezier.backbone_errors(control[ok], truth_s[ok], truth_backbone[ok], length)
    return control, err


def backbone_summary(err: np.ndarray, truth_s: np.ndarray, load: np.ndarray | None = None,
                     load_names: list[str] | None = None) -> dict:
    """Mean, max and tip error (mm), and the profile along the backbone (mean and p95 per point)."""
    ok = np.isfinite(err).all(1)
    e = err[ok]
    if not len(e):
        return {"n": 0}
    summ = bezier.error_summary(e)
    prof = bezier.error_profile(e, 95.0)
    s = np.nanmean(np.asarray(truth_s, np.float64)[ok], axis=0)
    out = {"n": int(len(e)), "mean_mm": summ["mean"] * MM, "max_mm": summ["max"] * MM,
           "tip_mean_mm": summ["tip_mean"] * MM, "tip_max_mm": summ["tip_max"] * MM,
           "profile": {"s_m": s.tolist(), "mean_mm": (prof["mean"] * MM).tolist(),
                       "p95_mm": (prof["p95"] * MM).tolist()}}
    if load is not None and load_names is not None:
        out["by_load"] = {}
        for li, name in enumerate(load_names):
            sel = (np.asarray(load) == li) & ok
            if sel.any():
                out["by_load"][name] = {"n": int(sel.sum()), "mean_mm": float(err[sel].mean() * MM),
                                        "tip_mean_mm": float(err[sel, -1].mean() * MM)}
    return out
