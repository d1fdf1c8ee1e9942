"""`tdcr train --model mossnet`: the MoSSNet-style vision baseline (Shentu et al., RA-L 2024).

Image only: each sample's crop becomes the 5-channel input [u, -v, R, G, B] (pixel coordinates of
the full camera frame from the session's crop box in the manifest, RGB in [0, 1]); the network's
per-pixel maps are fitted by a weighted quartic in arc length and the curve is read at the
target markers' arc lengths (the manifest's robot description, normalised by the robot length)
and at the tip. Loss: MSE of the curve at the labelled markers. AdamW (lr 1e-4, weight decay
5e-5) with a one-cycle schedule (max 2e-4); colour jitter on real-rig data only. See
docs/baselines.md.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from training import dataset_format as F
from training.data import ShapeDataset, make_loader
from training.runs import RunFolder, now_iso

from .common import arg, coord_rmse_mm, finish_info, rmse_mm, run_info, test_splits
from .mossnet_model import PROFILES, MoSSNet, coordinate_channels, curve_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MossConfig:
    widths: tuple[int, ...]
    epochs: int
    batch_size: int
    lr: float = 1e-4
    max_lr: float = 2e-4
    weight_decay: float = 5e-5
    reg: float = 1e-8                # ridge of the weighted least-squares fit (its normal matrix is / sum w)
    jitter: bool = False             # colour jitter (real-rig data)
    jitter_strength: float = 0.2     # brightness/contrast/saturation factors in [1 - j, 1 + j]


DEFAULTS = {"paper": dict(epochs=100, batch_size=32), "cpu": dict(epochs=30, batch_size=16)}


def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("mossnet (MoSSNet-style vision baseline)")
    g.add_argument("--mossnet-widths", help="encoder widths, comma separated (default: 64,128,256,256,256 "
                   "paper, 16,32,64,64,64 cpu)")
    g.add_argument("--mossnet-jitter", choices=("auto", "on", "off"), default="auto",
                   help="colour jitter: auto = only when a source is a real rig (default: auto)")
    g.add_argument("--mossnet-max-lr", type=float, default=2e-4, help="one-cycle peak lr (default: 2e-4)")


# ---------------------------------------------------------------------------------------------
# what the dataset says about the geometry


def arc_lengths(manifest: dict, root: Path) -> tuple[np.ndarray, float]:
    """(markers' arc lengths as fractions of the robot length, length m) from the manifest's robot."""
    where = root / F.MANIFEST
    robots = [src.get("robot") for src in manifest["sources"]]
    if any(not r or "length" not in r or "marker_s" not in r for r in robots):
        raise F.DatasetError(f"{where}: a source has no 'robot' with 'length' and 'marker_s' (the robot "
                             f"description's marker arc lengths); export the dataset again")
    first = robots[0]
    if any(r["length"] != first["length"] or r["marker_s"] != first["marker_s"] for r in robots):
        raise F.DatasetError(f"{where}: the sources' robots differ (length / marker_s); mossnet needs one")
    ms = first["marker_s"]
    bad = [m for m in manifest["markers"] if not 1 <= m <= len(ms)]
    if bad:
        raise F.DatasetError(f"{where}: markers {bad} are not in the robot's marker_s ({len(ms)} markers)")
    L = float(first["length"])
    return np.array([ms[m - 1] / L for m in manifest["markers"]], np.float64), L


def crop_of(manifest: dict, root: Path, session: int) -> tuple[tuple[int, ...], tuple[int, int]]:
    src = manifest["sources"][session]
    if not src.get("crop") or not src.get("image_size_source"):
        raise F.DatasetError(f"{root / F.MANIFEST}: source {session} has no 'crop' and 'image_size_source' "
                             f"(the crop box in the camera frame the coordinate channels need)")
    return tuple(int(v) for v in src["crop"]), (int(src["image_size_source"][0]), int(src["image_size_source"][1]))


def coordinate_table(manifest: dict, root: Path) -> torch.Tensor:
    """[sessions, 2, H, W]: each session's coordinate channels."""
    H, W = int(manifest["dims"]["H"]), int(manifest["dims"]["W"])
    return torch.stack([coordinate_channels(*crop_of(manifest, root, i), (H, W))
                        for i in range(len(manifest["sources"]))])


def make_input(images: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """uint8 images [B, 3, H, W] (or float in [0, 1]) + coordinate channels [B, 2, H, W] -> [B, 5, H, W]."""
    rgb = images.to(torch.float32) / 255.0 if images.dtype == torch.uint8 else images.to(torch.float32)
    return torch.cat([coords.to(rgb), rgb], dim=1)


def colour_jitter(rgb: torch.Tensor, strength: float, gen: torch.Generator) -> torch.Tensor:
    """Per-sample brightness, contrast and saturation factors in [1 - s, 1 + s] (RGB in [0, 1])."""
    B = rgb.shape[0]

    def factor() -> torch.Tensor:
        return (1 + strength * (2 * torch.rand(B, 1, 1, 1, generator=gen) - 1)).to(rgb)

    x = rgb * factor()
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * factor() + mean
    grey = x.mean(dim=1, keepdim=True)
    x = (x - grey) * factor() + grey
    return x.clamp(0, 1)


def _is_real(manifest: dict) -> bool:
    return any(str(src.get("metadata", {}).get("rig_kind", "")) == "real" for src in manifest["sources"])


def _pad_check(model: MoSSNet, H: int, W: int, root: Path) -> None:
    if H % model.multiple or W % model.multiple:
        raise F.DatasetError(f"{root / F.MANIFEST}: image {W}x{H} is not a multiple of {model.multiple} "
                             f"(mossnet's {len(model.widths) - 1} poolings); export with another --image-size")


# ---------------------------------------------------------------------------------------------
# training


def _config(args: argparse.Namespace, manifest: dict) -> MossConfig:
    profile = str(arg(args, "profile", "cpu"))
    if profile not in PROFILES:
        raise ValueError(f"--profile: {profile!r} is not one of {sorted(PROFILES)}")
    widths = arg(args, "mossnet_widths")
    widths = tuple(int(v) for v in str(widths).split(",")) if widths else PROFILES[profile]
    jitter = str(arg(args, "mossnet_jitter", "auto"))
    return MossConfig(widths=widths, epochs=int(arg(args, "epochs", DEFAULTS[profile]["epochs"])),
                      batch_size=int(arg(args, "batch_size", DEFAULTS[profile]["batch_size"])),
                      lr=float(arg(args, "lr", 1e-4)), max_lr=float(arg(args, "mossnet_max_lr", 2e-4)),
                      jitter=jitter == "on" or (jitter == "auto" and _is_real(manifest)))


def _forward(model, batch, coords, s_eval, reg, device, jitter=None) -> torch.Tensor:
    img = batch["image"].to(device)
    rgb = img.to(torch.float32) / 255.0
    if jitter is not None:
        rgb = jitter(rgb)
    x = make_input(rgb, coords[batch["session"]].to(device))
    return curve_points(model(x), s_eval, reg)


@torch.no_grad()
def _predict(model, ds: ShapeDataset, coords, s_eval, cfg: MossConfig, device, L: float) -> np.ndarray:
    model.eval()
    out = []
    for batch in make_loader(ds, batch_size=cfg.batch_size, shuffle=False):
        out.append((_forward(model, batch, coords, s_eval, cfg.reg, device) * L).cpu().numpy())
    K1 = len(s_eval)
    return np.concatenate(out) if out else np.zeros((0, K1, 3), np.float32)


def train_run(args: argparse.Namespace, run: RunFolder) -> dict:
    """Train on `train` (best checkpoint by `val` when there is one), predict every test split."""
    t_start = time.perf_counter()
    started = now_iso()
    root = Path(args.dataset)
    manifest = F.read_manifest(root)
    cfg = _config(args, manifest)
    seed = int(arg(args, "seed", 0))
    name = str(arg(args, "device", "cpu"))
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if name == "auto" else name)
    torch.manual_seed(seed)
    s_markers, L = arc_lengths(manifest, root)
    s_eval = torch.tensor(np.concatenate([s_markers, [1.0]]), dtype=torch.float32, device=device)
    K = len(s_markers)
    coords = coordinate_table(manifest, root)
    H, W = int(manifest["dims"]["H"]), int(manifest["dims"]["W"])
    model = MoSSNet(cfg.widths).to(device)
    _pad_check(model, H, W, root)
    fields = ("image", "target", "session")
    train = ShapeDataset(root, "train", fields=fields)
    val = ShapeDataset(root, "val", fields=fields) if "val" in manifest["splits"] else None
    val_targets = np.asarray(F.open_split(root, "val", manifest, ("targets",))["targets"]) if val else None
    if len(train) == 0:
        raise F.DatasetError(f"{root}: the training split is empty")
    profile = str(arg(args, "profile", "cpu"))
    n_params = sum(p.numel() for p in model.parameters())
    run_info(args, run, model="mossnet", profile=profile, manifest=manifest, seed=seed, device=str(device),
             started=started, config={**asdict(cfg), "marker_s_norm": s_markers.tolist(), "robot_length": L,
                                      "input": "[u, -v, R, G, B], u, v in [-1, 1] over the full frame"},
             crops={str(i): {"box": list(crop_of(manifest, root, i)[0]), "frame_wh": list(crop_of(manifest, root, i)[1]),
                             "calibration_id": manifest["sources"][i].get("calibration_id")}
                    for i in range(len(manifest["sources"]))},
             params=n_params)

    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = max(1, math.ceil(len(train) / cfg.batch_size)) * max(1, cfg.epochs)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.max_lr, total_steps=steps,
                                                div_factor=cfg.max_lr / cfg.lr)
    gen = torch.Generator().manual_seed(seed)
    jitter = (lambda rgb: colour_jitter(rgb, cfg.jitter_strength, gen)) if cfg.jitter else None
    best, start = math.inf, 0
    if arg(args, "resume", False) and run.checkpoint("last").is_file():
        state = run.load_checkpoint("last", str(device))
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start = int(state["epoch"])
        run.truncate_metrics(lambda r: r.get("kind") == "epoch" and r["epoch"] <= start)
        scores = [r.get("val_rmse_mm", r["train_rmse_mm"]) for r in run.metrics()]
        best = min(scores) if scores else math.inf
        log.info("mossnet: resuming after epoch %d", start)
    from tdcr.progress import bar as progress_bar
    bar = progress_bar(range(start, cfg.epochs), desc="mossnet", unit="epoch", enabled=arg(args, "progress", True))
    for epoch in bar:
        model.train()
        t0, total, n = time.perf_counter(), 0.0, 0
        for batch in make_loader(train, batch_size=cfg.batch_size, shuffle=True, seed=seed + epoch):
            pts = _forward(model, batch, coords, s_eval, cfg.reg, device, jitter)[:, :K]
            loss = torch.mean((pts - batch["target"].to(device) / L) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(batch["target"])
            n += len(batch["target"])
        row = {"kind": "epoch", "epoch": epoch + 1, "train_loss": total / max(n, 1),
               "train_rmse_mm": math.sqrt(3 * total / max(n, 1)) * L * 1e3, "lr": sched.get_last_lr()[0],
               "seconds": round(time.perf_counter() - t0, 3)}
        score = row["train_rmse_mm"]
        if val is not None and len(val):
            vp = _predict(model, val, coords, s_eval, cfg, device, L)[:, :K]
            row["val_rmse_mm"] = rmse_mm(vp, val_targets)
            score = row["val_rmse_mm"]
        run.append_metrics(row)
        bar.set_postfix(rmse_mm=f"{score:.2f}")
        log.info("mossnet: epoch %d/%d, %s %.3f mm, %.1f s", epoch + 1, cfg.epochs,
                 "validation RMSE" if "val_rmse_mm" in row else "training RMSE", score, row["seconds"])
        state = {"kind": "mossnet", "model": model.state_dict(), "config": asdict(cfg), "epoch": epoch + 1,
                 "optimizer": opt.state_dict(), "scheduler": sched.state_dict()}
        if score < best:
            best = score
            run.save_checkpoint("best", state)
        run.save_checkpoint("last", state)

    model.load_state_dict(run.load_checkpoint("best", str(device))["model"])
    out: dict = {"kind": "fit", "best_score_mm": best}
    for name in test_splits(args, manifest):
        ds = ShapeDataset(root, name, fields=fields)
        pred = _predict(model, ds, coords, s_eval, cfg, device, L)
        run.save_predictions(name, np.arange(len(ds)), pred[:, :K], list(manifest["markers"]), tip=pred[:, K])
        if len(ds):
            t = np.asarray(F.open_split(root, name, manifest, ("targets",))["targets"])
            out[f"{name}_rmse_mm"] = rmse_mm(pred[:, :K], t)
            out[f"{name}_coord_rmse_mm"] = coord_rmse_mm(pred[:, :K], t)
    run.append_metrics(out)
    finish_info(run, time.perf_counter() - t_start, best_score_mm=best)
    return out


# ---------------------------------------------------------------------------------------------
# prediction


class MossPredictor:
    """Images (the dataset's crop) -> marker points; the coordinate channels of one crop box.

    The box is the run's dataset's (the one of `calibration_id`, or the only one); `set_crop`
    sets another (a session with another calibration, cropped the same way). `last_tip` holds
    the tip of the last call [B, 3] m. Stateless: `reset` does nothing.
    """

    def __init__(self, model: MoSSNet, cfg: MossConfig, s_eval: torch.Tensor, L: float, markers: list[int],
                 crops: dict, hw: tuple[int, int], device: torch.device) -> None:
        self.model, self.cfg, self.s_eval, self.L = model.eval(), cfg, s_eval, L
        self.markers = list(markers)
        self.hw, self.device = hw, device
        self.crops = crops
        boxes = {(tuple(c["box"]), tuple(c["frame_wh"])) for c in crops.values()}
        self.coords = coordinate_channels(*sorted(boxes)[0], hw) if len(boxes) == 1 else None
        self.last_tip: np.ndarray | None = None

    def set_crop(self, box: tuple[int, int, int, int] | None = None, frame_wh: tuple[int, int] | None = None,
                 calibration_id: str | None = None) -> None:
        if calibration_id is not None:
            hit = [c for c in self.crops.values() if c.get("calibration_id") == calibration_id]
            if not hit:
                raise ValueError(f"no crop of calibration {calibration_id!r} in the run's dataset")
            box, frame_wh = tuple(hit[0]["box"]), tuple(hit[0]["frame_wh"])
        self.coords = coordinate_channels(box, frame_wh, self.hw)

    def reset(self) -> None:
        pass

    @torch.no_grad()
    def predict(self, history: np.ndarray | None, image: np.ndarray) -> np.ndarray:
        if self.coords is None:
            raise ValueError("the run's dataset has several crops: call set_crop(...) first")
        img = torch.from_numpy(np.array(image, dtype=np.uint8))          # a copy: images may be read-only maps
        if img.dim() == 3:
            img = img[None]
        if tuple(img.shape[1:3]) != self.hw or img.shape[-1] != 3:
            raise ValueError(f"image must be [B, {self.hw[0]}, {self.hw[1]}, 3] uint8, got {tuple(img.shape)}")
        img = img.permute(0, 3, 1, 2).to(self.device)
        x = make_input(img, self.coords.to(self.device).expand(img.shape[0], -1, -1, -1))
        pts = (curve_points(self.model(x), self.s_eval, self.cfg.reg) * self.L).cpu().numpy()
        self.last_tip = pts[:, -1]
        return pts[:, :-1].astype(np.float32)


def load_predictor(run: RunFolder, device: str = "cpu") -> MossPredictor:
    info = run.info()
    dev = torch.device(device)
    state = run.load_checkpoint("best", str(dev))
    c = dict(state["config"])
    c["widths"] = tuple(c["widths"])
    cfg = MossConfig(**c)
    model = MoSSNet(cfg.widths).to(dev)
    model.load_state_dict(state["model"])
    s = info["config"]["marker_s_norm"] + [1.0]
    return MossPredictor(model, cfg, torch.tensor(s, dtype=torch.float32, device=dev), float(info["config"]["robot_length"]),
                         list(info["markers"]), info["crops"], tuple(info["image_hw"]), dev)


# ---------------------------------------------------------------------------------------------
# benchmark row


def bench_rows(dataset_root: str | Path, workdir: str | Path, **overrides) -> dict:
    """Train the cpu profile on a dataset and measure it: params, infer_hz_1core, train_s, test_rmse_mm.

    Training uses the caller's torch threads; the inference rate is timed on one thread."""
    root, workdir = Path(dataset_root), Path(workdir)
    kw = dict(dataset=str(root), profile="cpu", seed=0, progress=False, device="cpu")
    kw.update(overrides)
    run = RunFolder.create(workdir / "mossnet", overwrite=True)
    train_run(argparse.Namespace(**kw), run)
    info = run.info()
    manifest = F.read_manifest(root)
    got = run.load_predictions("test")
    test = F.open_split(root, "test", manifest, ("images", "targets"))
    rmse = rmse_mm(got["points"], np.asarray(test["targets"])[got["index"]])
    pred = load_predictor(run)
    img = np.asarray(test["images"][:1])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        pred.predict(None, img)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 2.0 or n < 3:
            pred.predict(None, img)
            n += 1
        hz = n / (time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    return {"model": "mossnet", "profile": "cpu", "params": int(info["params"]), "infer_hz_1core": round(hz, 2),
            "train_s": info["train_s"], "test_rmse_mm": round(rmse, 3), "epochs": info["config"]["epochs"]}
