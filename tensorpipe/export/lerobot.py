"""Episodes as a LeRobot dataset (``codebase_version`` v3.0, the layout ``lerobot.datasets.LeRobotDataset`` loads).

Layout (one parquet and one MP4 per episode; LeRobot also reads files holding several)::

    DATASET/meta/info.json                      codebase_version, fps, features (dtype, shape, names), paths
    DATASET/meta/stats.json                     per feature min, max, mean, std, count, q01..q99
    DATASET/meta/tasks.parquet                  task strings (pandas index) -> task_index
    DATASET/meta/episodes/chunk-000/file-000.parquet   per episode: length, tasks, data and video file
                                                indices, frame range, video time range, stats/...
    DATASET/meta/handtraj.json                  ours: units, frame of reference, sources, skipped sessions
    DATASET/data/chunk-CCC/file-FFF.parquet     one row per step
    DATASET/videos/observation.images.rgb/chunk-CCC/file-FFF.mp4   registered RGB, H.264 yuv420p

Features (``N`` steps; :mod:`.episodes` defines the vectors): ``observation.state`` (16,),
``observation.state_mask`` (16,) bool, ``action`` (16 or 30,), ``action_mask`` bool, ``observation.grasp``
(2,) 0/1 NaN missing, ``observation.session_time`` float64 s on the session clock,
``observation.image_frame`` int64 session position of the image (-1 none), ``observation.images.rgb``
video, and LeRobot's own ``timestamp`` (``frame_index / fps``, float32), ``frame_index``,
``episode_index``, ``index``, ``task_index``. Missing values are NaN, with the masks; the statistics
are over the values the masks keep (a column never observed gets mean 0, std 1, min = max = 0 so a
normaliser stays finite; meta/handtraj.json lists such columns).

``observation.session_time`` is float64 in the parquet; LeRobot's torch transform hands scalar
columns out as float32, so map a step back to its CSV row by ``frame_index`` (CSV row =
``csv_first_row + frame_index * csv_step``, both in meta/handtraj.json) or read the parquet directly.

Depth is not exported here: LeRobot stores images only as lossy video; use ``--format hdf5
--depth`` for depth.
"""

from __future__ import annotations

import json
import logging
from fractions import Fraction
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from handtraj.tensorpipe import __version__
from handtraj.tensorpipe.session import FrameError, Session

from .episodes import Episode, HAND_FIELDS, joint_names, state_names, state_units, with_readable_session
from .target import ExportError, check_target, export_record, is_export_record, staged

log = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
VIDEO_KEY = "observation.images.rgb"
RECORD_PATH = "meta/handtraj.json"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
#: H.264 keyframe every 2 frames and CRF 23: LeRobot decodes by seeking, short GOPs keep that cheap
VIDEO_OPTIONS = {"g": "2", "crf": "23", "preset": "veryfast"}
DEFAULT_TASK = "human hand demonstration"


def is_lerobot_export(path: Path) -> bool:
    record = path / RECORD_PATH
    return path.is_dir() and record.is_file() and is_export_record(record.read_text(encoding="utf-8"))


def _chunk_file(index: int) -> dict[str, int]:
    return {"chunk_index": index // CHUNKS_SIZE, "file_index": index % CHUNKS_SIZE}


def _action_names(width: int) -> list[str]:
    return state_names() + (joint_names() if width > len(state_names()) else [])


def _action_units(width: int) -> list[str]:
    return state_units() + (["rad"] * 14 if width > len(state_names()) else [])


def features(episodes: Sequence[Episode], dtype: str, video: tuple[int, int] | None, fps: int) -> dict:
    """The ``info.json["features"]`` of these episodes (all share one layout)."""
    width = episodes[0].action.shape[1]
    names, action_names = state_names(), _action_names(width)
    result = {
        "observation.state": {"dtype": dtype, "shape": [len(names)], "names": names, "units": state_units()},
        "observation.state_mask": {"dtype": "bool", "shape": [len(names)], "names": names},
        "action": {"dtype": dtype, "shape": [width], "names": action_names, "units": _action_units(width)},
        "action_mask": {"dtype": "bool", "shape": [width], "names": action_names},
        "observation.grasp": {"dtype": "float32", "shape": [2], "names": ["left.grasp", "right.grasp"], "units": ["1", "1"]},
        "observation.session_time": {"dtype": "float64", "shape": [1], "names": None, "units": ["s"]},
        "observation.image_frame": {"dtype": "int64", "shape": [1], "names": None},
    }
    if video is not None:
        height, width_px = video
        result[VIDEO_KEY] = {
            "dtype": "video", "shape": [height, width_px, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": height, "video.width": width_px, "video.codec": "h264",
                     "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                     "video.channels": 3, "has_audio": False},
        }
    result.update({
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    })
    return result


def _vector_column(values: np.ndarray, dtype) -> pa.FixedSizeListArray:
    values = np.ascontiguousarray(values, dtype=dtype)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _statistics(values: np.ndarray, mask: np.ndarray | None = None) -> tuple[dict[str, list], list[int]]:
    """LeRobot-style stats of ``(N, D)`` values over the entries ``mask`` keeps; and the never-seen columns."""
    values = np.asarray(values, dtype=np.float64).reshape(values.shape[0], -1)
    if mask is not None:
        values = np.where(mask.reshape(values.shape), values, np.nan)
    unseen = np.flatnonzero(~np.isfinite(values).any(axis=0))
    filled = values.copy()
    filled[:, unseen] = 0.0
    stats = {
        "min": np.nanmin(filled, axis=0), "max": np.nanmax(filled, axis=0),
        "mean": np.nanmean(filled, axis=0), "std": np.nanstd(filled, axis=0),
    }
    stats["std"][unseen] = 1.0
    for q in QUANTILES:
        stats[f"q{int(round(q * 100)):02d}"] = np.nanquantile(filled, q, axis=0)
    out = {k: v.tolist() for k, v in stats.items()}
    out["count"] = [int(values.shape[0])]
    return out, unseen.tolist()


def _read_frames(episode: Episode) -> tuple[dict[int, np.ndarray], list[str]]:
    """RGB ``(H, W, 3)`` uint8 of every session frame the episode uses, decoded once each."""
    session = Session.open(episode.session_dir)
    frames, problems = {}, []
    for position in np.unique(episode.image_positions):
        try:
            frames[int(position)] = np.ascontiguousarray(session.rgb(int(position))[:, :, ::-1])
        except FrameError as exc:
            problems.append(str(exc))
    return frames, problems


def _encode_video(path: Path, images: list[np.ndarray], fps: int) -> None:
    """Encode ``(H, W, 3)`` RGB uint8 frames as H.264 MP4, frame ``k`` at ``k / fps`` s exactly."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = images[0].shape[:2]
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps, 1), options=dict(VIDEO_OPTIONS))
        stream.width, stream.height, stream.pix_fmt = width - width % 2, height - height % 2, "yuv420p"
        stream.time_base = Fraction(1, fps)
        for k, image in enumerate(images):
            frame = av.VideoFrame.from_ndarray(image[: stream.height, : stream.width], format="rgb24")
            frame.pts = k
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _tasks_table(task: str) -> pa.Table:
    """meta/tasks.parquet as pandas writes it: the task string is the (unnamed) index."""
    table = pa.table({"task_index": pa.array([0], pa.int64()), "__index_level_0__": pa.array([task], pa.string())})
    pandas_metadata = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_metadata).encode()})


def write_lerobot(
    episodes: Sequence[Episode],
    out: str | Path,
    *,
    task: str = DEFAULT_TASK,
    dtype: str = "float32",
    video: bool = True,
    force: bool = False,
    skipped: Sequence[str] = (),
) -> dict:
    """Write ``episodes`` as a LeRobot v3.0 dataset at ``out``; returns meta/handtraj.json's content.

    Args:
        dtype: ``float32`` (what LeRobot policies take; the CSV values rounded once) or ``float64``
            (the CSV values bit for bit) for state and action.
        video: encode the registered RGB (episodes without a readable session are then skipped).
        force: replace an earlier export at ``out`` (never anything else).
        skipped: reasons for sessions already left out, recorded in meta/handtraj.json.

    Raises:
        ExportError: nothing to export, or the target is not ours to replace.
    """
    if dtype not in ("float32", "float64"):
        raise ExportError(f"dtype must be float32 or float64, got {dtype!r}")
    out = Path(out)
    skipped = list(skipped)
    if video:
        episodes = with_readable_session(episodes, skipped, "its session (images) cannot be read; export with --no-video")
    if not episodes:
        raise ExportError("no session to export: " + ("; ".join(skipped) or "none given"))
    check_target(out, force, is_lerobot_export, [p for e in episodes for p in (e.out_dir, e.session_dir) if p])
    fps = episodes[0].fps
    numpy_dtype = np.dtype(dtype)

    with staged(out) as root:
        root.mkdir(parents=True)
        episode_rows, all_state, all_state_mask, all_action, all_action_mask = [], [], [], [], []
        video_shape, video_sums, unseen_report, problems = None, [], {}, []
        offset = 0
        for number, episode in enumerate(episodes):
            steps = len(episode)
            frame_index = np.arange(steps, dtype=np.int64)
            image_frame = episode.image_positions.copy()
            row: dict = {}
            if video:
                frames, frame_problems = _read_frames(episode)
                problems.extend(frame_problems)
                shape = next(iter(frames.values())).shape if frames else None
                if shape is None:
                    raise ExportError(f"{episode.session_dir}: no readable RGB frame")
                video_shape = video_shape or shape[:2]
                if shape[:2] != tuple(video_shape):
                    raise ExportError(f"{episode.session_dir}: images {shape[:2]} differ from the first episode's "
                                      f"{tuple(video_shape)}")
                blank = np.zeros(shape, np.uint8)
                image_frame = np.where(np.isin(image_frame, list(frames)), image_frame, -1)
                images = [frames.get(int(p), blank) for p in image_frame]
                relative = VIDEO_PATH.format(video_key=VIDEO_KEY, **_chunk_file(number))
                _encode_video(root / relative, images, fps)
                # every 8th pixel of every frame used: enough for per-channel statistics
                video_sums.append(np.stack(list(frames.values()))[:, ::8, ::8].astype(np.float64) / 255.0)
                row.update({f"videos/{VIDEO_KEY}/chunk_index": number // CHUNKS_SIZE,
                            f"videos/{VIDEO_KEY}/file_index": number % CHUNKS_SIZE,
                            f"videos/{VIDEO_KEY}/from_timestamp": 0.0,
                            f"videos/{VIDEO_KEY}/to_timestamp": steps / fps})
            columns = {
                "observation.state": _vector_column(episode.state, numpy_dtype),
                "observation.state_mask": _vector_column(episode.state_mask, bool),
                "action": _vector_column(episode.action, numpy_dtype),
                "action_mask": _vector_column(episode.action_mask, bool),
                "observation.grasp": _vector_column(episode.grasp, np.float32),
                "observation.session_time": pa.array(episode.t, pa.float64()),
                "observation.image_frame": pa.array(image_frame, pa.int64()),
                "timestamp": pa.array((frame_index / fps).astype(np.float32), pa.float32()),
                "frame_index": pa.array(frame_index, pa.int64()),
                "episode_index": pa.array(np.full(steps, number, np.int64), pa.int64()),
                "index": pa.array(np.arange(offset, offset + steps, dtype=np.int64), pa.int64()),
                "task_index": pa.array(np.zeros(steps, np.int64), pa.int64()),
            }
            relative = DATA_PATH.format(**_chunk_file(number))
            (root / relative).parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(columns), root / relative, compression="snappy")
            stats = {}
            for key, values, mask in (
                ("observation.state", episode.state, episode.state_mask),
                ("action", episode.action, episode.action_mask),
            ):
                stats[key], unseen = _statistics(values, mask)
                if unseen:
                    names = state_names() if key == "observation.state" else _action_names(values.shape[1])
                    unseen_report.setdefault(key, set()).update(names[i] for i in unseen)
            row.update({
                "episode_index": number, "tasks": [task], "length": steps,
                "data/chunk_index": number // CHUNKS_SIZE, "data/file_index": number % CHUNKS_SIZE,
                "dataset_from_index": offset, "dataset_to_index": offset + steps,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "handtraj/out_dir": str(episode.out_dir), "handtraj/session": str(episode.session_dir or ""),
            })
            for key, values in stats.items():
                for stat, value in values.items():
                    row[f"stats/{key}/{stat}"] = value
            episode_rows.append(row)
            all_state.append(episode.state), all_state_mask.append(episode.state_mask)
            all_action.append(episode.action), all_action_mask.append(episode.action_mask)
            offset += steps

        feature_table = features(episodes, dtype, tuple(video_shape) if video else None, fps)
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": None,
            "total_episodes": len(episodes), "total_frames": offset, "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
            "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if video else None,
            "features": feature_table,
        }
        stats = _dataset_statistics(all_state, all_state_mask, all_action, all_action_mask, episodes, offset, fps,
                                    video_sums)
        meta = root / "meta"
        meta.mkdir(exist_ok=True)
        (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n", encoding="utf-8")
        (meta / "stats.json").write_text(json.dumps(stats, indent=4, allow_nan=False) + "\n", encoding="utf-8")
        pq.write_table(_tasks_table(task), meta / "tasks.parquet")
        (root / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(episode_rows), root / EPISODES_PATH)
        record = export_record(
            software_version=__version__, format="lerobot", codebase_version=CODEBASE_VERSION, fps=fps, dtype=dtype,
            frame={e.name: e.frame_metadata for e in episodes},
            state={"names": state_names(), "units": state_units(), "per_hand": list(HAND_FIELDS)},
            action={"names": feature_table["action"]["names"], "units": feature_table["action"]["units"],
                    "convention": "action[k] = state (and joint targets) of step k + 1; the last step holds"},
            missing="NaN in observation.state / action where the masks are False",
            never_observed={k: sorted(v) for k, v in unseen_report.items()},
            episodes=[{"episode_index": i, "out_dir": str(e.out_dir), "session": str(e.session_dir or ""),
                       "steps": len(e), "csv_first_row": e.first_row, "csv_step": e.step,
                       "has_aperture": e.has_aperture, "has_joints": e.has_joints, "notes": e.notes}
                      for i, e in enumerate(episodes)],
            skipped=skipped, image_problems=problems,
        )
        (root / RECORD_PATH).write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    log.info("wrote %s: %d episodes, %d frames", out, len(episodes), offset)
    return record


def _dataset_statistics(states, state_masks, actions, action_masks, episodes, total, fps, video_frames) -> dict:
    stats = {
        "observation.state": _statistics(np.concatenate(states), np.concatenate(state_masks))[0],
        "action": _statistics(np.concatenate(actions), np.concatenate(action_masks))[0],
        "observation.state_mask": _statistics(np.concatenate(state_masks).astype(np.float64))[0],
        "action_mask": _statistics(np.concatenate(action_masks).astype(np.float64))[0],
        "observation.grasp": _statistics(np.concatenate([e.grasp for e in episodes]))[0],
        "observation.session_time": _statistics(np.concatenate([e.t for e in episodes])[:, None])[0],
        "timestamp": _statistics(np.concatenate([np.arange(len(e)) / fps for e in episodes])[:, None])[0],
        "frame_index": _statistics(np.concatenate([np.arange(len(e)) for e in episodes])[:, None])[0],
        "episode_index": _statistics(np.concatenate([np.full(len(e), i) for i, e in enumerate(episodes)])[:, None])[0],
        "index": _statistics(np.arange(total)[:, None].astype(np.float64))[0],
        "task_index": _statistics(np.zeros((total, 1)))[0],
    }
    if video_frames:
        pixels = np.concatenate([frames.reshape(-1, 3) for frames in video_frames])
        channel = _statistics(pixels)[0]
        # LeRobot keeps image statistics per channel as (3, 1, 1), in [0, 1]
        stats[VIDEO_KEY] = {k: (v if k == "count" else [[[x]] for x in v]) for k, v in channel.items()}
    return stats
