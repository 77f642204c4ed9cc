"""The work spool of ``process`` (``tensorpipe/process/spool.py``): file-backed per-frame arrays read
and written a block at a time give the numbers of the in-memory arrays, and never outlive the run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.hand import fill_short_gaps
from handtraj.tensorpipe.process import pipeline, spool
from handtraj.tensorpipe.process.spool import DiskRows, WorkSpool


@pytest.mark.parametrize("kind", [torch.float32, torch.float64, torch.bool, torch.int8])
def test_disk_rows_read_back_what_was_written(tmp_path, kind):
    work = WorkSpool(tmp_path / "work")
    g = torch.Generator().manual_seed(0)
    values = (torch.randn(37, 2, 21, 3, generator=g) * 100).to(kind)
    rows = work.array("x", tuple(values.shape), kind)
    assert rows.shape == tuple(values.shape) and rows.dtype == kind and rows.dim() == 4
    for start in range(0, 37, 5):  # written in blocks, read in others
        rows[start:start + 5] = values[start:start + 5]
    assert torch.equal(rows[:], values)
    assert torch.equal(rows[3:29], values[3:29])
    picked = np.array([30, 2, 2, 11])
    assert torch.equal(rows[picked], values[torch.from_numpy(picked)])
    assert torch.equal(rows.select(np.s_[..., :2])[4:9], values[4:9, ..., :2])
    assert torch.equal(rows.select(np.s_[..., 2])[:], values[..., 2])
    assert rows.select(np.s_[..., 2]).shape == (37, 2, 21)
    work.discard()
    assert not (tmp_path / "work").exists()


def test_disk_rows_fill_and_index_writes(tmp_path):
    work = WorkSpool(tmp_path / "work")
    missing = np.array([np.nan, np.nan, 0.0], dtype=np.float32)
    rows = work.array("k", (9, 2, 21, 3), np.float32, missing)
    first = rows[:]
    assert torch.isnan(first[..., :2]).all() and (first[..., 2] == 0).all()
    hand = torch.arange(63, dtype=torch.float32).reshape(21, 3)
    rows[np.array([1, 7]), np.array([0, 1])] = torch.stack((hand, hand + 1))
    assert torch.equal(rows[1:2][0, 0], hand)
    assert torch.equal(rows[7:8][0, 1], hand + 1) and torch.isnan(rows[7:8][0, 0, :, 0]).all()
    with pytest.raises(ValueError, match="read only"):
        rows.select(np.s_[..., 2])[0:1] = torch.zeros(1, 2, 21)


def _keypoints(frames: int, seed: int) -> tuple[torch.Tensor, np.ndarray]:
    rng = np.random.default_rng(seed)
    steps = rng.uniform(0.03, 0.1, frames)
    steps[rng.choice(frames, 6, replace=False)] = 0.5
    keypoints = torch.from_numpy(rng.uniform(0, 400, (frames, 2, 21, 3))).to(torch.float32)
    keypoints[..., 2] = torch.from_numpy(rng.uniform(0.05, 1.0, (frames, 2, 21))).to(torch.float32)
    keypoints[torch.from_numpy(rng.uniform(size=(frames, 2, 21)) < 0.3)] = torch.tensor([float("nan"), float("nan"), 0.0])
    return keypoints, np.cumsum(steps)


@pytest.mark.parametrize("chunk", [7, 50])
def test_gap_filling_from_and_into_files_equals_the_whole_session(tmp_path, chunk):
    keypoints, timestamps = _keypoints(120, chunk)
    cfg = load_processing_config()
    whole = fill_short_gaps(keypoints, torch.from_numpy(timestamps), cfg.itp.gap_fill_max_s,
                            cfg.itp.gap_fill_confidence_scale, cfg.itp.min_confidence)
    work = WorkSpool(tmp_path / "work")
    on_disk = work.array("kp", tuple(keypoints.shape), torch.float32)
    on_disk[:] = keypoints
    filled, was_filled = pipeline.fill_gaps_in_chunks(on_disk, timestamps, cfg, chunk=chunk, allocate=work.allocator())
    assert isinstance(filled, DiskRows) and isinstance(was_filled, DiskRows)
    assert bool(whole[1].any())
    torch.testing.assert_close(filled[:], whole[0], rtol=0, atol=0, equal_nan=True)
    assert torch.equal(was_filled[:], whole[1])


def test_gathering_keypoints_into_a_file_equals_the_in_memory_gather(tmp_path, monkeypatch):
    """Rows for some positions only, frames out of time order: the file written a few frames at a
    time holds the in-memory gather's rows."""
    from handtraj.tensorpipe.keypoints.keypoint_set import KeypointSet

    keypoints, _ = _keypoints(30, 1)
    positions = np.array([p for p in range(40) if p % 5 != 2][:30])
    order = np.random.default_rng(2).permutation(40)[:31]
    kset = KeypointSet(positions, keypoints, "test", {})
    in_memory = pipeline._gather_keypoints(kset, 40, order, "test")
    monkeypatch.setattr(pipeline, "GATHER_BLOCK_FRAMES", 4)
    work = WorkSpool(tmp_path / "work")
    on_disk = pipeline._gather_keypoints(kset, 40, order, "test", work.allocator())
    torch.testing.assert_close(on_disk[:], in_memory, rtol=0, atol=0, equal_nan=True)
    stored = work.array("given", tuple(keypoints.shape), torch.float32)
    stored[:] = keypoints
    from_file = pipeline._gather_keypoints(KeypointSet(positions, stored, "test", {}), 40, order, "test",
                                           work.allocator())
    torch.testing.assert_close(from_file[:], in_memory, rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("method", ["itp", "naive", "fit"])
def test_lifting_from_and_into_files_equals_the_tensors(tmp_path, method, dtype, device):
    """The lifting reading its inputs from files and writing its results into files, a few frames
    at a time, gives the numbers of the tensors' run; the files are read back to its device."""
    from dataclasses import replace

    from handtraj.kernels.camera import PinholeCamera
    from handtraj.tensorpipe.process.lifting import lift_measured

    from .synthetic import random_lifting_inputs

    frames = 40
    keypoints, measured = random_lifting_inputs(frames, dtype)
    cfg = replace(load_processing_config(overrides={"lifting": {"method": method}, "fit": {"iterations": 6}}),
                  batch_frames=7)
    camera = PinholeCamera.thesis_kinect_v2()
    t = np.arange(frames) / 15.0
    whole = lift_measured(keypoints[..., :2], measured.to(device), keypoints[..., 2], camera, cfg, t, dtype=dtype,
                          device=device)
    work = WorkSpool(tmp_path / "work")
    kp_file = work.array("kp", (frames, 2, 21, 3), torch.float32)
    measured_file = work.array("m", (frames, 2, 21), dtype, device=device)
    kp_file[:], measured_file[:] = keypoints, measured
    files = lift_measured(kp_file.select(np.s_[..., :2]), measured_file, kp_file.select(np.s_[..., 2]), camera, cfg, t,
                          dtype=dtype, device=device, allocate=work.allocator(device))
    names = ["points", "valid", "source", "sigma_m"] + (["residual_px", "residual_depth_m"] if method == "fit" else [])
    for name in names:
        assert isinstance(getattr(files, name), DiskRows), name
        assert getattr(files, name)[0:2].device.type == torch.device(device).type, name
        torch.testing.assert_close(getattr(files, name)[:], getattr(whole, name), rtol=0, atol=0, equal_nan=True,
                                   msg=name)
    for name in ("bone_lengths", "bone_length_samples"):
        torch.testing.assert_close(getattr(files, name), getattr(whole, name), rtol=0, atol=0, equal_nan=True, msg=name)
    assert files.bone_length_scale == whole.bone_length_scale


def test_stage4_reads_the_joints_from_files_as_from_tensors(tmp_path, monkeypatch):
    """smoothed_frames (stage 4's two passes over _joint_blocks) on the lifting's files, read a
    few frames at a time, gives the frames it gives on the tensors."""
    from handtraj.tensorpipe.process import trajectory

    g = torch.Generator().manual_seed(3)
    frames = 60
    t = np.cumsum(np.full(frames, 1 / 15.0))
    base = torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64)
    points = base + 0.05 * torch.randn(frames, 2, 21, 3, generator=g, dtype=torch.float64)
    valid = torch.rand(frames, 2, 21, generator=g) > 0.1
    source = torch.randint(0, 3, (frames, 2, 21), generator=g).to(torch.int8)
    sigma = torch.full((frames, 2, 21), 0.01, dtype=torch.float64)
    monkeypatch.setattr(trajectory, "FRAME_BLOCK", 7)
    tensors = trajectory.smoothed_frames(points, valid, t, None, 15.0, source=source, joint_sigma_m=sigma)
    work = WorkSpool(tmp_path / "work")
    files = []
    for name, value in (("p", points), ("v", valid), ("s", source), ("g", sigma)):
        files.append(work.array(name, tuple(value.shape), value.dtype))
        files[-1][:] = value
    on_disk = trajectory.smoothed_frames(files[0], files[1], t, None, 15.0, source=files[2], joint_sigma_m=files[3])
    for name in ("raw_position", "raw_rotation", "raw_valid", "position", "quaternion"):
        a, b = getattr(on_disk, name, None), getattr(tensors, name, None)
        if a is None and b is None:
            continue
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True, msg=name)


def _entries(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def test_streamed_run_in_tiny_blocks_writes_the_in_memory_files(tmp_path, session_dir, monkeypatch):
    """keep_arrays=False with every working array in files read and written 5 frames at a time:
    the files of the in-memory run; the work spool is gone afterwards, the session untouched."""
    from handtraj.tensorpipe.process import trajectory

    from .test_chunked_stages import _same_outputs

    before = _entries(session_dir)
    whole = pipeline.run_process(session_dir, tmp_path / "whole", lifting="itp")
    monkeypatch.setattr(spool, "BLOCK_FRAMES", 5)
    monkeypatch.setattr(pipeline, "GATHER_BLOCK_FRAMES", 3)
    monkeypatch.setattr(pipeline, "OUTPUT_PIECE_SAMPLES", 64)
    monkeypatch.setattr(pipeline, "GAP_CHUNK_FRAMES", 6)
    monkeypatch.setattr(trajectory, "FRAME_BLOCK", 9)
    made = []
    real = WorkSpool.array

    def watched(self, *args, **kwargs):
        made.append(real(self, *args, **kwargs))
        return made[-1]
    monkeypatch.setattr(WorkSpool, "array", watched)
    streamed = pipeline.run_process(session_dir, tmp_path / "streamed", lifting="itp", keep_arrays=False)
    assert {"keypoints2d", "measured_depth", "points", "valid", "source", "sigma"} <= {
        rows.path.stem.split("-", 1)[1] for rows in made}
    assert whole.metadata["counts"] == streamed.metadata["counts"]
    _same_outputs(tmp_path / "whole", tmp_path / "streamed")
    assert not [p for p in (tmp_path / "streamed").iterdir() if p.name.startswith(".tensorpipe-staging")]
    assert not any(rows.path.exists() for rows in made)
    assert _entries(session_dir) == before


def test_the_work_spool_is_removed_when_a_stage_fails(tmp_path, session_dir, monkeypatch):
    made = []
    real = WorkSpool.__init__

    def watched(self, folder):
        real(self, folder)
        made.append(self.folder)
    monkeypatch.setattr(WorkSpool, "__init__", watched)

    def broken(*args, **kwargs):
        raise RuntimeError("stage 4 failed")
    monkeypatch.setattr(pipeline, "smoothed_frames", broken)
    before = _entries(session_dir)
    with pytest.raises(RuntimeError, match="stage 4 failed"):
        pipeline.run_process(session_dir, tmp_path / "out", lifting="itp", keep_arrays=False)
    assert made and all(str(folder).startswith(str(tmp_path / "out")) for folder in made)
    assert not any(folder.exists() for folder in made)
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".tensorpipe-staging")]
    assert _entries(session_dir) == before
