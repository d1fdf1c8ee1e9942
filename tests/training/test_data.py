"""training.data: the torch Dataset over an exported dataset (zero-copy reads, batches, stats)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdcr.recording.synthetic import T0_NS, write_synthetic_session
from training import dataset_format as F
from training.data import ShapeDataset, frame_preprocessor, make_loader
from training.export import ExportOptions, export_dataset


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    paths = [write_synthetic_session(d / "a.mcap", size=(64, 48), cycles=3, cycle_s=0.8, seed=1),
             write_synthetic_session(d / "b.mcap", size=(64, 48), cycles=3, cycle_s=0.8, seed=2, load="fe2",
                                     t0_ns=T0_NS + 10**12)]
    out = d / "ds"
    export_dataset(paths, out, ExportOptions(history=6, image_size=(24, 20), progress=False, jobs=1))
    return out


def test_items_are_tensor_views_of_the_mapped_files(root):
    ds = ShapeDataset(root, "train")
    m = F.read_manifest(root)
    assert len(ds) == m["counts"]["train"]["total"]
    item = ds[3]
    assert item["history"].shape == (6, 4) and item["history"].dtype == torch.float32
    assert item["image"].shape == (3, 20, 24) and item["image"].dtype == torch.uint8
    assert item["target"].shape == (5, 3) and item["target"].dtype == torch.float32
    assert item["load"].dtype == torch.int64 and item["frame_time_ns"].dtype == torch.int64
    maps = ds._arrays()[0]
    assert isinstance(maps["images"], np.memmap)
    # zero copy: the tensors point into the mapped pages of row 3
    assert item["image"].data_ptr() == maps["images"][3].ctypes.data
    assert item["history"].data_ptr() == maps["tendon_history"][3].ctypes.data
    np.testing.assert_array_equal(item["image"].permute(1, 2, 0).numpy(), maps["images"][3])
    assert ds[-1]["frame_time_ns"] == int(maps["frame_time_ns"][-1])
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_normalised_training_statistics(root):
    ds = ShapeDataset(root, "train", normalize=True, image_float=True)
    batch = ds[list(range(len(ds)))]
    h = batch["history"].reshape(-1, 4).double()
    assert torch.allclose(h.mean(0), torch.zeros(4, dtype=torch.float64), atol=1e-4)
    nz = ds.history_std > 1e-9
    assert torch.allclose(h.std(0, unbiased=False)[torch.from_numpy(nz)], torch.ones(int(nz.sum()), dtype=torch.float64), atol=1e-3)
    raw = ShapeDataset(root, "train")
    back = ds.denormalize_target(batch["target"])
    assert torch.allclose(back, raw[list(range(len(raw)))]["target"], atol=1e-7)
    assert batch["image"].dtype == torch.float32
    # the test split is normalised with the training statistics, not its own
    test = ShapeDataset(root, "test", normalize=True)
    np.testing.assert_array_equal(test.target_mean, ds.target_mean)


def test_loader_batches_cover_each_sample_once(root):
    ds = ShapeDataset(root, ["train", "test"], markers=[3, 4, 5])
    loader = make_loader(ds, batch_size=16, shuffle=True, seed=1)
    seen = []
    for batch in loader:
        assert batch["target"].shape[1:] == (3, 3) and batch["image"].shape[1:] == (3, 20, 24)
        seen += list(zip(batch["session"].tolist(), batch["frame_time_ns"].tolist()))
    assert len(seen) == len(ds) == len(set(seen))
    full = ShapeDataset(root, ["train", "test"])
    i = 5
    assert torch.equal(ds[i]["target"], full[i]["target"][2:5])
    b = ds[[7, 2, 7]]
    assert torch.equal(b["target"][0], ds[7]["target"]) and torch.equal(b["target"][1], ds[2]["target"])
    order = [b["frame_time_ns"].tolist() for b in make_loader(ds, batch_size=8, seed=4)]
    again = [b["frame_time_ns"].tolist() for b in make_loader(ds, batch_size=8, seed=4)]
    assert order == again


def test_loader_with_a_worker_process(root):
    ds = ShapeDataset(root, "test", fields=("history", "target"))
    n = sum(int(b["target"].shape[0]) for b in make_loader(ds, batch_size=8, num_workers=1))
    assert n == len(ds)


def test_bad_split_or_marker(root):
    with pytest.raises(F.DatasetError, match="no split 'val'"):
        ShapeDataset(root, "val")
    with pytest.raises(F.DatasetError, match=r"markers \[7\]"):
        ShapeDataset(root, "train", markers=[7])


def test_trace_names_the_source_frame(root):
    ds = ShapeDataset(root, ["train", "test"])
    i = len(ds) - 1
    tr = ds.trace(i)
    assert tr["split"] == "test" and tr["recording"].endswith(("a.mcap", "b.mcap"))
    assert tr["frame_time_ns"] == int(ds[i]["frame_time_ns"])
    assert tr["sha256"] == F.sha256_file(tr["recording"])


def test_plain_dataloader_collates_samples(root):
    from torch.utils.data import DataLoader

    ds = ShapeDataset(root, "test")
    batch = next(iter(DataLoader(ds, batch_size=4, shuffle=False)))
    assert batch["image"].shape == (4, 3, 20, 24) and batch["history"].shape == (4, 6, 4)
    assert torch.equal(batch["target"][2], ds[2]["target"])


def test_frame_preprocessor_reproduces_the_dataset_images(root):
    """A live frame put through the dataset's preprocessing equals the exported image."""
    import json

    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from training.export import decode_image
    from training.export_crop import CameraModel

    m = F.read_manifest(root)
    src = m["sources"][0]
    pre = frame_preprocessor(root, src["calibration_id"])
    ds = ShapeDataset(root, "train")
    arr = ds._arrays()[0]
    k = int(np.flatnonzero(np.asarray(arr["session"]) == 0)[0])
    t = int(arr["frame_time_ns"][k])
    with open(src["path"], "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, _, msg, proto in reader.iter_decoded_messages(topics=["/camera/color"]):
            if msg.log_time == t:
                rgb = decode_image(proto, "test")
                break
        fh.seek(0)
        cal = json.loads(next(a.data for a in make_reader(fh).iter_attachments() if a.name == "calibration.json"))
    np.testing.assert_array_equal(pre(rgb), arr["images"][k])
    # the same crop computed afresh from the calibration (as for a new rig session)
    intr = cal["intrinsics"]
    cam = CameraModel(intr["width"], intr["height"],
                      np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1]]),
                      np.asarray(intr["coeffs"]), np.linalg.inv(np.asarray(cal["extrinsics"]["base_T_camera"])))
    robot = {"length": 0.1, "disk_radius": 0.007, "marker_radius": 0.003}
    assert frame_preprocessor(root, camera=cam, robot=robot).box == tuple(src["crop"])
    with pytest.raises(F.DatasetError, match="no source with calibration"):
        frame_preprocessor(root, "nope")
