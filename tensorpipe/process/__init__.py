"""Processing: a session and its 2D keypoints to 6-DoF hand trajectories (``tensorpipe process``).

- :mod:`.pipeline`: the stages, :func:`run_process`, and the tensor API
  (:func:`lift_keypoints`, :func:`trajectories_from_keypoints`).
- :mod:`.trajectory`: stages 4-8, 3D keypoints over time to :class:`Trajectories`
  (:func:`trajectories_from_keypoints`; re-exported by :mod:`.pipeline`).
- :mod:`.outputs`: the OUT/ files (trajectory CSVs, keypoints3d.npz, metadata.json), writers and readers.
- :mod:`.dataset`: a torch ``Dataset`` over processed sessions.
- :mod:`.cli`: the click command.
"""

from .outputs import (
    OutputError, ProcessOutput, Trajectory, read_keypoints3d, read_process_output, read_trajectories,
    read_trajectory_csv,
)
from .pipeline import (
    LiftedKeypoints,
    ProcessResult,
    Trajectories,
    TrajectoryStages,
    lift_keypoints,
    run_process,
    trajectories_from_keypoints,
)

__all__ = [
    "LiftedKeypoints", "OutputError", "ProcessOutput", "ProcessResult", "Trajectories", "TrajectoryStages",
    "Trajectory", "lift_keypoints", "read_keypoints3d", "read_process_output", "read_trajectories",
    "read_trajectory_csv", "run_process",
    "trajectories_from_keypoints",
]
