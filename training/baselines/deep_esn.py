"""A deep echo state network (Gallicchio and Micheli's formulation) on reservoirpy nodes.

Two leaky-integrator reservoirs in series: the first driven by the input u, the second by the
first's states; a ridge readout from the concatenation [u, x1, x2]. Inputs reach every unit
(input_connectivity 1.0) through uniform weights scaled by `input_scaling`, and biases are
uniform in [-1, 1]: reservoirpy's defaults (10 % input connectivity, zero bias) leave most units
of a four-input reservoir undriven and symmetric. The second layer's input weights are uniform
in [-inter_scaling, inter_scaling]. State is carried step to step within a stream and reset
between streams.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from reservoirpy.mat_gen import normal, uniform
from reservoirpy.nodes import Reservoir, Ridge


@dataclass(frozen=True)
class ReservoirConfig:
    units: int = 200               # units per reservoir
    sr: float = 0.9                # spectral radius of each recurrent matrix
    leak: float = 0.3              # leak rate of the leaky integrators
    input_scaling: float = 0.5     # first layer's input weights in [-s, s]
    inter_scaling: float = 1.0     # second layer's input weights (from x1) in [-s, s]
    rc_connectivity: float = 0.1   # density of the recurrent matrices
    ridge: float = 1e-4            # readout's L2 penalty

    def to_dict(self) -> dict:
        return asdict(self)


class DeepESN:
    """Two reservoirs in series and a ridge readout from [u, x1, x2]."""

    def __init__(self, cfg: ReservoirConfig, input_dim: int, seed: int,
                 weights: dict | None = None) -> None:
        self.cfg = cfg
        self.input_dim = int(input_dim)
        if weights is None:
            common = dict(units=cfg.units, lr=cfg.leak, sr=cfg.sr, input_connectivity=1.0,
                          rc_connectivity=cfg.rc_connectivity, Win=uniform, W=normal, bias=uniform)
            self.r1 = Reservoir(input_scaling=cfg.input_scaling, input_dim=self.input_dim, seed=seed, **common)
            self.r2 = Reservoir(input_scaling=cfg.inter_scaling, input_dim=cfg.units, seed=seed + 7919, **common)
        else:
            self.r1 = Reservoir(W=weights["r1"]["W"], Win=weights["r1"]["Win"], bias=weights["r1"]["bias"],
                                lr=cfg.leak)
            self.r2 = Reservoir(W=weights["r2"]["W"], Win=weights["r2"]["Win"], bias=weights["r2"]["bias"],
                                lr=cfg.leak)
        self.r1.initialize(np.zeros((1, self.input_dim)))
        self.r2.initialize(np.zeros((1, cfg.units)))
        self.readout: Ridge | None = None
        if weights is not None and weights.get("Wout") is not None:
            self.readout = Ridge(ridge=cfg.ridge, Wout=np.asarray(weights["Wout"]),
                                 bias=np.asarray(weights["bias"]))
            self.readout.initialize(np.zeros((1, self.feature_dim)))

    @property
    def feature_dim(self) -> int:
        return self.input_dim + 2 * self.cfg.units

    def reset(self) -> None:
        self.r1.reset()
        self.r2.reset()

    def features(self, u: np.ndarray) -> np.ndarray:
        """[u, x1, x2] [F, D] over one whole stream u [F, input_dim], from a reset state."""
        u = np.asarray(u, np.float64)
        self.reset()
        x1 = self.r1.run(u)
        x2 = self.r2.run(x1)
        return np.concatenate([u, x1, x2], axis=1)

    def step_features(self, u: np.ndarray) -> np.ndarray:
        """[u, x1, x2] [D] after one more step of the running stream."""
        u = np.asarray(u, np.float64).reshape(self.input_dim)
        x1 = self.r1.step(u)
        x2 = self.r2.step(x1)
        return np.concatenate([u, x1, x2])

    def fit(self, X: np.ndarray, Y: np.ndarray, ridge: float | None = None) -> None:
        self.readout = fit_ridge(X, Y, self.cfg.ridge if ridge is None else ridge)

    def read(self, X: np.ndarray) -> np.ndarray:
        if self.readout is None:
            raise RuntimeError("the readout is not fitted")
        return np.asarray(self.readout.run(np.asarray(X, np.float64).reshape(-1, self.feature_dim)))

    def weights(self) -> dict:
        ro = self.readout
        return {"r1": {"W": self.r1.W, "Win": np.asarray(self.r1.Win), "bias": np.asarray(self.r1.bias)},
                "r2": {"W": self.r2.W, "Win": np.asarray(self.r2.Win), "bias": np.asarray(self.r2.bias)},
                "Wout": None if ro is None else np.asarray(ro.Wout),
                "bias": None if ro is None else np.asarray(ro.bias)}

    def n_readout_params(self) -> int:
        return int(self.feature_dim + 1) * (0 if self.readout is None else int(np.asarray(self.readout.Wout).shape[1]))

    def n_reservoir_weights(self) -> int:
        """Fixed random weights (non-zero recurrent, input and bias entries of both reservoirs)."""
        n = 0
        for r in (self.r1, self.r2):
            W = r.W
            n += int(W.nnz) if hasattr(W, "nnz") else int(np.count_nonzero(W))
            n += int(np.asarray(r.Win).size) + int(np.asarray(r.bias).size)
        return n


def fit_ridge(X: np.ndarray, Y: np.ndarray, ridge: float) -> Ridge:
    """reservoirpy's ridge readout (with bias) fitted on the rows of X -> Y."""
    node = Ridge(ridge=float(ridge), solver="cholesky")
    node.fit(np.asarray(X, np.float64), np.asarray(Y, np.float64))
    return node
