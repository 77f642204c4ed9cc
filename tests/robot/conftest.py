"""Fixtures of the robot tests: small trajectories in the documented processing-output format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("roboticstoolbox", reason="the robot stage needs roboticstoolbox-python")

from handtraj.tensorpipe.robot.config import load_robot_config  # noqa: E402
from handtraj.tensorpipe.process.outputs import POSE_COLUMNS as COLUMNS, Trajectory  # noqa: E402

#: tool pointing down (hand z = camera +y) in front of the default base layout
DOWN = Rotation.from_euler("x", -90, degrees=True)


def gentle_trajectory(n: int = 12, rate_hz: float = 4.0, centre=(0.0, 0.1, 1.2), hand: str = "right",
                      frame: str = "camera") -> Trajectory:
    """A slow 5 cm circle with the gripper pointing down, well inside the iiwa's workspace."""
    t = np.arange(n) / rate_hz
    phase = 2 * np.pi * t / (n / rate_hz)
    matrices = np.tile(np.eye(4), (n, 1, 1))
    matrices[:, :3, 3] = np.c_[centre[0] + 0.05 * np.cos(phase), np.full(n, centre[1]), centre[2] + 0.05 * np.sin(phase)]
    matrices[:, :3, :3] = DOWN.as_matrix()
    return Trajectory.from_matrices(t, matrices, frame=frame, hand=hand)


def write_output_folder(folder: Path, trajectories: dict[str, Trajectory], frame: str = "camera") -> Path:
    """``trajectory_<hand>.csv`` + ``metadata.json`` as `tensorpipe process` writes them."""
    folder.mkdir(parents=True, exist_ok=True)
    for hand, trajectory in trajectories.items():
        rotation = Rotation.from_quat(trajectory.quaternion[:, [1, 2, 3, 0]])
        roll_pitch_yaw = rotation.as_euler("ZYX")[:, ::-1]  # R = Rz(yaw) Ry(pitch) Rx(roll)
        rows = np.c_[trajectory.t, trajectory.position, trajectory.quaternion, roll_pitch_yaw, trajectory.valid.astype(int)]
        np.savetxt(folder / f"trajectory_{hand}.csv", rows, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.10g")
    (folder / "metadata.json").write_text(json.dumps({"frame": {"name": frame}, "session": "fixture"}), encoding="utf-8")
    return folder


@pytest.fixture(scope="session")
def robot_config():
    return load_robot_config()
