"""Episodes as one HDF5 file in robomimic's layout.

::

    /data                       attrs: total (steps over all demos), env_args (JSON: env_name, type,
                                env_kwargs with the frame, fps, units), handtraj_export (JSON record)
    /data/demo_N                attrs: num_samples, session, out_dir, frame (JSON), fps
    /data/demo_N/obs/<hand>_pos         (N, 3)  metres        NaN where <hand>_valid is False
    /data/demo_N/obs/<hand>_quat        (N, 4)  w, x, y, z    unit quaternion (robomimic's own are x, y, z, w)
    /data/demo_N/obs/<hand>_rpy         (N, 3)  rad           thesis eq. 3.6
    /data/demo_N/obs/<hand>_aperture    (N, 1)  metres        NaN where <hand>_aperture_valid is False
    /data/demo_N/obs/<hand>_grasp       (N, 1)  0/1, NaN missing
    /data/demo_N/obs/<hand>_valid, <hand>_aperture_valid   (N,) bool
    /data/demo_N/obs/t                  (N,)    s on the session clock
    /data/demo_N/obs/rgb                (N, H, W, 3) uint8    with --images (registered RGB)
    /data/demo_N/obs/depth              (N, H, W, 1) float32 m, 0 invalid   with --depth
    /data/demo_N/actions        (N, 16 | 30)  attrs names, units, convention (action[k] = step k + 1)
    /data/demo_N/action_mask    (N, 16 | 30)  bool
    /data/demo_N/dones          (N,) uint8, 1 at the last step
    /data/demo_N/rewards        (N,) float32, zeros: demonstrations carry no reward (attrs say so)
    /mask/train                 demo names (robomimic filter key)
    /stats/<name>/{mean,std,min,max,count}  normalisation statistics over the masked-in values

Every dataset has ``unit`` and ``frame`` attributes where they apply.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.tensorpipe import __version__
from handtraj.tensorpipe.session import FrameError, Session

from .episodes import Episode, HAND_FIELDS, joint_names, nan_statistics, state_names, state_units, with_readable_session
from .target import ExportError, check_target, export_record, is_export_record, staged

ENV_NAME = "handtraj_human_demonstration"


def is_hdf5_export(path: Path) -> bool:
    import h5py

    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as handle:
            return is_export_record(handle.attrs.get("handtraj_export"))
    except OSError:
        return False


def _dataset(group, name: str, data: np.ndarray, unit: str | None = None, frame: str | None = None, **kwargs):
    dataset = group.create_dataset(name, data=data, **kwargs)
    if unit is not None:
        dataset.attrs["unit"] = unit
    if frame is not None:
        dataset.attrs["frame"] = frame
    return dataset


def write_hdf5(
    episodes: Sequence[Episode],
    out: str | Path,
    *,
    dtype: str = "float64",
    images: bool = False,
    depth: bool = False,
    force: bool = False,
    skipped: Sequence[str] = (),
) -> dict:
    """Write ``episodes`` into one robomimic-style HDF5 file; returns the export record.

    Args:
        dtype: of poses, apertures and actions (float64 keeps the CSV values bit for bit).
        images / depth: add ``obs/rgb`` / ``obs/depth`` (the session frame nearest each step).
        force: replace an earlier export at ``out`` (never anything else).

    Raises:
        ExportError: nothing to export, or the target is not ours to replace.
    """
    import h5py

    out = Path(out)
    skipped = list(skipped)
    if images or depth:
        episodes = with_readable_session(episodes, skipped, "its session cannot be read; export without --images/--depth")
    if not episodes:
        raise ExportError("no session to export: " + ("; ".join(skipped) or "none given"))
    check_target(out, force, is_hdf5_export, [p for e in episodes for p in (e.out_dir, e.session_dir) if p])
    fps = episodes[0].fps
    width = episodes[0].action.shape[1]
    action_names = state_names() + (joint_names() if width > len(state_names()) else [])
    action_units = state_units() + (["rad"] * 14 if width > len(state_names()) else [])
    record = export_record(
        software_version=__version__, format="hdf5", layout="robomimic", fps=fps, dtype=dtype,
        episodes=[{"demo": f"demo_{i}", "out_dir": str(e.out_dir), "session": str(e.session_dir or ""),
                   "steps": len(e), "csv_first_row": e.first_row, "csv_step": e.step,
                       "has_aperture": e.has_aperture, "has_joints": e.has_joints, "notes": e.notes}
                  for i, e in enumerate(episodes)],
        skipped=skipped,
    )
    env_args = {
        "env_name": ENV_NAME, "type": None,
        "env_kwargs": {"frames": {e.name: e.frame for e in episodes}, "fps": fps,
                       "action_names": action_names, "action_units": action_units,
                       "quaternion_order": "wxyz"},
    }
    with staged(out) as path, h5py.File(path, "w") as handle:
        handle.attrs["handtraj_export"] = json.dumps(record)
        data = handle.create_group("data")
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["total"] = int(sum(len(e) for e in episodes))
        data.attrs["handtraj_export"] = json.dumps(record)
        names = []
        for number, episode in enumerate(episodes):
            name = f"demo_{number}"
            names.append(name)
            demo = data.create_group(name)
            demo.attrs.update({"num_samples": len(episode), "session": str(episode.session_dir or ""),
                               "out_dir": str(episode.out_dir), "frame": json.dumps(episode.frame_metadata),
                               "fps": fps})
            _write_obs(demo.create_group("obs"), episode, dtype, images, depth)
            actions = _dataset(demo, "actions", episode.action.astype(dtype))
            actions.attrs.update({"names": json.dumps(action_names), "units": json.dumps(action_units),
                                  "frame": episode.frame,
                                  "convention": "action[k] = the state (and joint targets) of step k + 1; "
                                                "the last step holds; NaN where action_mask is False"})
            _dataset(demo, "action_mask", episode.action_mask)
            dones = np.zeros(len(episode), np.uint8)
            dones[-1] = 1
            _dataset(demo, "dones", dones)
            rewards = _dataset(demo, "rewards", np.zeros(len(episode), np.float32))
            rewards.attrs["note"] = "demonstrations carry no reward signal; zeros for robomimic's loader"
        handle.create_group("mask").create_dataset("train", data=np.array(names, dtype="S"))
        _write_stats(handle.create_group("stats"), episodes)
    return record


def _write_obs(obs, episode: Episode, dtype: str, images: bool, depth: bool) -> None:
    per_hand = episode.state.reshape(len(episode), 2, len(HAND_FIELDS))
    mask = episode.state_mask.reshape(len(episode), 2, len(HAND_FIELDS))
    frame = episode.frame
    for h, hand in enumerate(HAND_NAMES):
        _dataset(obs, f"{hand}_pos", per_hand[:, h, 0:3].astype(dtype), "m", frame)
        _dataset(obs, f"{hand}_quat", per_hand[:, h, 3:7].astype(dtype), "1 (w, x, y, z)", frame)
        _dataset(obs, f"{hand}_rpy", episode.rpy[:, h].astype(dtype), "rad (R = Rz(yaw) Ry(pitch) Rx(roll))", frame)
        _dataset(obs, f"{hand}_aperture", per_hand[:, h, 7:8].astype(dtype), "m")
        _dataset(obs, f"{hand}_grasp", episode.grasp[:, h, None].astype(np.float32), "0/1")
        _dataset(obs, f"{hand}_valid", mask[:, h, 0])
        _dataset(obs, f"{hand}_aperture_valid", mask[:, h, 7])
    _dataset(obs, "t", episode.t, "s")
    if not (images or depth):
        return

    session = Session.open(episode.session_dir)
    camera = session.camera
    height, width = int(camera.height), int(camera.width)
    unique, inverse = np.unique(episode.image_positions, return_inverse=True)
    streams = []
    if images:
        streams.append(("rgb", 3, np.uint8, "uint8 RGB, registered to the depth grid; zeros where the frame is unreadable",
                        lambda position: session.rgb(position)[:, :, ::-1]))
    if depth:
        streams.append(("depth", 1, np.float32, "m (z), 0 where invalid or unreadable",
                        lambda position: session.depth(position)[:, :, None]))
    for name, channels, dtype, unit, read in streams:
        dataset = obs.create_dataset(name, shape=(len(episode), height, width, channels), dtype=dtype,
                                     chunks=(1, height, width, channels), compression="lzf")
        dataset.attrs["unit"] = unit
        for k, position in enumerate(unique):  # each session frame read once, written to every step that shows it
            try:
                values = read(int(position))
            except FrameError:
                continue
            for row in np.flatnonzero(inverse == k):
                dataset[row] = values

def _write_stats(group, episodes: Sequence[Episode]) -> None:
    state = np.concatenate([e.state for e in episodes])
    state_mask = np.concatenate([e.state_mask for e in episodes])
    action = np.concatenate([e.action for e in episodes])
    action_mask = np.concatenate([e.action_mask for e in episodes])
    for name, values, mask in (("state", state, state_mask), ("actions", action, action_mask)):
        stats = nan_statistics(values, mask)
        sub = group.create_group(name)
        for key, value in stats.items():
            sub.create_dataset(key, data=np.asarray(value, dtype=np.float64))
        sub.attrs["note"] = "over the values the masks keep; NaN for a column never observed"
