"""The torch Dataset over processed sessions."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from handtraj.tensorpipe.process.dataset import ProcessedSessionDataset, collate, load_statistics

from ..export.gripper import append_gripper_columns, strip_gripper_columns


def test_trajectory_windows(processed):
    dataset = ProcessedSessionDataset([processed.out_dir], items="trajectory", window=50, stride=25)
    samples = processed.trajectories.t.shape[0]
    assert len(dataset) == (samples - 50) // 25 + 1
    item = dataset[1]
    assert item["position"].shape == (50, 2, 3) and item["quaternion"].shape == (50, 2, 4)
    expected = processed.trajectories.position[25:75].float()
    valid = item["valid"]
    torch.testing.assert_close(item["position"][valid], expected[valid])
    batch = next(iter(DataLoader(dataset, batch_size=4)))
    assert batch["valid"].shape == (4, 50, 2) and batch["valid"].dtype == torch.bool


def test_masks_instead_of_nan(processed):
    item = ProcessedSessionDataset([processed.out_dir], window=None)[0]
    kept = ProcessedSessionDataset([processed.out_dir], window=None, fill=None)[0]
    for key in ("position", "quaternion", "rpy", "aperture", "grasp"):
        assert not torch.isnan(item[key]).any(), key
    assert torch.isnan(kept["position"][~kept["valid"]]).all()
    assert (item["position"][~item["valid"]] == 0).all()


def test_gripper_columns_are_read(tmp_path, processed):
    out = tmp_path / "out"
    shutil.copytree(processed.out_dir, out, ignore=shutil.ignore_patterns("evaluation", "robot"))
    written = append_gripper_columns(out)
    item = ProcessedSessionDataset([out], window=None)[0]
    seen = item["aperture_valid"][:, 0]
    np.testing.assert_array_equal(seen.numpy(), np.isfinite(written["left"]))
    np.testing.assert_allclose(item["aperture"][seen, 0].numpy(), written["left"][seen.numpy()].astype(np.float32))
    assert item["grasp_valid"][:, 0].equal(seen)


def test_frame_windows_and_whole_sessions(processed):
    frames = ProcessedSessionDataset([processed.out_dir], items="frames", window=10, require_valid=True)
    item = frames[0]
    assert item["uv"].shape == (10, 2, 21, 3) and item["keypoints"].shape == (10, 2, 21, 3)
    whole = ProcessedSessionDataset([processed.out_dir, processed.out_dir], items="frames")
    assert len(whole) == 2 and whole[1]["session"] == 1 and whole[0]["t"].dtype == torch.float64
    with pytest.raises(ValueError, match="items"):
        ProcessedSessionDataset([processed.out_dir], items="images")


def test_images_and_hand_crops(processed, session_dir):
    from handtraj.tensorpipe.session import Session

    dataset = ProcessedSessionDataset([processed.out_dir], items="frames", window=4, images=True, crop=15)
    item = dataset[0]
    session = Session.open(session_dir)
    assert item["rgb"].shape == (4, 3, session.camera.height, session.camera.width)
    assert item["rgb_crop"].shape == (4, 2, 3, 15, 15) and item["depth_crop"].shape == (4, 2, 15, 15)
    assert item["crop_valid"].any()
    # the depth crop is the session's depth around the hand's mean 2D keypoint (Session.depth_windows)
    k, h = [int(i) for i in torch.nonzero(item["crop_valid"])[0]]
    uv = item["uv"][k, h]
    seen = uv[:, 2] > 0
    centre = uv[seen, :2].double().mean(dim=0)
    col, row = (torch.round(centre).long() - 7).tolist()
    depth = torch.from_numpy(session.depth(k))
    window = torch.zeros(15, 15)
    rows, cols = slice(max(row, 0), row + 15), slice(max(col, 0), col + 15)
    patch = depth[rows, cols]
    window[max(-row, 0):max(-row, 0) + patch.shape[0], max(-col, 0):max(-col, 0) + patch.shape[1]] = patch
    torch.testing.assert_close(item["depth_crop"][k, h], window)
    rgb = torch.from_numpy(np.ascontiguousarray(session.rgb(k)[:, :, ::-1])).permute(2, 0, 1)
    assert item["rgb"][k].equal(rgb)


def test_statistics_saved_and_applied(tmp_path, processed):
    out = tmp_path / "out"
    shutil.copytree(processed.out_dir, out, ignore=shutil.ignore_patterns("evaluation", "robot"))
    strip_gripper_columns(out)
    dataset = ProcessedSessionDataset([out], window=None)
    path = dataset.save_statistics(tmp_path / "normalisation.json")
    stats = load_statistics(path)
    valid = dataset[0]["valid"]
    position = dataset[0]["position"][valid].double()
    np.testing.assert_allclose(stats["position"]["mean"], position.mean(dim=0).numpy(), rtol=1e-9)
    np.testing.assert_allclose(stats["position"]["std"], position.std(dim=0, unbiased=False).numpy(), rtol=1e-6)
    assert stats["aperture"]["count"] == [0] and stats["aperture"]["std"] == [1.0]
    normalised = ProcessedSessionDataset([out], window=None, normalise=path)[0]
    z = normalised["position"][valid].double()
    np.testing.assert_allclose(z.mean(dim=0).numpy(), 0.0, atol=1e-5)
    np.testing.assert_allclose(z.std(dim=0, unbiased=False).numpy(), 1.0, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_collate_pads_variable_lengths(dtype):
    items = [
        {"t": torch.arange(n, dtype=torch.float64), "position": torch.ones(n, 2, 3, dtype=dtype),
         "valid": torch.ones(n, 2, dtype=torch.bool), "session": torch.tensor(i)}
        for i, n in enumerate((5, 3))
    ]
    batch = collate(items)
    assert batch["position"].shape == (2, 5, 2, 3) and batch["position"].dtype == dtype
    assert batch["length"].tolist() == [5, 3] and batch["session"].tolist() == [0, 1]
    assert batch["pad_mask"].tolist() == [[True] * 5, [True] * 3 + [False] * 2]
    assert not batch["valid"][1, 3:].any() and (batch["position"][1, 3:] == 0).all()
    with pytest.raises(ValueError):
        collate([])


def test_collate_with_a_dataloader(processed):
    dataset = ProcessedSessionDataset([processed.out_dir, processed.out_dir], window=None)
    batch = next(iter(DataLoader(dataset, batch_size=2, collate_fn=collate)))
    assert batch["pad_mask"].all() and batch["position"].shape[0] == 2
