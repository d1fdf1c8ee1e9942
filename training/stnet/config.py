"""Hyperparameters of ST-Net runs: the `cpu` and `paper` profiles and the four ablations.

Everything here is resolved into run.json's `config`, so a run folder alone rebuilds its model.
The `cpu` profile is sized by measurement on a 2-core CPU (docs/training.md, `tdcr bench train`):
64x64 input and widths 16..256 keep ST-Net's one-thread inference above camera rate, and the
SFE is pretrained on 512 training frames (the VGG16 perceptual term, not the encoder, is most of
a pretraining step's cost). Whether the SFE is fine-tuned and mixed precision are resolved from
the device (on for CUDA) unless a flag says otherwise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

# which parts each model kind has: the ablations of the paper's section III-B
ABLATIONS: dict[str, dict[str, bool]] = {
    "stnet": {"sfe": True, "tfe": True, "attention": True},
    "ff": {"sfe": True, "tfe": True, "attention": False},
    "sfe": {"sfe": True, "tfe": False, "attention": False},
    "tfe": {"sfe": False, "tfe": True, "attention": False},
}


@dataclass(frozen=True)
class ModelConfig:
    """The network; `n_points` and `history_T` come from the dataset."""

    kind: str = "stnet"
    sfe: bool = True
    tfe: bool = True
    attention: bool = True
    image_size: int = 64
    widths: tuple[int, ...] = (16, 32, 64, 128, 256)
    norm: str = "batch"
    hidden: int = 100
    lstm_layers: int = 2
    attention_kernel: int = 7
    dropout: float = 0.5
    n_points: int = 3
    history_T: int = 10
    inputs: int = 4

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k in known}
        if "widths" in d:
            d["widths"] = tuple(int(w) for w in d["widths"])
        return cls(**d)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and the SFE's pretraining; the paper's values where it gives them."""

    lr: float = 1e-3
    batch_size: int = 64
    epochs: int = 150
    patience: int = 30
    weight_decay: float = 0.0
    pretrain_epochs: int = 20
    pretrain_lr: float = 1e-3
    pretrain_batch_size: int = 32
    pretrain_samples: int = 0           # pretrain on this many training images (0: all)
    perceptual_weight: float = 0.5      # alpha
    ssim_weight: float = 0.5            # beta
    finetune_sfe: bool = False          # False: SFE frozen after pretraining, features cached
    amp: bool = False
    val_fraction: float = 0.1


@dataclass(frozen=True)
class Profile:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


PROFILES: dict[str, Profile] = {
    "cpu": Profile(ModelConfig(image_size=64, widths=(16, 32, 64, 128, 256)),
                   TrainConfig(epochs=150, patience=30, pretrain_epochs=10, pretrain_samples=512)),
    "paper": Profile(ModelConfig(image_size=256, widths=(64, 128, 256, 512, 1024)),
                     TrainConfig(epochs=300, patience=50, pretrain_epochs=100, pretrain_samples=0)),
}


def model_config(kind: str, profile: str = "cpu", **over) -> ModelConfig:
    if kind not in ABLATIONS:
        raise ValueError(f"unknown model {kind!r} (known: {', '.join(ABLATIONS)})")
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r} (known: {', '.join(PROFILES)})")
    return replace(PROFILES[profile].model, kind=kind, **ABLATIONS[kind], **over)


def as_dict(cfg) -> dict:
    d = asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
