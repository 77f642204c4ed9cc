"""Our processing outputs as the evaluation reads them: ``trajectory_<hand>.csv`` (+ ``metadata.json``).

Format (docs/architecture.md, "Processing outputs")::

    t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid
    seconds, metres, unit quaternion w first, radians (thesis eq. 3.6), 0/1

The writer is used for the leather-surface orientation, which is offered as an alternative
orientation trajectory in exactly this format.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from handtraj.kernels.orientation import quaternion_to_rotation, rotation_to_quaternion, rotation_to_rpy
from handtraj.tensorpipe.process.outputs import read_trajectory_csv, write_trajectory_csv

HANDS = ("left", "right")


class TrajectoryFormatError(ValueError):
    """A trajectory CSV that cannot be read; the message names the file and line."""


@dataclass
class HandTrajectory:
    """One hand's trajectory.

    Attributes:
        path: file read (or None).
        times: ``(N,)`` float64 seconds.
        positions: ``(N, 3)`` metres, NaN where not valid.
        quaternions_wxyz: ``(N, 4)`` unit quaternions w first, NaN where not valid.
        valid: ``(N,)`` bool.
    """

    path: Path | None
    times: np.ndarray
    positions: np.ndarray
    quaternions_wxyz: np.ndarray
    valid: np.ndarray

    def rotations(self) -> np.ndarray:
        """``(N, 3, 3)`` hand-to-frame rotation matrices, NaN where not valid."""
        return quaternion_to_rotation(torch.from_numpy(self.quaternions_wxyz)).numpy()


def read_trajectory(path: str | Path) -> HandTrajectory:
    """Read ``trajectory_<hand>.csv`` with the process stage's reader
    (:func:`handtraj.tensorpipe.process.outputs.read_trajectory_csv`).

    Rows flagged ``valid=0`` keep their time but are masked (NaN).

    Raises:
        OutputError (a ValueError): missing file, wrong header, malformed row (file, line).
    """
    table = read_trajectory_csv(path)
    if len(table.t) > 1 and np.any(np.diff(table.t) <= 0):
        bad = int(np.flatnonzero(np.diff(table.t) <= 0)[0]) + 1
        raise TrajectoryFormatError(f"{path}, line {bad + 2}: time {table.t[bad]} does not increase")
    quaternions = table.quaternion / np.linalg.norm(table.quaternion, axis=1, keepdims=True)
    return HandTrajectory(Path(path), table.t, table.position, quaternions, table.valid)


def read_output(out_dir: str | Path) -> tuple[dict[str, HandTrajectory], dict]:
    """All ``trajectory_<hand>.csv`` in a processing output folder and its ``metadata.json`` ({} if absent)."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise FileNotFoundError(f"{out_dir} is not a folder (expected the output of `tensorpipe process`)")
    hands = {hand: read_trajectory(out_dir / f"trajectory_{hand}.csv")
             for hand in HANDS if (out_dir / f"trajectory_{hand}.csv").is_file()}
    if not hands:
        raise FileNotFoundError(f"{out_dir}: no trajectory_left.csv or trajectory_right.csv")
    metadata = {}
    meta_path = out_dir / "metadata.json"
    if meta_path.is_file():
        try:
            metadata = json.loads(meta_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise TrajectoryFormatError(f"{meta_path}: not valid JSON ({exc})") from None
    return hands, metadata


def write_trajectory(path: str | Path, times: np.ndarray, positions: np.ndarray, rotations: np.ndarray,
                     valid: np.ndarray) -> Path:
    """Write a trajectory CSV with the process stage's writer (same format, atomic replace).

    Args:
        times: ``(N,)`` s; positions: ``(N, 3)`` m; rotations: ``(N, 3, 3)``; valid: ``(N,)`` bool.
        Invalid rows keep their time, empty cells and ``valid=0``.
    """
    ok = np.asarray(valid, bool)[:, None, None]
    rot = torch.from_numpy(np.where(ok, rotations, np.nan).astype(np.float64))
    quaternions = rotation_to_quaternion(rot).numpy()
    rpy = rotation_to_rpy(rot).numpy()
    return write_trajectory_csv(path, times, positions, quaternions, rpy, valid)
