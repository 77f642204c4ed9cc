"""The chunked stages of ``process`` (depth windows, 2D gap filling) give what whole-session calls give."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.hand import fill_short_gaps
from handtraj.tensorpipe.process import pipeline
from handtraj.tensorpipe.process.outputs import PROCESS_FILES


@pytest.mark.parametrize("chunk", [3, 7, 50])
def test_gap_filling_in_chunks_equals_the_whole_session(chunk):
    rng = np.random.default_rng(chunk)
    frames = 120
    # irregular clock with a few long pauses: gaps that are and are not short enough to fill
    steps = rng.uniform(0.03, 0.1, frames)
    steps[rng.choice(frames, 6, replace=False)] = 0.5
    timestamps = np.cumsum(steps)
    keypoints = torch.from_numpy(rng.uniform(0, 400, (frames, 2, 21, 3))).to(torch.float32)
    keypoints[..., 2] = torch.from_numpy(rng.uniform(0.05, 1.0, (frames, 2, 21))).to(torch.float32)
    dropped = torch.from_numpy(rng.uniform(size=(frames, 2, 21)) < 0.3)
    keypoints[dropped] = torch.tensor([float("nan"), float("nan"), 0.0])
    cfg = load_processing_config()
    whole = fill_short_gaps(keypoints, torch.from_numpy(timestamps), cfg.itp.gap_fill_max_s,
                            cfg.itp.gap_fill_confidence_scale, cfg.itp.min_confidence)
    chunked = pipeline.fill_gaps_in_chunks(keypoints, timestamps, cfg, chunk=chunk)
    assert bool(whole[1].any())  # the case has filled gaps at all
    torch.testing.assert_close(chunked[0], whole[0], rtol=0, atol=0, equal_nan=True)
    assert torch.equal(chunked[1], whole[1])


def test_small_chunks_write_the_same_files(tmp_path, session_dir, monkeypatch):
    whole = pipeline.run_process(session_dir, tmp_path / "whole", lifting="itp")
    monkeypatch.setattr(pipeline, "DEPTH_CHUNK_FRAMES", 4)
    monkeypatch.setattr(pipeline, "GAP_CHUNK_FRAMES", 5)
    chunked = pipeline.run_process(session_dir, tmp_path / "chunked", lifting="itp")
    for name in PROCESS_FILES:
        if name != "metadata.json":  # holds the run's time and timings
            assert (tmp_path / "whole" / name).read_bytes() == (tmp_path / "chunked" / name).read_bytes(), name
    assert whole.metadata["counts"] == chunked.metadata["counts"]


def _same_outputs(a, b):
    """Two OUT folders hold the same CSV bytes, the same keypoints3d.npz members (names, order,
    bytes; the archive's own member times differ) and the same metadata but for times."""
    import json
    import zipfile

    for name in ("trajectory_left.csv", "trajectory_right.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    with zipfile.ZipFile(a / "keypoints3d.npz") as za, zipfile.ZipFile(b / "keypoints3d.npz") as zb:
        assert za.namelist() == zb.namelist()
        for member in za.namelist():
            assert za.read(member) == zb.read(member), member
    meta = [json.loads((folder / "metadata.json").read_text()) for folder in (a, b)]
    for m in meta:
        for key in ("created_utc", "timing_s"):
            m.pop(key)
    assert meta[0] == meta[1]


@pytest.mark.parametrize("lifting", ["itp", "naive", "fit"])
def test_streamed_run_writes_what_the_whole_session_run_writes(tmp_path, session_dir, monkeypatch, lifting):
    """keep_arrays=False (the CLI): per-frame arrays spooled to disk in small pieces, the output
    clock computed and written 64 samples at a time; the files are those of the in-memory run."""
    from handtraj.tensorpipe.process import trajectory

    whole = pipeline.run_process(session_dir, tmp_path / "whole", lifting=lifting)
    monkeypatch.setattr(pipeline, "SPOOL_CHUNK_FRAMES", 7)
    monkeypatch.setattr(trajectory, "OUTPUT_CHUNK_SAMPLES", 64)
    monkeypatch.setattr(pipeline, "OUTPUT_PIECE_SAMPLES", 64)  # what run_process asks output_chunks for
    streamed = pipeline.run_process(session_dir, tmp_path / "streamed", lifting=lifting, keep_arrays=False)
    assert streamed.trajectories is None and streamed.stages is None and streamed.keypoints is None
    assert whole.metadata["counts"][HAND]["samples"] > 3 * 64  # several pieces
    _same_outputs(tmp_path / "whole", tmp_path / "streamed")
    assert not [p for p in (tmp_path / "streamed").iterdir() if p.name.startswith(".tensorpipe-staging")]


HAND = "right"


@pytest.mark.parametrize("lifting,model", [("itp", "scaled_prior"), ("itp", "per_bone"), ("naive", "scaled_prior"),
                                           ("fit", "scaled_prior")])
def test_lifting_in_small_blocks_writes_the_same_files(tmp_path, session_dir, lifting, model):
    """The lifting's per-frame work (the person estimate's first pass, ITP, the fit's ITP start)
    runs batch_frames frames at a time, the inputs converted block by block: 4-frame blocks write
    the files one block of the whole session writes."""
    from dataclasses import replace

    cfg = load_processing_config(overrides={"itp": {"bone_length_model": model}})
    one = pipeline.run_process(session_dir, tmp_path / "one", lifting=lifting, config=cfg, keep_arrays=False)
    small = pipeline.run_process(session_dir, tmp_path / "small", lifting=lifting, config=replace(cfg, batch_frames=4),
                                 keep_arrays=False)
    assert one.metadata["counts"]["frames"] > 4 * 4
    for meta in (one.metadata, small.metadata):
        meta["settings"].pop("batch_frames")
    assert one.metadata["bone_lengths"] == small.metadata["bone_lengths"]
    for name in ("trajectory_left.csv", "trajectory_right.csv"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "small" / name).read_bytes(), name
    import zipfile

    with zipfile.ZipFile(tmp_path / "one" / "keypoints3d.npz") as a, zipfile.ZipFile(tmp_path / "small" / "keypoints3d.npz") as b:
        assert a.namelist() == b.namelist()
        for member in a.namelist():
            assert a.read(member) == b.read(member), member


@pytest.mark.parametrize("method", ["itp", "naive", "fit"])
def test_lift_measured_on_float32_views_equals_the_converted_inputs(method, dtype, device):
    """The pipeline hands the lifting views of its float32 keypoints and a working dtype; the
    blocks are converted on the way: the result is the one of whole converted inputs."""
    from dataclasses import replace

    from handtraj.kernels.camera import PinholeCamera
    from handtraj.tensorpipe.process.lifting import lift_measured

    from .synthetic import random_lifting_inputs

    frames = 40
    keypoints, measured = random_lifting_inputs(frames, dtype)
    measured = measured.to(device)
    # (a few fit iterations: the equality is what is tested, not the fit)
    cfg = replace(load_processing_config(overrides={"lifting": {"method": method}, "fit": {"iterations": 6}}),
                  batch_frames=7)
    camera = PinholeCamera.thesis_kinect_v2()
    t = np.arange(frames) / 15.0
    views = lift_measured(keypoints[..., :2], measured, keypoints[..., 2], camera, cfg, t, dtype=dtype, device=device)
    whole = lift_measured(keypoints[..., :2].to(device=device, dtype=dtype), measured,
                          keypoints[..., 2].to(device=device, dtype=dtype), camera, cfg, t)
    assert views.points.dtype == dtype and views.points.device.type == torch.device(device).type
    for name in ("points", "valid", "source", "sigma_m", "bone_lengths", "bone_length_samples"):
        torch.testing.assert_close(getattr(views, name), getattr(whole, name), rtol=0, atol=0, equal_nan=True, msg=name)
    assert views.bone_length_scale == whole.bone_length_scale
