"""Reading the processing outputs the robot stage checks (docs/architecture.md, "Processing outputs").

``OUT/trajectory_left.csv`` / ``trajectory_right.csv``: header ``t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid``
(seconds, metres, unit quaternion w first, radians, 0/1), in the frame named by
``OUT/metadata.json`` (``frame``), optionally followed by ``aperture`` (metres, thumb tip to index
tip) and ``grasp`` (0/1), which the exports turn into a gripper joint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.process.outputs import OutputError
from handtraj.tensorpipe.process.outputs import read_trajectory_csv as read_table

HANDS = ("left", "right")
COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "roll", "pitch", "yaw", "valid")
#: optional columns after ``valid``
GRIPPER_COLUMNS = ("aperture", "grasp")


class TrajectoryError(ValueError):
    """A trajectory file that cannot be used; the message names the file and the row."""


@dataclass
class Trajectory:
    """One hand's 6-DoF trajectory.

    Attributes:
        t: ``(N,)`` seconds, float64, strictly increasing.
        position: ``(N, 3)`` metres in ``frame``.
        quaternion: ``(N, 4)`` unit quaternions ``(w, x, y, z)``, hand frame in ``frame``.
        valid: ``(N,)`` bool; rows with ``valid = 0`` or NaN values are not checked.
        frame: name of the frame (``camera`` or a target frame).
        hand: ``left`` or ``right``.
    """

    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    valid: np.ndarray
    frame: str = "camera"
    hand: str = "right"
    bad_rows: list = field(default_factory=list)  # 1-based CSV rows that could not be parsed
    aperture: Optional[np.ndarray] = None  # (N,) metres, thumb tip to index tip (NaN unknown)
    grasp: Optional[np.ndarray] = None  # (N,) 0/1 (NaN unknown)

    def __post_init__(self) -> None:
        n = len(self.t)
        if self.position.shape != (n, 3) or self.quaternion.shape != (n, 4) or self.valid.shape != (n,):
            raise ValueError(
                f"trajectory arrays disagree: t {self.t.shape}, position {self.position.shape}, "
                f"quaternion {self.quaternion.shape}, valid {self.valid.shape}"
            )
        self.valid = self.valid & np.all(np.isfinite(self.position), axis=1) & np.all(np.isfinite(self.quaternion), axis=1)

    def __len__(self) -> int:
        return len(self.t)

    def matrices(self) -> np.ndarray:
        """``(N, 4, 4)`` hand poses in ``frame``; identity rows where the sample is invalid."""
        out = np.tile(np.eye(4), (len(self), 1, 1))
        if self.valid.any():
            wxyz = self.quaternion[self.valid]
            out[self.valid, :3, :3] = Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]).as_matrix()  # scipy: x,y,z,w
            out[self.valid, :3, 3] = self.position[self.valid]
        return out

    @classmethod
    def from_matrices(cls, t, matrices, valid=None, frame: str = "camera", hand: str = "right") -> "Trajectory":
        """From ``(N,)`` seconds and ``(N, 4, 4)`` poses (for tests and synthetic trajectories)."""
        matrices = np.asarray(matrices, dtype=float)
        xyzw = Rotation.from_matrix(matrices[:, :3, :3]).as_quat()
        valid = np.ones(len(matrices), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        return cls(np.asarray(t, dtype=float), matrices[:, :3, 3].copy(), xyzw[:, [3, 0, 1, 2]], valid, frame, hand)


def read_trajectory_csv(path: str | Path, frame: str = "camera", hand: str | None = None) -> Trajectory:
    """Read one ``trajectory_<hand>.csv``.

    Raises:
        TrajectoryError: a header other than the contract's, no readable row, times that do not
            increase or a valid row whose quaternion is not unit length, with
            the file and row (1-based, header = row 1).
    """
    path = Path(path)
    hand = hand or path.stem.replace("trajectory_", "")
    try:
        table = read_table(path, lenient=True)  # bad rows stay out; aperture/grasp read where present
    except OutputError as exc:
        raise TrajectoryError(str(exc)) from None
    t = table.t
    if not np.all(np.diff(t) > 0):
        row = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 3
        raise TrajectoryError(f"{path}: times must increase; row {row} does not")
    quaternion = table.quaternion
    norm = np.linalg.norm(quaternion, axis=1, keepdims=True)
    unit = np.abs(norm[:, 0] - 1.0) < 1e-3
    if np.any(table.valid & ~unit):
        row = int(np.flatnonzero(table.valid & ~unit)[0]) + 2
        raise TrajectoryError(f"{path}: row {row}: quaternion (qw,qx,qy,qz) is not unit length")
    quaternion = np.where(table.valid[:, None], quaternion / np.where(norm > 0, norm, 1.0), np.nan)
    return Trajectory(t, table.position, quaternion, table.valid.copy(), frame, hand, table.bad_rows,
                      getattr(table, "aperture", None), getattr(table, "grasp", None))


def read_processing_output(out_dir: str | Path) -> dict[str, Trajectory]:
    """The trajectories of ``OUT`` that exist, keyed ``left`` / ``right``, in the metadata's frame.

    Raises:
        TrajectoryError: no trajectory file, or a metadata.json that cannot be parsed.
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise TrajectoryError(f"{out_dir}: not a folder (expected the output of `tensorpipe process`)")
    frame = "camera"
    meta_path = out_dir / "metadata.json"
    if meta_path.exists():
        try:
            metadata = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise TrajectoryError(f"{meta_path}: cannot parse: {exc}") from None
        frame = metadata.get("frame", "camera")
        if isinstance(frame, dict):  # {"name": ..., ...} also accepted
            frame = frame.get("name", "camera")
        frame = str(frame)
    trajectories = {}
    for hand in HANDS:
        path = out_dir / f"trajectory_{hand}.csv"
        if path.exists():
            trajectories[hand] = read_trajectory_csv(path, frame, hand)
    if not trajectories:
        raise TrajectoryError(f"{out_dir}: no trajectory_left.csv or trajectory_right.csv")
    return trajectories
