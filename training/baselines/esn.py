"""`tdcr train --model esn`: the deep echo state network baseline (Tanaka et al. style).

Proprioceptive only: the input is each session's continuous stream of frame-synchronised tendon
states (`streams/` of the dataset, normalised with the training statistics). The two reservoirs
run causally over a session's whole stream from a reset state (so test frames' inputs drive the
state too: they are inputs, not labels); the readout is fitted on the training samples' states
(minus a warm-up at each session's start) and read at the other splits' frames. The
hyperparameters (units, spectral radius, leak, input scaling, ridge) are chosen by a seeded
random search on the validation split only (the dataset's `val`, or validation blocks carved out
of `train` when it has none), each trial averaged over several reservoir seeds; every trial is a
row of metrics.jsonl and the choice is in run.json.

Live, the predictor carries the reservoir state from call to call (one camera frame a call) and
restarts it on `.reset()` (a new session).
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from training import dataset_format as F
from training.export_stream import load_stream, sample_rows
from training.runs import RunFolder, now_iso

from .common import arg, coord_rmse_mm, finish_info, rmse_mm, run_info, test_splits
from .deep_esn import DeepESN, ReservoirConfig

log = logging.getLogger(__name__)

RIDGE_GRID = tuple(float(v) for v in 10.0 ** np.arange(-8, 4))    # tried for every reservoir draw


@dataclass(frozen=True)
class SearchSpace:
    trials: int
    seeds: int
    units: tuple[int, int]             # log-uniform integer range
    sr: tuple[float, float]            # uniform
    leak: tuple[float, float]          # log-uniform
    input_scaling: tuple[float, float]  # log-uniform


PROFILES = {
    "cpu": SearchSpace(trials=12, seeds=2, units=(50, 300), sr=(0.5, 1.2), leak=(0.05, 1.0),
                       input_scaling=(0.01, 2.0)),
    "paper": SearchSpace(trials=40, seeds=3, units=(100, 1000), sr=(0.5, 1.2), leak=(0.05, 1.0),
                         input_scaling=(0.01, 2.0)),
}


def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("esn (deep echo state network)")
    g.add_argument("--esn-trials", type=int, help="random-search trials (0: no search, the defaults; "
                   "default: 12 cpu, 40 paper)")
    g.add_argument("--esn-seeds", type=int, help="reservoir seeds averaged per trial (default: 2 cpu, 3 paper)")
    g.add_argument("--esn-units", help="units per reservoir: N, or LO:HI to search (default: 50:300 cpu, "
                   "100:1000 paper)")
    g.add_argument("--esn-warmup", type=int, default=30,
                   help="frames at each session's start whose states the readout never fits (default: 30)")
    g.add_argument("--esn-val-fraction", type=float, default=0.2,
                   help="without a dataset val split: share of training blocks the search validates on "
                   "(default: 0.2)")


# ---------------------------------------------------------------------------------------------
# data: streams and the samples' rows in them


@dataclass
class _Split:
    session: np.ndarray     # int [N]
    rows: np.ndarray        # int [N]: the sample's frame in its session's stream
    targets: np.ndarray     # float64 [N, K, 3], m
    block: np.ndarray       # int [N]
    index: np.ndarray       # int [N]: sample index in the split

    def take(self, sel: np.ndarray) -> "_Split":
        return _Split(self.session[sel], self.rows[sel], self.targets[sel], self.block[sel], self.index[sel])


def _norm(manifest: dict) -> tuple[np.ndarray, np.ndarray]:
    h = manifest.get("normalisation", {}).get("tendon_history") or {}
    if h.get("mean") is None:
        return np.zeros(4), np.ones(4)
    mean = np.asarray(h["mean"], np.float64).reshape(4)
    std = np.asarray(h["std"], np.float64).reshape(4)
    return mean, np.where(std > 1e-12, std, 1.0)


def _load(root: Path, manifest: dict) -> tuple[list[np.ndarray], dict[str, _Split]]:
    mean, std = _norm(manifest)
    streams, times = [], []
    for i in range(len(manifest["sources"])):
        st = load_stream(root, manifest, i)
        times.append(np.asarray(st["frame_time_ns"]))
        streams.append((np.asarray(st["frame_q"], np.float64) - mean) / std)
    splits = {}
    for name in manifest["splits"]:
        a = F.open_split(root, name, manifest, ("session", "frame_time_ns", "targets", "block"))
        sess = np.asarray(a["session"], np.int64)
        ft = np.asarray(a["frame_time_ns"], np.int64)
        rows = np.zeros(len(sess), np.int64)
        for i in np.unique(sess):
            sel = sess == i
            rows[sel] = sample_rows(times[i], ft[sel], str(F.array_path(root, name, "frame_time_ns")))
        splits[name] = _Split(sess, rows, np.asarray(a["targets"], np.float64), np.asarray(a["block"], np.int64),
                              np.arange(len(sess)))
    return streams, splits


def _validation(splits: dict[str, _Split], frac: float, seed: int) -> tuple[_Split, _Split, str]:
    """(fit, validation, where the validation came from)."""
    train = splits["train"]
    if "val" in splits and len(splits["val"].index):
        return train, splits["val"], "val split"
    keys = sorted({(int(s), int(b)) for s, b in zip(train.session, train.block)})
    if len(keys) < 2:
        raise F.DatasetError("esn: the training split has fewer than two blocks to carve a validation "
                             "set from; export with --val-fraction")
    rng = np.random.default_rng(seed)
    n_val = min(len(keys) - 1, max(1, int(round(frac * len(keys)))))
    val_keys = {keys[k] for k in rng.choice(len(keys), n_val, replace=False)}
    is_val = np.array([(int(s), int(b)) in val_keys for s, b in zip(train.session, train.block)])
    return train.take(~is_val), train.take(is_val), f"{n_val} of {len(keys)} training blocks"


def _features(esn: DeepESN, streams: list[np.ndarray]) -> list[np.ndarray]:
    return [esn.features(u) for u in streams]


def _gather(feats: list[np.ndarray], sp: _Split) -> np.ndarray:
    D = feats[0].shape[1]
    out = np.empty((len(sp.index), D))
    for i in np.unique(sp.session):
        sel = sp.session == i
        out[sel] = feats[i][sp.rows[sel]]
    return out


def _fit_rows(sp: _Split, warmup: int) -> _Split:
    return sp.take(sp.rows >= warmup)


# ---------------------------------------------------------------------------------------------
# search


def _draw(rng: np.random.Generator, space: SearchSpace, units: tuple[int, int]) -> ReservoirConfig:
    def logu(lo: float, hi: float) -> float:
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))

    n = int(round(logu(*units))) if units[0] != units[1] else int(units[0])
    return ReservoirConfig(units=n, sr=float(rng.uniform(*space.sr)), leak=logu(*space.leak),
                           input_scaling=logu(*space.input_scaling))


def _units(args: argparse.Namespace, space: SearchSpace) -> tuple[int, int]:
    text = arg(args, "esn_units")
    if not text:
        return space.units
    try:
        parts = [int(v) for v in str(text).split(":")]
    except ValueError:
        raise ValueError(f"--esn-units: expected N or LO:HI, got {text!r}") from None
    lo, hi = (parts[0], parts[0]) if len(parts) == 1 else (parts[0], parts[1])
    if len(parts) > 2 or lo < 1 or hi < lo:
        raise ValueError(f"--esn-units: expected N or LO:HI with 1 <= LO <= HI, got {text!r}")
    return lo, hi


def _evaluate(cfg: ReservoirConfig, seeds: list[int], streams, fit: _Split, val: _Split,
              ridges: tuple[float, ...]) -> np.ndarray:
    """Validation RMSE (mm) [seeds, ridges] of one reservoir configuration."""
    K3 = fit.targets.shape[1] * 3
    out = np.zeros((len(seeds), len(ridges)))
    for a, seed in enumerate(seeds):
        esn = DeepESN(cfg, 4, seed)
        feats = _features(esn, streams)
        Xf, Xv = _gather(feats, fit), _gather(feats, val)
        for b, lam in enumerate(ridges):
            esn.fit(Xf, fit.targets.reshape(-1, K3), lam)
            pred = esn.read(Xv).reshape(val.targets.shape)
            out[a, b] = rmse_mm(pred, val.targets) if np.all(np.isfinite(pred)) else np.inf
    return out


def search(args: argparse.Namespace, run: RunFolder | None, streams, fit: _Split, val: _Split,
           space: SearchSpace, seed: int) -> tuple[ReservoirConfig, float, list[dict]]:
    """Seeded random search; returns the best configuration, its mean validation RMSE and all rows."""
    from tdcr.progress import bar

    trials = int(arg(args, "esn_trials", space.trials))
    n_seeds = max(1, int(arg(args, "esn_seeds", space.seeds)))
    units = _units(args, space)
    rng = np.random.default_rng(seed)
    seeds = [int(seed) * 1000 + 17 * k + 1 for k in range(n_seeds)]
    candidates = [ReservoirConfig(units=int(round(np.sqrt(units[0] * units[1]))))]
    candidates += [_draw(rng, space, units) for _ in range(trials)]
    if trials == 0:
        candidates = candidates[:1]
    rows, best, best_score = [], candidates[0], np.inf
    for t, cfg in enumerate(bar(candidates, desc="esn search", unit="trial", enabled=arg(args, "progress", True))):
        t0 = time.perf_counter()
        score = _evaluate(cfg, seeds, streams, fit, val, RIDGE_GRID if trials else (cfg.ridge,))
        mean = score.mean(axis=0)
        k = int(np.argmin(mean))
        trial_cfg = replace(cfg, ridge=RIDGE_GRID[k] if trials else cfg.ridge)
        row = {"kind": "search", "trial": t, "config": trial_cfg.to_dict(), "seeds": seeds,
               "val_rmse_mm": float(mean[k]), "val_rmse_mm_seeds": [float(v) for v in score[:, k]],
               "val_rmse_mm_by_ridge": {f"{lam:g}": float(v) for lam, v in
                                        zip(RIDGE_GRID if trials else (cfg.ridge,), mean)},
               "seconds": round(time.perf_counter() - t0, 3)}
        rows.append(row)
        if run is not None:
            run.append_metrics(row)
        log.debug("esn: trial %d %s: validation RMSE %.3f mm", t, trial_cfg, mean[k])
        if mean[k] < best_score:
            best, best_score = trial_cfg, float(mean[k])
    return best, best_score, rows


# ---------------------------------------------------------------------------------------------
# training


def train_run(args: argparse.Namespace, run: RunFolder) -> dict:
    """Search on validation, fit the readout on the training frames, predict every test split."""
    t_start = time.perf_counter()
    started = now_iso()
    root = Path(args.dataset)
    manifest = F.read_manifest(root)
    profile = str(arg(args, "profile", "cpu"))
    if profile not in PROFILES:
        raise ValueError(f"--profile: {profile!r} is not one of {sorted(PROFILES)}")
    space = PROFILES[profile]
    seed = int(arg(args, "seed", 0))
    warmup = int(arg(args, "esn_warmup", 30))
    streams, splits = _load(root, manifest)
    if "train" not in splits:
        raise F.DatasetError(f"{root / F.MANIFEST}: the esn needs a 'train' split (have {list(splits)})")
    fit_all, val, val_from = _validation(splits, float(arg(args, "esn_val_fraction", 0.2)), seed)
    fit = _fit_rows(fit_all, warmup)
    if len(fit.index) == 0:
        raise F.DatasetError(f"{root}: no training sample after the {warmup}-frame warm-up (--esn-warmup)")
    prime = manifest.get("options", {}).get("spacing") == "frame"
    if arg(args, "resume", False):          # a search takes minutes: a resumed run starts it again
        run.truncate_metrics(lambda r: False)
    base = dict(model="esn", profile=profile, manifest=manifest, seed=seed, device="cpu", started=started)
    run_info(args, run, config={"search": {**space.__dict__, "trials": int(arg(args, "esn_trials", space.trials)),
                                           "seeds": int(arg(args, "esn_seeds", space.seeds)),
                                           "units": list(_units(args, space)), "ridge_grid": list(RIDGE_GRID)},
                                "warmup": warmup, "validation": val_from, "prime_with_history": prime,
                                "input": "streams/<session>/frame_q, normalised"}, **base)

    best, best_val, rows = search(args, run, streams, fit, val, space, seed)
    log.info("esn: chosen %s (validation RMSE %.3f mm)", best, best_val)

    esn = DeepESN(best, 4, seed)
    feats = _features(esn, streams)
    K3 = fit.targets.shape[1] * 3
    esn.fit(_gather(feats, fit), fit.targets.reshape(-1, K3))
    markers = list(manifest["markers"])
    out: dict = {"kind": "fit", "config": best.to_dict(), "seed": seed,
                 "train_rmse_mm": rmse_mm(esn.read(_gather(feats, fit)).reshape(fit.targets.shape), fit.targets),
                 "val_rmse_mm": rmse_mm(esn.read(_gather(feats, val)).reshape(val.targets.shape), val.targets)}
    for name in test_splits(args, manifest):
        sp = splits[name]
        pred = esn.read(_gather(feats, sp)).reshape(sp.targets.shape) if len(sp.index) else \
            np.zeros((0, len(markers), 3))
        run.save_predictions(name, sp.index, pred, markers)
        if len(sp.index):
            out[f"{name}_rmse_mm"] = rmse_mm(pred, sp.targets)
            out[f"{name}_coord_rmse_mm"] = coord_rmse_mm(pred, sp.targets)
    run.append_metrics(out)
    state = {"kind": "esn", "config": best.to_dict(), "seed": seed, "input_dim": 4, "weights": esn.weights()}
    run.save_checkpoint("best", state)
    run.save_checkpoint("last", state)
    train_s = time.perf_counter() - t_start
    finish_info(run, train_s, chosen=best.to_dict(), chosen_val_rmse_mm=best_val,
                params={"readout": esn.n_readout_params(), "reservoir_fixed": esn.n_reservoir_weights()})
    return out


# ---------------------------------------------------------------------------------------------
# prediction


class ESNPredictor:
    """The fitted deep ESN, stepping one frame per batch row.

    `predict(history [B, T, 4] m, image)`: the B rows are B consecutive frames of one session in
    time order; each advances the state by its last history row (the frame's tendon state). The
    first call after `reset()` first runs the rows before the last of its first window, when the
    dataset's history is frame-spaced (a short warm-up). Images are ignored.
    """

    def __init__(self, esn: DeepESN, mean: np.ndarray, std: np.ndarray, markers: list[int], prime: bool):
        self.esn, self.mean, self.std = esn, mean, std
        self.markers = list(markers)
        self.prime = prime
        self._fresh = True

    def reset(self) -> None:
        self.esn.reset()
        self._fresh = True

    def _step(self, q: np.ndarray) -> np.ndarray:
        return self.esn.step_features((np.asarray(q, np.float64) - self.mean) / self.std)

    def predict(self, history: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
        h = np.asarray(history, np.float64)
        if h.ndim == 2:
            h = h[None]
        if h.ndim != 3 or h.shape[-1] != 4:
            raise ValueError(f"history must be [B, T, 4], got {h.shape}")
        feats = []
        for b in range(h.shape[0]):
            if self._fresh and self.prime:
                for row in h[b, :-1]:
                    self._step(row)
            self._fresh = False
            feats.append(self._step(h[b, -1]))
        K = len(self.markers)
        return self.esn.read(np.stack(feats)).reshape(-1, K, 3).astype(np.float32)

    def predict_stream(self, q: np.ndarray) -> np.ndarray:
        """Points [F, K, 3] over a whole stream q [F, 4] m, from a reset state (offline use)."""
        self.reset()
        u = (np.asarray(q, np.float64) - self.mean) / self.std
        out = self.esn.read(self.esn.features(u)).reshape(len(u), len(self.markers), 3)
        self._fresh = False
        return out.astype(np.float32)


def load_predictor(run: RunFolder, device: str = "cpu") -> ESNPredictor:
    info = run.info()
    state = run.load_checkpoint("best")
    cfg = ReservoirConfig(**state["config"])
    esn = DeepESN(cfg, int(state["input_dim"]), int(state["seed"]), weights=state["weights"])
    mean, std = _norm(info)
    prime = bool(info.get("config", {}).get("prime_with_history", False))
    return ESNPredictor(esn, mean, std, list(info["markers"]), prime)


# ---------------------------------------------------------------------------------------------
# benchmark row


def bench_rows(dataset_root: str | Path, workdir: str | Path, **overrides) -> dict:
    """Train the cpu profile on a dataset and measure it: params, infer_hz_1core, train_s, test_rmse_mm."""
    import torch

    torch.set_num_threads(1)
    root, workdir = Path(dataset_root), Path(workdir)
    args = argparse.Namespace(dataset=str(root), profile="cpu", seed=0, progress=False,
                              esn_warmup=30, esn_val_fraction=0.2, **overrides)
    run = RunFolder.create(workdir / "esn", overwrite=True)
    train_run(args, run)
    info = run.info()
    pred = load_predictor(run)
    manifest = F.read_manifest(root)
    test = F.open_split(root, "test", manifest, ("tendon_history", "targets"))
    got = run.load_predictions("test")
    rmse = rmse_mm(got["points"], np.asarray(test["targets"])[got["index"]])
    hist = np.asarray(test["tendon_history"][:1], np.float32)
    pred.reset()
    pred.predict(hist, None)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < 1.0:
        pred.predict(hist, None)
        n += 1
    hz = n / (time.perf_counter() - t0)
    return {"model": "esn", "profile": "cpu", "params": int(info["params"]["readout"]),
            "reservoir_fixed_weights": int(info["params"]["reservoir_fixed"]),
            "infer_hz_1core": round(hz, 1), "train_s": info["train_s"], "test_rmse_mm": round(rmse, 3),
            "chosen": info["chosen"]}
