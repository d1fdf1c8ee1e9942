"""Stand-ins for the estimation tests: a predictor that needs no training, and a Bezier fit.

`register()` adds the model kinds `standin-linear` and `standin-slow` to training.runs.PREDICTORS
(tests only). The linear stand-in maps the tendon history and the image's mean brightness to
points, so a different history or a different crop changes its output; `delay_s` in its config
makes it slow. `install_bezier()` provides `training.bezier` from this file when the real module
is not in this build (the real one is used when it is).
"""

from __future__ import annotations

import sys
import time
import types
from pathlib import Path

import numpy as np

from training import runs
from training.dataset_format import MANIFEST, read_manifest, sha256_file


class LinearStandIn:
    def __init__(self, markers: list[int], T: int, seed: int = 0, delay_s: float = 0.0) -> None:
        rng = np.random.default_rng(seed)
        self.markers = list(markers)
        K = len(markers)
        self.W = rng.normal(0.0, 0.5, (K * 3, T * 4))
        self.c = rng.normal(0.0, 0.01, K * 3)
        self.base = np.stack([np.zeros(K), np.zeros(K), 0.02 * np.arange(1, K + 1)], -1).ravel()
        self.delay_s = delay_s
        self.calls = 0
        self.resets = 0

    def predict(self, history: np.ndarray, image: np.ndarray) -> np.ndarray:
        assert history.dtype == np.float32 and image.dtype == np.uint8
        self.calls += 1
        if self.delay_s:
            time.sleep(self.delay_s)
        B = history.shape[0]
        h = history.reshape(B, -1).astype(np.float64)
        bright = image.reshape(B, -1).astype(np.float64).mean(axis=1) / 255.0
        out = self.base[None] + h @ self.W.T + bright[:, None] * self.c[None]
        return out.reshape(B, len(self.markers), 3).astype(np.float32)

    def reset(self) -> None:
        self.resets += 1


def load_standin(run: runs.RunFolder, device: str = "cpu") -> LinearStandIn:
    info = run.info()
    cfg = info.get("config", {})
    return LinearStandIn(info["markers"], int(info["history_T"]), int(cfg.get("seed", 0)),
                         float(cfg.get("delay_s", 0.0)))


def register(monkeypatch=None) -> None:
    spec = f"{__name__}:load_standin"
    for kind in ("standin-linear", "standin-slow"):
        if monkeypatch is not None:
            monkeypatch.setitem(runs.PREDICTORS, kind, spec)
        else:
            runs.PREDICTORS[kind] = spec


def make_run(path: Path, dataset: Path, *, delay_s: float = 0.0, calibration_ids: list[str] | None = None,
             rig_ids: list[str] | None = None, seed: int = 0) -> Path:
    """A run folder of the stand-in on `dataset` (what `tdcr train` would have written)."""
    manifest = read_manifest(dataset)
    run = runs.RunFolder.create(path, overwrite=True)
    run.write_info({
        "model": "standin-slow" if delay_s else "standin-linear", "profile": "test",
        "config": {"seed": seed, "delay_s": delay_s},
        "dataset": {"path": str(dataset), "manifest_sha256": sha256_file(Path(dataset) / MANIFEST)},
        "markers": list(manifest["markers"]), "history_T": int(manifest["dims"]["T"]),
        "image_hw": [int(manifest["dims"]["H"]), int(manifest["dims"]["W"])], "seed": seed,
        "device": "cpu", "software_version": "test", "started": runs.now_iso(), "ended": runs.now_iso(),
        "train_s": 0.0, "normalisation": manifest.get("normalisation", {}),
        "calibration_ids": manifest["calibration_ids"] if calibration_ids is None else calibration_ids,
        "rig_ids": manifest["rig_ids"] if rig_ids is None else rig_ids,
    })
    return run.path


# -- a least-squares Bezier for builds without training.bezier (tests only) -----------------------

def _bernstein(s: np.ndarray) -> np.ndarray:
    from math import comb
    s = np.asarray(s, float)[:, None]
    i = np.arange(5)[None]
    return np.array([comb(4, k) for k in range(5)])[None] * s ** i * (1 - s) ** (4 - i)


def _fit_bezier(points: np.ndarray, s: np.ndarray, base: np.ndarray) -> np.ndarray:
    B = _bernstein(s)                                   # [K, 5]
    rhs = np.asarray(points, float) - B[:, :1][None] * np.asarray(base, float)[None, None]
    sol = np.stack([np.linalg.lstsq(B[:, 1:], r, rcond=None)[0] for r in rhs])   # [B, 4, 3]
    first = np.broadcast_to(np.asarray(base, float), (len(sol), 1, 3))
    return np.concatenate([first, sol], axis=1)


def _sample_bezier(ctrl: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.einsum("mi,bij->bmj", _bernstein(s), np.asarray(ctrl, float))


def _real_bezier() -> bool:
    try:
        import training.bezier as real
    except ImportError:
        return False
    return ((hasattr(real, "fit_bezier") and hasattr(real, "sample_bezier"))
            or (hasattr(real, "fit") and hasattr(real, "evaluate")))


def _fallback_module() -> types.ModuleType:
    mod = types.ModuleType("training.bezier")
    mod.fit_bezier = _fit_bezier
    mod.sample_bezier = _sample_bezier
    return mod


def install_bezier(monkeypatch=None) -> None:
    """training.bezier from this file when the build has none (monkeypatch: undone after the test)."""
    if _real_bezier():
        return
    import training
    mod = _fallback_module()
    if monkeypatch is None:
        sys.modules["training.bezier"] = mod
        training.bezier = mod
        return
    monkeypatch.setitem(sys.modules, "training.bezier", mod)
    monkeypatch.setattr(training, "bezier", mod, raising=False)
