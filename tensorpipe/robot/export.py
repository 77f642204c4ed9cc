"""Exports of a checked trajectory for the robot: joint CSV, KUKA Cartesian CSV, ROS 2 YAML.

Only what the check passed is exported: the samples of each hand are cut into **segments**, runs
of consecutive checked samples with a joint solution and no failing reason (speed and acceleration
count as passed where time scaling succeeded). A segment never spans a hole (invalid or failing
samples): a controller given two segments as one would interpolate straight through the hole.
A hand whose verdict is not feasible (after time scaling) gets no file at all unless
``allow_infeasible``; its files then say so in their first lines.

- ``joints_<hand>.csv``: ``segment,t,<joint names>[,<gripper joint>,grasp]``, seconds and radians,
  one row per sample of a segment.
- ``cartesian_<hand>.csv``: ``segment,t,X,Y,Z,A,B,C``: the commanded TCP pose in the robot base frame
  (``export.frame_id``) as a KUKA controller takes it, X Y Z in millimetres, A B C in degrees with
  KUKA's convention ``R = Rz(A) Ry(B) Rx(C)`` (rotations about Z, then the new Y', then the new X'':
  intrinsic Z-Y'-X'', scipy ``Rotation.from_euler("ZYX", [A, B, C])``).
- ``joint_trajectory_<hand>_<k>.yaml``: segment ``k`` (from 0) as a ROS 2
  ``trajectory_msgs/msg/JointTrajectory`` as ``ros2 topic echo`` prints it (and ``ros2 topic pub``
  reads it); ``time_from_start`` from the segment's first sample, velocities and accelerations by
  finite differences within the segment (zero at its ends: it starts and stops at rest only
  where time scaling made it so, see feasibility.json); ``header.frame_id`` is ``export.frame_id``.
  Comment lines above the message give the segment's start and end on the trajectory clock.
- ``segments_<hand>.json``: the verdict, and per segment its sample range, start and end time
  (trajectory clock and export clock) and files.

The joint CSV and the ROS message carry a gripper joint (``export.gripper``) when the trajectory
CSV has an ``aperture`` column. Comment lines start with ``#`` (``numpy.loadtxt`` and
``pandas.read_csv(comment="#")`` skip them).

Times are the time-scaled ones where time scaling was needed and succeeded (see feasibility.json).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.process.outputs import Trajectory

from .arm_check import TIMING_REASONS, ArmCheck, tcp_targets
from .feasibility import FeasibilityReport

EXPORTS = ("joint", "cartesian", "ros")
#: default joint names (ROS-Industrial lbr_iiwa_14_r820, the URDF used here); ``export.joint_names``
JOINT_NAMES = [f"joint_a{i}" for i in range(1, 8)]


@dataclass
class Segment:
    """Samples ``start`` .. ``stop - 1`` of one hand, exported as one trajectory."""

    index: int
    start: int
    stop: int

    def rows(self) -> slice:
        return slice(self.start, self.stop)


def kuka_abc(rotation: np.ndarray) -> np.ndarray:
    """``(*, 3, 3)`` rotation matrices -> ``(*, 3)`` KUKA A, B, C in degrees (Z-Y'-X'')."""
    rotation = np.asarray(rotation, dtype=float)
    flat = rotation.reshape(-1, 3, 3)
    abc = Rotation.from_matrix(flat).as_euler("ZYX", degrees=True)
    return abc.reshape(rotation.shape[:-2] + (3,))


def kuka_frames(poses_base: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` TCP poses in the base frame (metres) -> ``(N, 6)`` X Y Z (mm), A B C (deg)."""
    return np.concatenate([poses_base[:, :3, 3] * 1000.0, kuka_abc(poses_base[:, :3, :3])], axis=1)


def export_times(check: ArmCheck) -> np.ndarray:
    """``(N,)`` seconds: scaled times if time scaling ran and succeeded, else the original ones."""
    if check.timing is not None and check.timing.succeeded:
        return check.timing.t
    return check.t


def verdict(check: ArmCheck) -> str:
    if check.feasible:
        return "feasible"
    return "feasible after time scaling" if check.feasible_after_time_scaling else "NOT feasible"


def passed_samples(check: ArmCheck) -> np.ndarray:
    """``(N,)`` bool: checked, solved and no failing reason (speed and acceleration are forgiven
    where time scaling succeeded)."""
    flags = check.flags
    if check.timing is not None and check.timing.succeeded:
        flags = flags & ~TIMING_REASONS
    return check.checked & np.all(np.isfinite(check.q), axis=1) & (flags == 0)


def feasible_segments(check: ArmCheck, min_samples: int = 2) -> list[Segment]:
    """Runs of consecutive :func:`passed_samples` whose intervals the check connected, at least
    ``min_samples`` long (a single sample is no motion)."""
    ok = passed_samples(check)
    joined = ok[1:] & ok[:-1]
    if len(check.connected) == len(joined):
        joined &= check.connected
    out, start = [], None
    for i in range(len(ok)):
        if ok[i] and start is None:
            start = i
        if start is not None and (i == len(ok) - 1 or not joined[i]):
            if ok[i] and i + 1 - start >= min_samples:
                out.append(Segment(len(out), start, i + 1))
            start = None
    return out


def segment_rates(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocities and accelerations of one segment: ``(M,)`` s, ``(M, J)`` -> ``(M, J)`` per s and per s^2
    (``numpy.gradient``, second order inside, first order at the ends; zeros for one sample)."""
    if len(t) < 2:
        return np.zeros_like(q), np.zeros_like(q)
    velocity = np.gradient(q, t, axis=0)
    return velocity, np.gradient(velocity, t, axis=0)


def _comment(lines: Iterable[str]) -> str:
    return "".join(f"# {line}\n" for line in lines)


def _write_csv(path: Path, header: list[str], table: np.ndarray, comments: list[str], fmt: str) -> Path:
    with open(path, "w", encoding="utf-8") as handle:
        handle.write(_comment(comments))
        np.savetxt(handle, table, delimiter=",", header=",".join(header), comments="", fmt=fmt)
    return path


def write_joint_csv(path: Path, t: np.ndarray, q: np.ndarray, *, segment: Optional[np.ndarray] = None,
                    names: Optional[list[str]] = None, extra: Optional[dict[str, np.ndarray]] = None,
                    comments: Iterable[str] = ()) -> Path:
    """``segment,t,<names>[,<extra>]``: ``(N,)`` segment index, ``(N,)`` seconds, ``(N, 7)`` radians,
    extra columns ``(N,)`` each."""
    names = list(names or JOINT_NAMES)
    segment = np.zeros(len(t)) if segment is None else segment
    extra = extra or {}
    table = np.c_[segment, t, q, *extra.values()] if extra else np.c_[segment, t, q]
    return _write_csv(path, ["segment", "t", *names, *extra], table, list(comments), "%.9g")


def write_cartesian_csv(path: Path, t: np.ndarray, frames: np.ndarray, *, segment: Optional[np.ndarray] = None,
                        comments: Iterable[str] = ()) -> Path:
    """``segment,t,X,Y,Z,A,B,C``: ``(N,)`` index, ``(N,)`` seconds, ``(N, 6)`` mm and degrees."""
    segment = np.zeros(len(t)) if segment is None else segment
    return _write_csv(path, ["segment", "t", "X", "Y", "Z", "A", "B", "C"], np.c_[segment, t, frames],
                      list(comments), "%.6f")


def _duration(seconds: float) -> dict:
    sec = math.floor(seconds)
    nanosec = int(round((seconds - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return {"sec": int(sec), "nanosec": nanosec}


def joint_trajectory_message(t: np.ndarray, q: np.ndarray, frame_id: str = "base_link",
                             names: Optional[list[str]] = None) -> dict:
    """One segment as a ``trajectory_msgs/msg/JointTrajectory`` mapping.

    Args:
        t: ``(M,)`` seconds, increasing; q: ``(M, J)`` joint positions (radians, or the gripper
            joint's unit), all finite: a segment, never a trajectory with holes.

    Raises:
        ValueError: NaN in ``q`` or times that do not increase.
    """
    q = np.asarray(q, dtype=float)
    if not np.all(np.isfinite(q)) or (len(t) > 1 and np.any(np.diff(t) <= 0)):
        raise ValueError("a JointTrajectory segment needs finite positions and increasing times")
    velocity, acceleration = segment_rates(t, q)
    points = [
        {
            "positions": [float(v) for v in q_i],
            "velocities": [float(v) for v in v_i],
            "accelerations": [float(v) for v in a_i],
            "effort": [],
            "time_from_start": _duration(float(t_i - t[0])),
        }
        for t_i, q_i, v_i, a_i in zip(t, q, velocity, acceleration)
    ]
    return {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": frame_id},
            "joint_names": list(names or JOINT_NAMES), "points": points}


def write_ros_yaml(path: Path, t: np.ndarray, q: np.ndarray, frame_id: str = "base_link",
                   names: Optional[list[str]] = None, comments: Iterable[str] = ()) -> Path:
    message = joint_trajectory_message(t, q, frame_id, names)
    text = yaml.safe_dump(message, sort_keys=False, default_flow_style=None)
    path.write_text(_comment(comments) + text, encoding="utf-8")
    return path


def _gripper(trajectory: Trajectory, report: FeasibilityReport) -> tuple[Optional[np.ndarray], Optional[np.ndarray]]:
    """``(N,)`` gripper joint positions from the aperture column (None without one) and the grasp column."""
    if not trajectory.has_gripper:
        return None, None  # a file without the gripper columns: the arm alone
    if not np.isfinite(trajectory.aperture).any():
        return None, trajectory.grasp  # an aperture never measured: no gripper joint
    return report.config.export.gripper.position(trajectory.aperture), trajectory.grasp


def refused_hands(report: FeasibilityReport, allow_infeasible: bool = False) -> list[str]:
    """Hands :func:`export_report` writes nothing for: verdict not feasible (after time scaling)."""
    if allow_infeasible:
        return []
    return [hand for hand, check in report.arms.items() if not check.feasible_after_time_scaling]


def export_report(report: FeasibilityReport, trajectories: dict[str, Trajectory], out_dir: Path,
                  kinds: Iterable[str] = EXPORTS, allow_infeasible: bool = False) -> list[Path]:
    """Write the requested exports into ``out_dir`` for every hand whose verdict is feasible (after
    time scaling), or for every hand with ``allow_infeasible``; returns the files.
    :func:`refused_hands` names the hands left out."""
    kinds = tuple(kinds)
    skip = refused_hands(report, allow_infeasible)
    infeasible = [hand for hand, check in report.arms.items() if not check.feasible_after_time_scaling]
    for hand in skip:
        remove_stale_exports(out_dir, hand, keep=())  # an earlier run's files must not outlive this verdict
    if len(skip) == len(report.arms):
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = report.config.export
    names = settings.names
    written = []
    for hand, check in report.arms.items():
        if hand in skip:
            continue
        trajectory = trajectories[hand]
        segments = feasible_segments(check)
        t_export = export_times(check)
        gripper, grasp = _gripper(trajectory, report)
        state = verdict(check)
        header = [f"hand {hand}; verdict: {state}; {len(segments)} segment(s); frame {settings.frame_id}",
                  "never interpolate between segments: the samples between them did not pass the check"]
        if hand in infeasible:
            header.insert(1, "WARNING: exported with --allow-infeasible; only the segments that passed are here")
        rows = np.concatenate([np.arange(s.start, s.stop) for s in segments]) if segments else np.zeros(0, int)
        segment_column = np.concatenate([np.full(s.stop - s.start, s.index) for s in segments]) if segments else np.zeros(0)
        entries = [{"segment": s.index, "start_index": s.start, "end_index": s.stop - 1, "samples": s.stop - s.start,
                    "t_start_s": float(check.t[s.start]), "t_end_s": float(check.t[s.stop - 1]),
                    "export_t_start_s": float(t_export[s.start]), "export_t_end_s": float(t_export[s.stop - 1]),
                    "files": []} for s in segments]
        if "joint" in kinds:
            extra = {}
            if gripper is not None:
                extra[settings.gripper.joint_name] = gripper[rows]
            if grasp is not None:
                extra["grasp"] = grasp[rows]
            path = write_joint_csv(out_dir / f"joints_{hand}.csv", t_export[rows], check.q[rows],
                                   segment=segment_column, names=names, extra=extra, comments=header)
            written.append(path)
            for entry in entries:
                entry["files"].append(path.name)
        if "cartesian" in kinds:
            poses = np.linalg.inv(check.base) @ tcp_targets(trajectory, report.config, check.offset_m)
            path = write_cartesian_csv(out_dir / f"cartesian_{hand}.csv", t_export[rows], kuka_frames(poses[rows]),
                                       segment=segment_column, comments=header)
            written.append(path)
            for entry in entries:
                entry["files"].append(path.name)
        if "ros" in kinds:
            ros_names = names + ([settings.gripper.joint_name] if gripper is not None else [])
            for segment, entry in zip(segments, entries):
                r = segment.rows()
                q = check.q[r] if gripper is None else np.c_[check.q[r], gripper[r]]
                if gripper is not None and not np.all(np.isfinite(gripper[r])):
                    q[:, -1] = _fill(gripper[r])  # aperture unknown at some samples: held from its neighbours
                comments = header + [f"segment {segment.index}: trajectory clock t {entry['t_start_s']:.6f}"
                                     f"-{entry['t_end_s']:.6f} s, samples {segment.start}-{segment.stop - 1}"]
                path = write_ros_yaml(out_dir / f"joint_trajectory_{hand}_{segment.index}.yaml", t_export[r], q,
                                      settings.frame_id, ros_names, comments)
                written.append(path)
                entry["files"].append(path.name)
        manifest = {"hand": hand, "verdict": state, "feasible": check.feasible,
                    "feasible_after_time_scaling": check.feasible_after_time_scaling,
                    "exported_with_allow_infeasible": hand in infeasible,
                    "time_scaled": bool(check.timing is not None and check.timing.succeeded),
                    "frame_id": settings.frame_id, "joint_names": names, "segments": entries}
        path = out_dir / f"segments_{hand}.json"
        path.write_text(json.dumps(manifest, indent=1), encoding="utf-8")
        written.append(path)
        remove_stale_exports(out_dir, hand, keep=[p.name for p in written])
    return written


def remove_stale_exports(out_dir: Path, hand: str, keep: Iterable[str]) -> list[Path]:
    """Delete the export files of ``hand`` in ``out_dir`` that an earlier run wrote and this one did
    not (a segment that no longer exists, a hand now refused): a controller must never be handed an
    old segment. Only files this module writes are touched: those whose first line is its
    ``# hand <hand>; verdict:`` header, and ``segments_<hand>.json`` naming the hand."""
    keep = set(keep)
    removed = []
    if not out_dir.is_dir():
        return removed
    patterns = [f"joint_trajectory_{hand}_*.yaml", f"joints_{hand}.csv", f"cartesian_{hand}.csv"]
    candidates = [p for pattern in patterns for p in out_dir.glob(pattern)]
    for path in candidates:
        if path.name in keep or not path.is_file():
            continue
        try:
            with open(path, encoding="utf-8") as handle:
                ours = handle.readline().startswith(f"# hand {hand}; verdict:")
        except (OSError, UnicodeDecodeError):
            ours = False
        if ours:
            path.unlink()
            removed.append(path)
    manifest = out_dir / f"segments_{hand}.json"
    if manifest.name not in keep and manifest.is_file():
        try:
            ours = json.loads(manifest.read_text(encoding="utf-8")).get("hand") == hand
        except (OSError, ValueError, AttributeError):
            ours = False
        if ours:
            manifest.unlink()
            removed.append(manifest)
    return removed


def _fill(values: np.ndarray) -> np.ndarray:
    """``(M,)`` with NaN replaced by linear interpolation of the finite ones (held at the ends;
    zeros when none is finite)."""
    finite = np.isfinite(values)
    if not finite.any():
        return np.zeros_like(values)
    index = np.arange(len(values))
    return np.interp(index, index[finite], values[finite])
