"""`tensorpipe export`: LeRobot v3.0 and robomimic-style HDF5, read back against the CSVs they came from."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.tensorpipe.cli import main
from handtraj.tensorpipe.export.episodes import load_episode, load_episodes, state_names
from handtraj.tensorpipe.export.target import ExportError
from handtraj.tensorpipe.process.outputs import read_trajectory_csv, trajectory_path

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")
h5py = pytest.importorskip("h5py")


def _csv_state(out_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``t (N,)``, ``state (N, 16)`` and its mask straight from the CSVs (the reference)."""
    hands = [read_trajectory_csv(trajectory_path(out_dir, hand)) for hand in HAND_NAMES]
    state = np.concatenate([np.c_[h.position, h.quaternion, h.aperture] for h in hands], axis=1)
    mask = np.concatenate([np.c_[np.repeat(h.valid[:, None], 7, 1), np.isfinite(h.aperture)] for h in hands], 1)
    return hands[0].t, state, mask


def _rows_of(t_export: np.ndarray, t_csv: np.ndarray) -> np.ndarray:
    rows = np.searchsorted(t_csv, t_export)
    assert np.array_equal(t_csv[rows], t_export), "every exported step is a CSV sample"
    return rows


def _column(table, name: str) -> np.ndarray:
    column = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(column.type):
        return column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), column.type.list_size)
    return column.to_numpy(zero_copy_only=False)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_lerobot_round_trip_reproduces_every_pose_and_aperture(tmp_path, gripper_out, dtype):
    out, aperture = gripper_out
    target = tmp_path / "dataset"
    assert main(["export", str(out), "--format", "lerobot", "--out", str(target), "--fps", "100",
                 "--dtype", dtype]) == 0
    info = json.loads((target / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 100 and info["total_episodes"] == 1
    assert info["features"]["observation.state"]["names"] == state_names()
    assert info["features"]["observation.state"]["units"][:8] == ["m", "m", "m", "1", "1", "1", "1", "m"]
    data = pq.read_table(target / info["data_path"].format(chunk_index=0, file_index=0))
    t_csv, state_csv, mask_csv = _csv_state(out)
    rows = _rows_of(_column(data, "observation.session_time"), t_csv)
    state, mask = _column(data, "observation.state"), _column(data, "observation.state_mask")
    assert state.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(mask, mask_csv[rows])
    # exact: the CSV value in the stored dtype, NaN exactly where the mask is False
    np.testing.assert_array_equal(state[mask], state_csv[rows][mask].astype(dtype))
    assert np.isnan(state[~mask]).all()
    assert mask[:, 7].any() and not mask[:, 7].all(), "the fixture has apertures, some missing"
    np.testing.assert_array_equal(state[:, 7][mask[:, 7]], aperture["left"][rows][mask[:, 7]].astype(dtype))
    action, action_mask = _column(data, "action"), _column(data, "action_mask")
    np.testing.assert_array_equal(action[:-1][action_mask[:-1]], state[1:][mask[1:]])
    np.testing.assert_array_equal(_column(data, "frame_index"), np.arange(len(rows)))
    np.testing.assert_allclose(_column(data, "timestamp"), np.arange(len(rows)) / 100, atol=1e-6)

    episodes = pq.read_table(target / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert episodes[0]["length"] == len(rows) and episodes[0]["dataset_to_index"] == len(rows)
    assert episodes[0]["tasks"] == ["human hand demonstration"]
    tasks = pq.read_table(target / "meta" / "tasks.parquet")
    assert tasks.column("task_index").to_pylist() == [0]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    stats = json.loads((target / "meta" / "stats.json").read_text())
    assert np.isfinite(np.array(stats["observation.state"]["mean"], dtype=float)).all()
    np.testing.assert_allclose(stats["observation.state"]["mean"][0], state_csv[rows][mask[:, 0], 0].mean(), rtol=1e-6)

    video = target / info["video_path"].format(video_key="observation.images.rgb", chunk_index=0, file_index=0)
    with av.open(str(video)) as container:
        times = [float(frame.pts * frame.time_base) for frame in container.decode(video=0)]
    np.testing.assert_allclose(times, np.arange(len(rows)) / 100, atol=1e-9)
    assert info["features"]["observation.images.rgb"]["info"]["video.fps"] == 100
    record = json.loads((target / "meta" / "handtraj.json").read_text())
    assert record["episodes"][0]["has_aperture"] and record["tool"] == "tensorpipe export"
    first, step = record["episodes"][0]["csv_first_row"], record["episodes"][0]["csv_step"]
    np.testing.assert_array_equal(rows, first + step * np.arange(len(rows)))


def test_lerobot_dataset_loads_the_export(tmp_path, gripper_out):
    """With the `lerobot` package installed, its LeRobotDataset reads the export (not installable
    beside torch 2.13 from the registry today: lerobot 0.4.4 requires torch < 2.11)."""
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    out, _ = gripper_out
    target = tmp_path / "dataset"
    assert main(["export", str(out), "--format", "lerobot", "--out", str(target), "--fps", "100"]) == 0
    dataset = lerobot_dataset.LeRobotDataset("local/handtraj", root=target)
    t_csv, state_csv, mask_csv = _csv_state(out)
    rows = _rows_of(load_episode(out, fps=100).t, t_csv)
    assert dataset.fps == 100 and dataset.num_episodes == 1 and dataset.num_frames == len(rows)
    assert dataset.meta.get_task_index("human hand demonstration") == 0
    for i in range(len(rows)):
        row = dataset.hf_dataset[i]  # through LeRobot's features and its torch transform
        mask = row["observation.state_mask"].numpy()
        assert int(row["frame_index"]) == i
        np.testing.assert_array_equal(mask, mask_csv[rows[i]])
        np.testing.assert_array_equal(row["observation.state"].numpy()[mask], state_csv[rows[i]][mask].astype(np.float32))


def test_hdf5_round_trip_robomimic_layout(tmp_path, gripper_out):
    out, aperture = gripper_out
    target = tmp_path / "demos.hdf5"
    assert main(["export", str(out), "--format", "hdf5", "--out", str(target), "--fps", "100", "--images"]) == 0
    t_csv, state_csv, mask_csv = _csv_state(out)
    with h5py.File(target, "r") as handle:
        data = handle["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_kwargs"]["fps"] == 100 and env_args["env_kwargs"]["quaternion_order"] == "wxyz"
        demo = data["demo_0"]
        assert data.attrs["total"] == demo.attrs["num_samples"] == demo["actions"].shape[0]
        rows = _rows_of(demo["obs/t"][()], t_csv)
        for h, hand in enumerate(HAND_NAMES):
            obs = demo["obs"]
            valid = obs[f"{hand}_valid"][()]
            np.testing.assert_array_equal(valid, mask_csv[rows, 8 * h])
            np.testing.assert_array_equal(obs[f"{hand}_pos"][()][valid], state_csv[rows][valid, 8 * h:8 * h + 3])
            np.testing.assert_array_equal(obs[f"{hand}_quat"][()][valid], state_csv[rows][valid, 8 * h + 3:8 * h + 7])
            seen = obs[f"{hand}_aperture_valid"][()]
            np.testing.assert_array_equal(obs[f"{hand}_aperture"][()][seen, 0], aperture[hand][rows][seen])
            assert obs[f"{hand}_pos"].attrs["unit"] == "m" and obs[f"{hand}_pos"].attrs["frame"] == "camera"
        assert demo["obs/rgb"].shape == (len(rows), 424, 512, 3) or demo["obs/rgb"].shape[0] == len(rows)
        assert demo["dones"][-1] == 1 and json.loads(demo["actions"].attrs["names"]) == state_names()
        assert [n.decode() for n in handle["mask/train"][()]] == ["demo_0"]
        assert np.isfinite(handle["stats/state/mean"][()][:3]).all()


def test_csv_without_gripper_columns_gives_masked_aperture(tmp_path, processed_out):
    episode = load_episode(processed_out, fps=100)
    assert not episode.has_aperture and any("aperture" in note for note in episode.notes)
    assert np.isnan(episode.state[:, 7]).all() and not episode.state_mask[:, [7, 15]].any()
    target = tmp_path / "dataset"
    assert main(["export", str(processed_out), "--format", "lerobot", "--out", str(target), "--no-video"]) == 0
    record = json.loads((target / "meta" / "handtraj.json").read_text())
    assert "left.aperture" in record["never_observed"]["observation.state"]
    stats = json.loads((target / "meta" / "stats.json").read_text())
    assert stats["observation.state"]["std"][7] == 1.0, "a never-observed column normalises as identity"


def test_robot_joint_targets_join_the_action(tmp_path, processed_out):
    from handtraj.tensorpipe.robot.export import write_joint_csv

    out = tmp_path / "out"
    shutil.copytree(processed_out, out)
    t = read_trajectory_csv(trajectory_path(out, "left")).t
    q = np.linspace(-1, 1, 7)[None, :] + 0.001 * np.arange(len(t))[:, None]
    (out / "robot").mkdir()
    write_joint_csv(out / "robot" / "joints_left.csv", t[::2], q[::2])  # as `tensorpipe robot` writes it
    episode = load_episode(out, fps=100)
    assert episode.has_joints and episode.action.shape[1] == 30
    rows = _rows_of(episode.t, t)
    following = np.minimum(np.arange(len(rows)) + 1, len(rows) - 1)
    expected = np.where((rows[following] % 2 == 0)[:, None], q[rows[following]], np.nan)
    np.testing.assert_allclose(episode.action[:, 16:23], expected, rtol=1e-8, equal_nan=True)
    assert np.isnan(episode.action[:, 23:]).all() and not episode.action_mask[:, 23:].any()


def test_session_without_valid_samples_is_skipped_with_a_reason(tmp_path, processed_out):
    empty = tmp_path / "empty"
    shutil.copytree(processed_out, empty)
    for hand in HAND_NAMES:
        path = trajectory_path(empty, hand)
        lines = path.read_text().splitlines()
        path.write_text("\n".join([lines[0]] + [line.split(",")[0] + "," * 10 + ",0" for line in lines[1:]]) + "\n")
    episodes, skipped = load_episodes([empty, processed_out])
    assert len(episodes) == 1 and len(skipped) == 1 and "no valid sample" in skipped[0] and str(empty) in skipped[0]
    assert main(["export", str(empty), "--format", "hdf5", "--out", str(tmp_path / "x.hdf5")]) == 1
    assert not (tmp_path / "x.hdf5").exists()


def test_export_never_overwrites_what_it_did_not_write(tmp_path, processed_out):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    args = [str(processed_out), "--format", "lerobot", "--no-video", "--out"]
    assert main(["export", *args, str(foreign), "--force"]) == 1
    assert (foreign / "notes.txt").read_text() == "keep me"
    target = tmp_path / "dataset"
    assert main(["export", *args, str(target)]) == 0
    assert main(["export", *args, str(target)]) == 1, "an earlier export needs --force"
    (target / "meta" / "info.json").write_text("{}")
    assert main(["export", *args, str(target), "--force"]) == 0
    assert json.loads((target / "meta" / "info.json").read_text())["codebase_version"] == "v3.0"
    assert main(["export", *args, str(processed_out), "--force"]) == 1, "never onto an input"
    hdf5 = tmp_path / "foreign.hdf5"
    hdf5.write_bytes(b"not ours")
    assert main(["export", str(processed_out), "--format", "hdf5", "--out", str(hdf5), "--force"]) == 1
    assert hdf5.read_bytes() == b"not ours"


def test_export_rate_is_a_divisor_of_the_trajectory_rate(processed_out):
    default = load_episode(processed_out)
    assert default.fps == 10, "highest divisor of 100 Hz not above the 15 Hz camera"
    every = load_episode(processed_out, fps=100)
    np.testing.assert_array_equal(default.t, every.t[::10])
    with pytest.raises(Exception, match="does not divide"):
        load_episode(processed_out, fps=30)
    with pytest.raises(ExportError, match="no session"):
        from handtraj.tensorpipe.export.hdf5 import write_hdf5

        write_hdf5([], "/nonexistent/x.hdf5")


def test_several_sessions_become_consecutive_episodes(tmp_path, gripper_out, processed_out):
    out, _ = gripper_out
    target = tmp_path / "dataset"
    assert main(["export", str(out), str(processed_out), "--format", "lerobot", "--out", str(target)]) == 0
    info = json.loads((target / "meta" / "info.json").read_text())
    episodes = pq.read_table(target / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert info["total_episodes"] == 2 and [e["episode_index"] for e in episodes] == [0, 1]
    assert episodes[1]["dataset_from_index"] == episodes[0]["dataset_to_index"]
    assert episodes[1]["dataset_to_index"] == info["total_frames"]
    second = pq.read_table(target / info["data_path"].format(chunk_index=0, file_index=1))
    np.testing.assert_array_equal(_column(second, "index"),
                                  np.arange(episodes[1]["dataset_from_index"], episodes[1]["dataset_to_index"]))
    assert (_column(second, "episode_index") == 1).all()
    assert (target / info["video_path"].format(video_key="observation.images.rgb", chunk_index=0, file_index=1)).exists()


def test_hdf5_depth_is_the_nearest_session_frame(tmp_path, processed_out):
    from handtraj.tensorpipe.session import Session

    target = tmp_path / "depth.hdf5"
    assert main(["export", str(processed_out), "--format", "hdf5", "--out", str(target), "--depth"]) == 0
    episode = load_episode(processed_out)
    session = Session.open(episode.session_dir)
    with h5py.File(target, "r") as handle:
        depth = handle["data/demo_0/obs/depth"]
        assert depth.shape[0] == len(episode) and depth.attrs["unit"].startswith("m")
        for k in (0, len(episode) // 2, len(episode) - 1):
            position = int(np.argmin(np.abs(session.timestamps - episode.t[k])))
            np.testing.assert_array_equal(depth[k][..., 0], session.depth(position))
