"""Processing: a session and its 2D keypoints to 6-DoF hand trajectories (``tensorpipe process``).

- :mod:`.pipeline`: the stages, :func:`run_process`, and the tensor API
  (:func:`lift_keypoints`, :func:`trajectories_from_keypoints`).
- :mod:`.trajectory`: stages 4-8, 3D keypoints over time to :class:`Trajectories`
  (:func:`trajectories_from_keypoints`; re-exported by :mod:`.pipeline`).
- :mod:`.outputs`: the OUT/ files (trajectory CSVs, keypoints3d.npz, metadata.json), writers and readers.
- :mod:`.dataset`: a torch ``Dataset`` over processed sessions.
- :mod:`.cli`: the click command.
"""

import importlib

#: public name -> the submodule that defines it; imported on first use (PEP 562), so that
#: ``tensorpipe process --help`` (which imports this package) does not import torch
_EXPORTS = {
    **dict.fromkeys(("OutputError", "ProcessOutput", "Trajectory", "read_keypoints3d", "read_process_output",
                     "read_trajectories", "read_trajectory_csv"), "outputs"),
    **dict.fromkeys(("LiftedKeypoints", "ProcessResult", "Trajectories", "TrajectoryStages", "lift_keypoints",
                     "run_process", "trajectories_from_keypoints"), "pipeline"),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
