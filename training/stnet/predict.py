"""A trained ST-Net run as a `training.runs.Predictor`: dataset units in, metres out."""

from __future__ import annotations

import numpy as np
import torch

from training.runs import RunError, RunFolder

from .config import ModelConfig
from .fusion import tile
from .model import STNet, prepare_images


@torch.no_grad()
def predict_normalised(model: STNet, history: torch.Tensor, images: torch.Tensor | None = None,
                       features: torch.Tensor | None = None, device: torch.device | str = "cpu",
                       batch: int = 256) -> torch.Tensor:
    """Normalised predictions [N, K, 3] in inference mode, in batches (CPU tensor back)."""
    was = model.training
    model.eval()
    out = []
    for i in range(0, len(history), batch):
        kw = {}
        if model.sfe is not None:
            if features is not None:
                kw["features"] = features[i:i + batch].to(device)
            else:
                kw["image"] = images[i:i + batch].to(device)
        out.append(model(history=history[i:i + batch].to(device), **kw).float().cpu())
    model.train(was)
    return torch.cat(out) if out else torch.zeros((0, model.cfg.n_points, 3))


def build_model(info: dict) -> STNet:
    try:
        cfg = ModelConfig.from_dict(info["config"]["model"])
    except (KeyError, TypeError) as exc:
        raise RunError(f"run.json: no usable config.model ({exc})") from None
    return STNet(cfg)


class STNetPredictor:
    def __init__(self, model: STNet, info: dict, device: str) -> None:
        self.model = model.eval()
        self.device = torch.device(device)
        self.markers = [int(m) for m in info["markers"]]
        norm = info["normalisation"]
        self._hm = torch.tensor(norm["tendon_history"]["mean"], dtype=torch.float32)
        self._hs = torch.tensor(norm["tendon_history"]["std"], dtype=torch.float32)
        self._tm = np.asarray(norm["targets"]["mean"], np.float32).reshape(-1, 3)
        self._ts = np.asarray(norm["targets"]["std"], np.float32).reshape(-1, 3)
        self.history_T = int(info["history_T"])

    def _history(self, history: np.ndarray) -> torch.Tensor:
        h = torch.from_numpy(np.array(history, np.float32))      # a copy: inputs may be read-only maps
        if h.ndim != 3 or h.shape[1:] != (self.history_T, 4):
            raise ValueError(f"history must be [B, {self.history_T}, 4], got {list(h.shape)}")
        return (h - self._hm) / self._hs

    def predict(self, history: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
        h = self._history(history)
        img = None
        if self.model.sfe is not None:
            if image is None:
                raise ValueError(f"model {self.model.cfg.kind!r} needs images")
            img = torch.from_numpy(prepare_images(image, self.model.cfg.image_size))
        with torch.inference_mode():
            out = predict_normalised(self.model, h, images=img, device=self.device).numpy()
        return out * self._ts + self._tm

    def attention(self, history: np.ndarray, image: np.ndarray) -> np.ndarray:
        """The FF module's spatial attention M [B, H, W] in [0, 1] over the SFE's feature map,
        for the same inputs as `predict` (what `tdcr evaluate` blends over the input image)."""
        fusion = self.model.fusion
        if fusion is None or fusion.attention is None:
            raise ValueError(f"model {self.model.cfg.kind!r} has no spatial attention")
        h = self._history(history).to(self.device)
        img = torch.from_numpy(prepare_images(image, self.model.cfg.image_size)).to(self.device)
        if len(img) != len(h):
            raise ValueError(f"{len(h)} histories but {len(img)} images")
        with torch.inference_mode():
            spatial = self.model.encode(img)
            temporal = self.model.tfe(h)
            m = fusion.attention(torch.cat([spatial, tile(temporal.to(spatial.dtype), spatial.shape[2],
                                                           spatial.shape[3])], dim=1))
        return m[:, 0].float().cpu().numpy()

    def reset(self) -> None:
        """Stateless between frames: the history window carries the past."""


def load_predictor(run: RunFolder, device: str = "cpu") -> STNetPredictor:
    info = run.info()
    model = build_model(info)
    state = run.load_checkpoint("best", map_location=device)
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, KeyError) as exc:
        raise RunError(f"{run.checkpoint('best')}: does not fit the model of run.json ({exc})") from None
    return STNetPredictor(model.to(device), info, device)
