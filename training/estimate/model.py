"""A run folder made ready for estimation: its predictor, its dataset's history and image rules.

Everything the model was trained with is read from the run folder and the manifest of its dataset
(never guessed): the history length and sync-flag policy, the image crop and size, the markers,
the calibration and rig ids. A model trained on another calibration or rig than the session's is
refused unless the caller allows it (then the crop is recomputed from the session's camera).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from training import runs
from training.data import frame_preprocessor
from training.dataset_format import MANIFEST, DatasetError, read_manifest, sha256_file

from .errors import EstimateError
from .history import HistoryPolicy

log = logging.getLogger(__name__)


@dataclass
class Model:
    """One trained model with what estimation needs to feed it as its dataset did."""

    run_dir: Path
    info: dict                       # run.json
    predictor: runs.Predictor
    dataset_root: Path
    manifest: dict
    policy: HistoryPolicy
    markers: list[int]
    image_hw: tuple[int, int]

    @property
    def name(self) -> str:
        return f"{self.info.get('model', '?')}:{self.run_dir.name}"

    @property
    def calibration_ids(self) -> list[str]:
        ids = self.info.get("calibration_ids") or self.manifest.get("calibration_ids") or []
        return [str(x) for x in ids]

    @property
    def rig_ids(self) -> list[str]:
        ids = self.info.get("rig_ids") or self.manifest.get("rig_ids") or []
        return [str(x) for x in ids]

    def check_session(self, calibration_id: str, rig_id: str, allow_mismatch: bool, where: str) -> bool:
        """True when the session matches the model's calibration and rig; refuses it otherwise
        (unless allowed: then False, and the caller computes the crop from the session's camera)."""
        problems = []
        if self.calibration_ids and calibration_id not in self.calibration_ids:
            problems.append(f"calibration {calibration_id!r} (the model was trained on {self.calibration_ids})")
        if self.rig_ids and rig_id not in self.rig_ids:
            problems.append(f"rig {rig_id!r} (the model was trained on {self.rig_ids})")
        if not problems:
            return True
        text = f"{where} has " + " and ".join(problems) + f"; model {self.run_dir}"
        if not allow_mismatch:
            raise EstimateError(text + ": its image crop and camera would be wrong. Re-export and retrain for "
                                       "this calibration, or pass --allow-calibration-mismatch to estimate "
                                       "anyway with the crop recomputed from this session's camera")
        log.warning("%s (allowed by --allow-calibration-mismatch)", text)
        return False

    def preprocessor(self, calibration_matches: bool, calibration_id: str, camera: Any = None,
                     robot: dict | None = None) -> Callable[[np.ndarray], np.ndarray]:
        """The dataset's own crop and resize for this session's frames."""
        try:
            if calibration_matches and any(s.get("calibration_id") == calibration_id
                                           for s in self.manifest.get("sources", [])):
                return frame_preprocessor(self.dataset_root, calibration_id)
            if camera is None:
                raise EstimateError(f"{self.dataset_root}: no source of calibration {calibration_id!r} "
                                    f"and the session has no camera model (/camera/calibration, /tf) to "
                                    f"compute a crop from")
            return frame_preprocessor(self.dataset_root, camera=camera, robot=robot)
        except DatasetError as exc:
            raise EstimateError(str(exc)) from exc

    def predict(self, history: np.ndarray, image: np.ndarray) -> np.ndarray:
        """One frame: history [T, 4] m, image [H, W, 3] uint8 -> points [K, 3] m."""
        out = self.predictor.predict(history[None], image[None])
        out = np.asarray(out, np.float64)
        if out.shape != (1, len(self.markers), 3):
            raise EstimateError(f"{self.run_dir}: the predictor returned shape {out.shape}, expected "
                                f"(1, {len(self.markers)}, 3) for markers {self.markers}")
        return out[0]


def _dataset_root(run_dir: Path, info: dict) -> Path:
    ds = info.get("dataset") or {}
    raw = ds.get("path") if isinstance(ds, dict) else None
    if not raw:
        raise EstimateError(f"{run_dir / 'run.json'}: no field 'dataset.path' (the dataset the model was "
                            f"trained on: its crop and history rules are needed)")
    p = Path(raw)
    candidates = [p] if p.is_absolute() else [Path.cwd() / p, run_dir / p, run_dir.parent.parent / p]
    for c in candidates:
        if (c / MANIFEST).is_file():
            return c
    raise EstimateError(f"{run_dir / 'run.json'}: field 'dataset.path' is {raw!r}, but no {MANIFEST} is "
                        f"there (looked in {', '.join(str(c) for c in candidates)})")


def set_threads(n: int) -> None:
    """torch's CPU threads (intra-op) for the whole process."""
    import torch
    torch.set_num_threads(int(n))


def load_model(run_dir: str | Path, device: str = "cpu") -> Model:
    """Open a run folder for estimation; EstimateError names what is missing or inconsistent."""
    run_dir = Path(run_dir)
    try:
        run = runs.RunFolder.open(run_dir)
        info = run.info()
    except runs.RunError as exc:
        raise EstimateError(str(exc)) from exc
    root = _dataset_root(run_dir, info)
    try:
        manifest = read_manifest(root)
    except DatasetError as exc:
        raise EstimateError(str(exc)) from exc
    want = (info.get("dataset") or {}).get("manifest_sha256")
    if want and sha256_file(root / MANIFEST) != want:
        raise EstimateError(f"{root / MANIFEST}: sha256 differs from run.json field 'dataset.manifest_sha256' "
                            f"({str(want)[:12]}...): the dataset was re-exported after {run_dir} was trained, "
                            f"so its crop or history may not be the model's")
    try:
        policy = HistoryPolicy.from_manifest(manifest, str(root / MANIFEST))
    except ValueError as exc:
        raise EstimateError(str(exc)) from exc
    T = info.get("history_T")
    if T is not None and int(T) != policy.length:
        raise EstimateError(f"{run_dir / 'run.json'}: field 'history_T' is {T}, the dataset's history is "
                            f"{policy.length}")
    dims = manifest["dims"]
    image_hw = tuple(int(v) for v in (info.get("image_hw") or (dims["H"], dims["W"])))
    try:
        predictor = runs.load_predictor(run_dir, device)
    except runs.RunError as exc:
        raise EstimateError(str(exc)) from exc
    markers = [int(m) for m in getattr(predictor, "markers", None) or info.get("markers") or manifest["markers"]]
    predictor.reset()
    return Model(run_dir, info, predictor, root, manifest, policy, markers, image_hw)  # type: ignore[arg-type]


def robot_from_json(data: bytes | str | dict | None, where: str) -> dict:
    """The robot description (robot.json); `length` and `marker_s` are what the shape needs."""
    if data is None:
        raise EstimateError(f"{where}: no robot description (robot.json): the markers' arc lengths are needed "
                            f"for the Bezier shape")
    doc = data if isinstance(data, dict) else json.loads(data)
    if isinstance(doc, dict) and isinstance(doc.get("robot"), dict):
        doc = doc["robot"]
    if not isinstance(doc, dict):
        raise EstimateError(f"{where}: robot.json is not a JSON object")
    return doc
