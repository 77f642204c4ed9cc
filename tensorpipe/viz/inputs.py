"""Read a processing output folder (``tensorpipe process ... --out OUT``) for the visual outputs.

Formats (docs/architecture.md, "Processing outputs"):

- ``OUT/trajectory_<hand>.csv``: ``t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid[,aperture,grasp]``, read as
  :class:`~handtraj.tensorpipe.process.outputs.Trajectory`
- ``OUT/keypoints3d.npz``: ``t [F]``, ``positions [F]`` (session positions), ``keypoints [F,2,21,3]``
  m camera frame (NaN invalid), ``valid [F,2,21]``, ``uv [F,2,21,3]``, ``raw_position``,
  ``raw_rotation``, ``raw_valid``, ... (tensorpipe/process/outputs.py, whose readers are used here)
- ``OUT/metadata.json``: at least ``session`` (a path, or a mapping with ``path``); ``frame``
  (a mapping with ``name`` and ``camera_to_target``), ``settings``, ``counts``, ... when present
- ``OUT/evaluation/metrics.json`` and ``OUT/robot/feasibility.json`` when those stages ran
- ``SESSION/ground_truth/truth.npz`` from the simulator

A damaged optional file is reported in :attr:`ProcessedRun.warnings` and left out; a missing or
damaged required file raises :class:`VizInputError` naming it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from handtraj.kernels.hand_model import HAND_NAMES, NUM_KEYPOINTS
from handtraj.tensorpipe.process import outputs as process_outputs
from handtraj.tensorpipe.process.outputs import Trajectory
from handtraj.tensorpipe.evaluate.config import load_evaluate_config
from handtraj.tensorpipe.evaluate.truth import load_truth
from handtraj.tensorpipe.session import Session


class VizInputError(process_outputs.OutputError):
    """An input of the visual outputs that cannot be used; the message names the file. An
    :class:`~handtraj.tensorpipe.process.outputs.OutputError`, the error of the output folder."""


# ---------------------------------------------------------------------------- 3D keypoints
@dataclass
class Keypoints3D:
    """``OUT/keypoints3d.npz``: per processed frame, both hands.

    Attributes:
        t: ``(F,)`` seconds of the frames.
        keypoints: ``(F, 2, 21, 3)`` metres, camera frame; NaN where invalid.
        valid: ``(F, 2, 21)`` bool.
        uv: ``(F, 2, 21, 3)`` 2D keypoints (column, row, confidence) in registered-frame pixels.
        source: ``(F, 2, 21)`` int8 how each joint's depth was obtained, or None.
        positions: ``(F,)`` session positions of the rows, or None when the file does not say.
        raw_position: ``(F, 2, 3)`` metres, or None; raw_rotation: ``(F, 2, 3, 3)``, or None.
    """

    t: np.ndarray
    keypoints: np.ndarray
    valid: np.ndarray
    uv: np.ndarray
    source: np.ndarray | None = None
    positions: np.ndarray | None = None
    raw_position: np.ndarray | None = None
    raw_rotation: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)


def read_keypoints3d(path: str | Path) -> Keypoints3D:
    """Read keypoints3d.npz with the processing stage's reader, then check the shapes this module relies on."""
    path = Path(path)
    try:
        arrays = process_outputs.read_keypoints3d(path)
    except process_outputs.OutputError as exc:
        raise VizInputError(str(exc)) from None
    frames = len(arrays["t"])
    expected = {"keypoints": (frames, 2, NUM_KEYPOINTS, 3), "valid": (frames, 2, NUM_KEYPOINTS), "uv": (frames, 2, NUM_KEYPOINTS, 3),
                "source": (frames, 2, NUM_KEYPOINTS), "positions": (frames,), "raw_position": (frames, 2, 3),
                "raw_rotation": (frames, 2, 3, 3), "raw_valid": (frames, 2)}
    for name, shape in expected.items():
        if name in arrays and arrays[name].shape != shape:
            raise VizInputError(f"{path}: array {name!r} has shape {arrays[name].shape}, expected {shape}")
    raw_position = arrays["raw_position"].astype(np.float64)
    raw_rotation = arrays["raw_rotation"].astype(np.float64)
    raw_valid = arrays["raw_valid"].astype(bool)
    raw_position[~raw_valid] = np.nan
    raw_rotation[~raw_valid] = np.nan
    return Keypoints3D(
        t=arrays["t"].astype(np.float64),
        keypoints=arrays["keypoints"].astype(np.float64),
        valid=arrays["valid"].astype(bool),
        uv=arrays["uv"].astype(np.float64),
        source=arrays["source"],
        positions=arrays["positions"].astype(np.int64),
        raw_position=raw_position,
        raw_rotation=raw_rotation,
    )


# ---------------------------------------------------------------------------- ground truth
@dataclass
class GroundTruth:
    """Reference trajectories, in the frame of the processing output where it says so.

    Attributes:
        t: ``(T,)`` seconds, same clock as the trajectories.
        position: ``(T, 2, 3)`` metres per hand (NaN where absent).
        rotation: ``(T, 2, 3, 3)`` or None.
        keypoints: ``(T, 2, 21, 3)`` metres or None.
        source: file it came from.
        in_camera_frame: True for the simulator's truth (camera frame); False for motion capture
            brought into the output frame through the evaluation's registration.
    """

    t: np.ndarray
    position: np.ndarray
    rotation: np.ndarray | None
    keypoints: np.ndarray | None
    source: Path
    in_camera_frame: bool = True


def _first(arrays: dict[str, np.ndarray], *names: str) -> np.ndarray | None:
    for name in names:
        if name in arrays:
            return arrays[name]
    return None


def read_truth_npz(path: str | Path, position_keypoint: int = 5) -> GroundTruth:
    """Simulator ground truth ``SESSION/ground_truth/truth.npz``.

    Reads the time (``t``/``time``/``timestamps``), per-hand positions (``position``/``positions``,
    ``(T, 2, 3)``), rotations (``rotation``/``rotations``, ``(T, 2, 3, 3)``) and 3D keypoints
    (``keypoints``, ``(T, 2, 21, 3)``) that are there; without positions, the position keypoint of
    the 3D keypoints stands in (same convention as the processing).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError) as exc:
        raise VizInputError(f"cannot read ground truth {path}: {exc}") from None
    t = _first(arrays, "t", "time", "timestamps", "timestamp_s")
    if t is None:
        raise VizInputError(f"{path}: no time array (t); it holds {sorted(arrays)}")
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    keypoints = _first(arrays, "keypoints", "keypoints3d", "joints")
    if keypoints is not None and keypoints.shape != (len(t), 2, NUM_KEYPOINTS, 3):
        keypoints = None
    position = _first(arrays, "position", "positions", "hand_position")
    if position is None or position.shape != (len(t), 2, 3):
        if keypoints is None:
            raise VizInputError(f"{path}: neither positions (T, 2, 3) nor keypoints (T, 2, 21, 3); it holds "
                                f"{ {k: v.shape for k, v in arrays.items()} }")
        position = keypoints[:, :, position_keypoint]
    rotation = _first(arrays, "rotation", "rotations", "hand_rotation")
    if rotation is not None and rotation.shape != (len(t), 2, 3, 3):
        rotation = None
    return GroundTruth(t=t, position=np.asarray(position, np.float64),
                       rotation=None if rotation is None else np.asarray(rotation, np.float64),
                       keypoints=None if keypoints is None else np.asarray(keypoints, np.float64), source=path)


def truth_from_evaluation(metrics: dict[str, Any]) -> GroundTruth:
    """The motion capture ``evaluate`` compared with, on our clock and in our output frame.

    metrics.json gives the file (``truth``), the clock offset (``clock.offset_s``: t_truth = t_ours +
    offset) and the registration (``frame``: p_truth = scale * rotation @ p_ours + translation_m);
    both are undone here so the ground truth lies over our trajectories.
    """
    try:
        path = Path(str(metrics["truth"]))
        offset = float(metrics["clock"]["offset_s"])
        rotation = np.asarray(metrics["frame"]["rotation"], dtype=np.float64)
        translation = np.asarray(metrics["frame"]["translation_m"], dtype=np.float64)
        scale = float(metrics["frame"].get("scale", 1.0))
    except (KeyError, TypeError, ValueError) as exc:
        raise VizInputError(f"metrics.json lacks the truth file, clock offset or registration ({exc!r})") from None
    if rotation.shape != (3, 3) or translation.shape != (3,) or not scale > 0:
        raise VizInputError("metrics.json: registration must have a 3x3 rotation, 3 translation_m values, scale > 0")
    if not path.is_file():
        raise VizInputError(f"ground truth {path} named in metrics.json does not exist")
    try:

        tracks, _ = load_truth(path, load_evaluate_config(), [h for h in HAND_NAMES if h in metrics.get("hands", {})], strict=False)
    except ImportError as exc:
        raise VizInputError(f"the evaluation stage is not available: {exc}") from None
    except (OSError, ValueError) as exc:
        raise VizInputError(f"cannot read ground truth {path}: {exc}") from None
    if not tracks:
        raise VizInputError(f"{path}: no hand's marker found")
    times = np.unique(np.concatenate([track.times for track in tracks.values()]))
    position = np.full((len(times), 2, 3), np.nan)
    rotations = np.full((len(times), 2, 3, 3), np.nan)
    has_rotation = False
    for hand, name in enumerate(HAND_NAMES):
        track = tracks.get(name)
        if track is None:
            continue
        rows = np.searchsorted(times, track.times)
        position[rows, hand] = ((np.asarray(track.positions) - translation) @ rotation) / scale  # rotation.T @ (p - t) / s
        if track.rotations is not None:
            rotations[rows, hand] = rotation.T @ np.asarray(track.rotations)
            has_rotation = True
    return GroundTruth(t=times - offset, position=position, rotation=rotations if has_rotation else None, keypoints=None,
                       source=path, in_camera_frame=False)


# ---------------------------------------------------------------------------- the whole folder
@dataclass
class ProcessedRun:
    """Everything the visual outputs read from ``OUT`` (and where the session is)."""

    out_dir: Path
    metadata: dict[str, Any]
    trajectories: dict[str, Trajectory]
    keypoints: Keypoints3D | None
    evaluation: dict[str, Any] | None = None
    robot: dict[str, Any] | None = None
    warnings: list[str] = field(default_factory=list)
    _ground_truth: GroundTruth | None | bool = False

    @property
    def frame_name(self) -> str:
        return process_outputs.frame_name(self.metadata, self.out_dir / process_outputs.METADATA_NAME)

    @property
    def camera_to_frame(self) -> np.ndarray | None:
        """``(4, 4)`` camera -> output frame transform when the output is not in the camera frame."""
        return process_outputs.camera_to_target(self.metadata, self.out_dir / process_outputs.METADATA_NAME)

    @property
    def position_keypoint(self) -> int:
        settings = self.metadata.get("settings")
        try:
            return int(settings["trajectory"]["position_keypoint"])  # type: ignore[index]
        except (TypeError, KeyError, ValueError):
            return 5

    def session_path(self) -> Path | None:
        """The session folder named in metadata.json, absolute or relative to OUT (or to the working folder)."""
        value = self.metadata.get("session")
        if isinstance(value, dict):
            value = value.get("path")
        if not value:
            return None
        path = Path(str(value)).expanduser()
        if path.is_absolute():
            return path
        for base in (self.out_dir, Path.cwd()):
            if (base / path).is_dir():
                return (base / path).resolve()
        return (self.out_dir / path).resolve()

    def open_session(self):
        """The :class:`~handtraj.tensorpipe.session.Session` the output was computed from."""
        path = self.session_path()
        if path is None:
            raise VizInputError(f"{self.out_dir / 'metadata.json'}: no 'session' entry, cannot find the RGB-D frames")
        if not path.is_dir():
            raise VizInputError(f"session folder {path} (from {self.out_dir / 'metadata.json'}) does not exist")

        try:
            return Session.open(path)
        except Exception as exc:  # SessionError and I/O errors carry the file name
            raise VizInputError(f"cannot open session {path}: {exc}") from None

    def frame_positions(self, session) -> np.ndarray:
        """``(F,)`` session position of each row of keypoints3d.npz; -1 where no frame matches.

        Uses the ``positions`` array when the file has one, otherwise matches the row times to the
        session's timestamps (exactly as ``process`` copied them, or relative to the first frame).
        """
        if self.keypoints is None:
            return np.zeros(0, dtype=np.int64)
        count = len(session)
        if self.keypoints.positions is not None:
            positions = self.keypoints.positions.copy()
            positions[(positions < 0) | (positions >= count)] = -1
            return positions
        stamps = np.asarray(session.timestamps, dtype=np.float64)
        times = self.keypoints.t
        if len(stamps) == 0:
            return np.full(len(times), -1, dtype=np.int64)
        tolerance = 0.5 * float(np.median(np.diff(stamps))) if len(stamps) > 1 else 1e-3
        best = None
        for offset in (0.0, stamps[0]):
            shifted = times + offset
            index = np.clip(np.searchsorted(stamps, shifted), 0, len(stamps) - 1)
            before = np.clip(index - 1, 0, len(stamps) - 1)
            nearest = np.where(np.abs(stamps[before] - shifted) < np.abs(stamps[index] - shifted), before, index)
            matched = np.abs(stamps[nearest] - shifted) <= tolerance
            if best is None or matched.sum() > best[1].sum():
                best = (nearest, matched)
        nearest, matched = best
        return np.where(matched, nearest, -1).astype(np.int64)

    def ground_truth(self) -> GroundTruth | None:
        """Ground truth, when there is some (read once): the simulator's ``SESSION/ground_truth/truth.npz``,
        else the motion capture named in ``OUT/evaluation/metrics.json``, registered into our frame."""
        if self._ground_truth is not False:
            return self._ground_truth  # type: ignore[return-value]
        self._ground_truth = None
        session = self.session_path()
        if session is not None and (session / "ground_truth" / "truth.npz").is_file():
            try:
                self._ground_truth = read_truth_npz(session / "ground_truth" / "truth.npz", self.position_keypoint)
            except VizInputError as exc:
                self.warnings.append(str(exc))
        if self._ground_truth is None and self.evaluation is not None:
            try:
                self._ground_truth = truth_from_evaluation(self.evaluation)
            except VizInputError as exc:
                self.warnings.append(f"ground truth of the evaluation left out: {exc}")
        return self._ground_truth  # type: ignore[return-value]

    def camera_truth_positions(self, truth: GroundTruth) -> np.ndarray:
        """``(T, 2, 3)`` ground-truth positions in the camera frame, whatever frame they came in."""
        if truth.in_camera_frame or self.camera_to_frame is None:
            return truth.position
        inverse = np.linalg.inv(self.camera_to_frame)
        return truth.position @ inverse[:3, :3].T + inverse[:3, 3]


def _read_json(path: Path, warnings: list[str] | None) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        if warnings is None:
            raise VizInputError(f"cannot read {path}: {exc}") from None
        warnings.append(f"{path} left out: {exc}")
        return None
    if not isinstance(data, dict):
        message = f"{path}: expected a JSON object at the top level, got {type(data).__name__}"
        if warnings is None:
            raise VizInputError(message)
        warnings.append(message)
        return None
    return data


def load_run(out_dir: str | Path) -> ProcessedRun:
    """Read ``OUT``: metadata.json (required), the trajectories and keypoints3d.npz (at least one of
    them), evaluation and robot results when present."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise VizInputError(f"processing output folder {out_dir} does not exist (run `tensorpipe process SESSION --out {out_dir}`)")
    metadata_path = out_dir / "metadata.json"
    if not metadata_path.is_file():
        raise VizInputError(f"{metadata_path} is missing: {out_dir} is not a `tensorpipe process` output folder")
    warnings: list[str] = []
    metadata = _read_json(metadata_path, None) or {}
    frame = process_outputs.frame_name(metadata, metadata_path)
    trajectories = {hand: process_outputs.read_trajectory_csv(path, hand=hand, frame=frame) for hand in HAND_NAMES
                    if (path := process_outputs.trajectory_path(out_dir, hand)).is_file()}
    keypoints_path = out_dir / "keypoints3d.npz"
    keypoints = read_keypoints3d(keypoints_path) if keypoints_path.is_file() else None
    if not trajectories and keypoints is None:
        raise VizInputError(f"{out_dir}: neither trajectory_left.csv / trajectory_right.csv nor keypoints3d.npz found")
    evaluation = robot = None
    if (out_dir / "evaluation" / "metrics.json").is_file():
        evaluation = _read_json(out_dir / "evaluation" / "metrics.json", warnings)
    if (out_dir / "robot" / "feasibility.json").is_file():
        robot = _read_json(out_dir / "robot" / "feasibility.json", warnings)
    return ProcessedRun(out_dir=out_dir, metadata=metadata, trajectories=trajectories, keypoints=keypoints,
                        evaluation=evaluation, robot=robot, warnings=warnings)


# ---------------------------------------------------------------------------- per-frame poses
def frame_poses_camera(run: ProcessedRun) -> tuple[np.ndarray, np.ndarray]:
    """Each hand's position and orientation frame at every row of keypoints3d.npz, camera frame.

    Uses ``raw_position``/``raw_rotation`` (the per-frame, unfiltered pose) when the file has them,
    otherwise the trajectory sample nearest each row's time, brought back into the camera frame
    when the output frame is another one.

    Returns:
        positions ``(F, 2, 3)`` metres and rotations ``(F, 2, 3, 3)`` (columns = x, y, z axes);
        NaN where the hand has no pose.
    """
    keypoints = run.keypoints
    if keypoints is None:
        return np.zeros((0, 2, 3)), np.zeros((0, 2, 3, 3))
    frames = len(keypoints)
    if keypoints.raw_position is not None and keypoints.raw_rotation is not None:
        return keypoints.raw_position.astype(np.float64), keypoints.raw_rotation.astype(np.float64)
    positions = np.full((frames, 2, 3), np.nan)
    rotations = np.full((frames, 2, 3, 3), np.nan)
    frame_to_camera = None if run.camera_to_frame is None else np.linalg.inv(run.camera_to_frame)
    for hand, name in enumerate(HAND_NAMES):
        trajectory = run.trajectories.get(name)
        if trajectory is None or len(trajectory) == 0:
            continue
        nearest = trajectory.sample_at(keypoints.t)
        ok = nearest >= 0
        ok[ok] = trajectory.valid[nearest[ok]]
        position = trajectory.position[nearest[ok]]
        rotation = trajectory.rotation_matrices()[nearest[ok]]
        if frame_to_camera is not None:
            position = position @ frame_to_camera[:3, :3].T + frame_to_camera[:3, 3]
            rotation = frame_to_camera[:3, :3] @ rotation
        positions[ok, hand] = position
        rotations[ok, hand] = rotation
    return positions, rotations
