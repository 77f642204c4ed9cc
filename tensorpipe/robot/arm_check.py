"""One arm along one hand's trajectory: IK, per-sample verdicts, joint rates, time scaling.

The reasons a sample fails are bits of one flag word (:data:`BIT`); :func:`check_arm` computes them
for one arm at one base offset. :mod:`.feasibility` runs it per hand (and adds the arm-arm
collision check); :mod:`.placement` runs it at candidate base offsets.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Optional

import numpy as np

from handtraj.tensorpipe.process.outputs import Trajectory

from .config import RobotConfig
from .kinematics import IK_JOINT_LIMIT, IK_OK, IK_UNREACHABLE, Arm, IkResult, rotation_angle
from .timing import TimeScaling, interval_overload, joint_rates, scale_time, window_samples

# new reasons go at the end: the bit values are part of the output
REASONS = ("unreachable", "joint_limit", "singularity", "jump", "speed", "acceleration", "collision", "target_jump")
BIT = {name: 1 << i for i, name in enumerate(REASONS)}
#: reasons time scaling can remove
TIMING_REASONS = BIT["speed"] | BIT["acceleration"]


def reasons_of(flags: int) -> list[str]:
    return [name for name in REASONS if flags & BIT[name]]


def segments(flags: np.ndarray, t: np.ndarray, detail: Mapping[str, np.ndarray] | None = None) -> list[dict]:
    """Runs of consecutive samples failing for the same reason.

    Args:
        flags: ``(N,)`` int reason bits; t: ``(N,)`` seconds; detail: per reason an ``(N,)`` value
            whose worst over the run is reported as ``worst`` (the largest; the smallest for
            ``singularity``, whose value is the manipulability).
    """
    out = []
    for name in REASONS:
        bad = (flags & BIT[name]) != 0
        if not bad.any():
            continue
        edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
        for start, stop in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            entry = {
                "reason": name, "start_index": int(start), "end_index": int(stop - 1),
                "t_start": float(t[start]), "t_end": float(t[stop - 1]), "samples": int(stop - start),
            }
            if detail and name in detail:
                values = detail[name][start:stop]
                if np.any(np.isfinite(values)):
                    entry["worst"] = float(np.nanmin(values) if name == "singularity" else np.nanmax(values))
            out.append(entry)
    return sorted(out, key=lambda s: (s["start_index"], s["reason"]))


@dataclass
class ArmCheck:
    """One arm following one hand's trajectory.

    Attributes:
        hand: ``left`` / ``right``; base: ``(4, 4)`` base pose in the trajectory frame.
        t: ``(N,)`` seconds; checked: ``(N,)`` bool (valid samples); flags: ``(N,)`` reason bits.
        q: ``(N, 7)`` radians (NaN where unsolved); manipulability: ``(N,)``.
        speed_overload, acceleration_overload: ``(N,)`` worst joint rate / limit at each sample.
        timing: the time scaling result (None when not needed or disabled).
        offset_m: ``(3,)`` translation applied to the whole trajectory (placement search).
        target_rotation_deg, target_distance_m: ``(N - 1,)`` how far the target turns / moves
            from each sample to the next (NaN unless both are checked): the input's own rates,
            to tell a demonstration the arm has to be slowed down for from an implausible one.
    """

    hand: str
    base: np.ndarray
    t: np.ndarray
    checked: np.ndarray
    flags: np.ndarray
    ik: IkResult
    manipulability: np.ndarray
    speed_overload: np.ndarray
    acceleration_overload: np.ndarray
    joint_step_deg: np.ndarray
    connected: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    timing: Optional[TimeScaling] = None
    offset_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    timing_note: str = ""
    q_path: Optional[np.ndarray] = None  # (N, 7) q with unsolved gaps interpolated (the rates' input)
    target_rotation_deg: Optional[np.ndarray] = None
    target_distance_m: Optional[np.ndarray] = None

    @property
    def q(self) -> np.ndarray:
        return self.ik.q

    @property
    def feasible(self) -> bool:
        return bool(self.checked.any() and not np.any(self.flags[self.checked]))

    @property
    def feasible_after_time_scaling(self) -> bool:
        other = self.flags & ~TIMING_REASONS
        return bool(self.checked.any() and not np.any(other[self.checked])
                    and (self.feasible or (self.timing is not None and self.timing.succeeded)))

    def geometric_failures(self) -> int:
        """Samples failing for a reason time scaling cannot fix."""
        return int(np.count_nonzero((self.flags & ~TIMING_REASONS)[self.checked]))

    def verdicts(self) -> list[str]:
        """Per sample: ``ok``, ``not_checked`` (invalid sample) or the reasons joined by ``+``."""
        return ["not_checked" if not c else ("+".join(reasons_of(int(f))) or "ok")
                for c, f in zip(self.checked, self.flags)]

    def summary(self) -> dict:
        counts = {name: int(np.count_nonzero((self.flags & BIT[name]) != 0)) for name in REASONS}
        checked_t = self.t[self.checked]
        duration = float(checked_t[-1] - checked_t[0]) if len(checked_t) else 0.0
        solved = np.isfinite(self.ik.position_error_m)
        result = {
            "hand": self.hand,
            "base_in_frame": self.base.round(6).tolist(),
            "offset_m": np.asarray(self.offset_m).round(6).tolist(),
            "samples": int(len(self.t)),
            "checked": int(self.checked.sum()),
            "ok": int(np.count_nonzero(self.checked & (self.flags == 0))),
            "feasible": self.feasible,
            "feasible_after_time_scaling": self.feasible_after_time_scaling,
            "counts": counts,
            "segments": segments(self.flags, self.t, {
                "speed": self.speed_overload, "acceleration": self.acceleration_overload,
                "jump": self.joint_step_deg, "target_jump": self.joint_step_deg, "singularity": self.manipulability,
            }),
            "duration_s": duration,
            "scaled_duration_s": None,
            "time_scaling_succeeded": None,
            "ik_seconds_per_sample": self.ik.seconds_per_sample,
            "ik_track_breaks": self.ik.track_breaks,
            "max_target_angular_speed_deg_s": _fastest(self.target_rotation_deg, self.t)[0],
            "t_max_target_angular_speed_s": _fastest(self.target_rotation_deg, self.t)[1],
            "max_target_speed_m_s": _fastest(self.target_distance_m, self.t)[0],
            "max_ik_position_error_m": float(np.max(self.ik.position_error_m[solved])) if solved.any() else None,
            "max_ik_orientation_error_deg": float(np.max(self.ik.orientation_error_deg[solved])) if solved.any() else None,
            "min_manipulability": float(np.nanmin(self.manipulability)) if np.isfinite(self.manipulability).any() else None,
        }
        if self.timing is not None:
            scaled = self.timing.t[self.checked]
            result["scaled_duration_s"] = float(scaled[-1] - scaled[0]) if len(scaled) else 0.0
            result["time_scaling_succeeded"] = self.timing.succeeded
            result["time_scaling_note"] = self.timing_note
            result["time_scaling_method"] = self.timing.method
            if self.timing.note:
                result["time_scaling_method_note"] = self.timing.note
        return result

    def per_sample(self) -> dict:
        rows = {
            "t": self.t.tolist(),
            "verdict": self.verdicts(),
            "manipulability": _json_floats(self.manipulability),
            "speed_overload": _json_floats(self.speed_overload),
            "acceleration_overload": _json_floats(self.acceleration_overload),
        }
        if self.timing is not None:
            rows["t_scaled"] = self.timing.t.tolist()
        return rows


def _json_floats(values: np.ndarray) -> list:
    return [None if not np.isfinite(v) else round(float(v), 6) for v in values]


def tcp_targets(trajectory: Trajectory, config: RobotConfig, offset_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``(N, 4, 4)`` TCP poses in the trajectory frame: the hand pose turned by ``hand_to_tool``
    and translated by ``offset_m`` (metres, trajectory frame)."""
    poses = trajectory.matrices()
    poses[:, :3, :3] = poses[:, :3, :3] @ config.tool.hand_to_tool
    poses[:, :3, 3] += np.asarray(offset_m, dtype=float)
    return poses


def check_arm(trajectory: Trajectory, arm: Arm, config: RobotConfig, offset_m=(0.0, 0.0, 0.0),
              ask: np.ndarray | None = None, time_scaling: bool = True, progress: bool = False) -> ArmCheck:
    """Check one arm along one trajectory (``ask`` restricts the samples, e.g. a subsample;
    ``progress``: a progress bar on a terminal)."""
    checked = trajectory.valid.copy() if ask is None else (trajectory.valid & ask)
    t = trajectory.t
    n = len(t)
    ik = arm.ik(tcp_targets(trajectory, config, offset_m), ask=checked, t=trajectory.t,
                progress=f"IK {trajectory.hand} hand" if progress else None)
    flags = np.zeros(n, dtype=np.int64)
    flags[ik.status == IK_UNREACHABLE] |= BIT["unreachable"]
    flags[ik.status == IK_JOINT_LIMIT] |= BIT["joint_limit"]
    solved = ik.status == IK_OK

    margin = np.deg2rad(config.arm.limit_margin_deg)
    limits = arm.limits
    with np.errstate(invalid="ignore"):
        near = np.any((ik.q < limits[:, 0] + margin) | (ik.q > limits[:, 1] - margin), axis=1)
    flags[solved & near] |= BIT["joint_limit"]

    manipulability = arm.manipulability(ik.q)
    flags[solved & (manipulability < config.singularity.manipulability_min)] |= BIT["singularity"]

    # The arm moves through every solved sample; across samples without a solution (invalid,
    # unreachable) it still has to get from the last solved one to the next in the time between,
    # so joint angles are interpolated over those gaps and the rates checked there too.
    q_path = _interpolate_gaps(ik.q, t, solved)
    index = np.arange(n)
    inside = (index >= index[solved].min()) & (index <= index[solved].max()) if solved.any() else np.zeros(n, bool)
    connected = inside[1:] & inside[:-1]
    step = np.full(n, np.nan)
    step_interval = np.degrees(np.max(np.abs(np.diff(q_path, axis=0)), axis=1))
    step[1:] = np.where(connected, step_interval, np.nan)
    target_rotation, target_distance = _target_steps(tcp_targets(trajectory, config, offset_m), checked)
    with np.errstate(invalid="ignore"):
        target_jump = ((target_rotation > config.ik.max_target_rotation_step_deg)
                       | (target_distance > config.ik.max_target_position_step_m))
    jump = connected & (step_interval > config.ik.max_joint_step_deg)
    flags[1:][jump & ~target_jump] |= BIT["jump"]
    flags[1:][target_jump] |= BIT["target_jump"]
    # jumps are not a matter of speed: scaling does not make them follow the path
    smooth = connected & ~jump & ~target_jump

    v_max, a_max = config.arm.velocity_limits_rad_s, config.arm.acceleration_limits_rad_s2
    half_window = window_samples(t, config.arm.acceleration_window_s)
    velocity, acceleration = joint_rates(q_path, t, smooth, half_window)
    speed_interval, accel_interval = interval_overload(velocity, acceleration, v_max, a_max)
    speed = _interval_to_samples(speed_interval)
    with np.errstate(invalid="ignore"):
        accel = np.nanmax(np.abs(acceleration) / a_max, axis=1, initial=0.0)
    accel[np.all(np.isnan(acceleration), axis=1)] = np.nan
    flags[np.nan_to_num(speed) > 1.0] |= BIT["speed"]
    flags[np.nan_to_num(accel) > 1.0] |= BIT["acceleration"]
    flags[~checked] = 0  # invalid samples get no verdict; the rates into and out of them do

    timing = None
    if time_scaling and config.time_scaling.enabled and np.any(flags & TIMING_REASONS):
        timing = scale_time(q_path, t, smooth, v_max, a_max, config.time_scaling.max_iterations,
                            config.time_scaling.smoothing_samples, half_window, config.time_scaling.method)
    return ArmCheck(trajectory.hand, arm.base, t, checked, flags, ik, manipulability, speed, accel,
                    step, smooth, timing, np.asarray(offset_m, dtype=float), q_path=q_path,
                    target_rotation_deg=target_rotation, target_distance_m=target_distance)


def _target_steps(targets: np.ndarray, checked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(N - 1,)`` degrees and ``(N - 1,)`` metres between the ``(N, 4, 4)`` targets of
    consecutive samples; NaN unless both are ``checked``."""
    both = checked[1:] & checked[:-1]
    angle = np.degrees(rotation_angle(targets[:-1, :3, :3], targets[1:, :3, :3]))
    distance = np.linalg.norm(np.diff(targets[:, :3, 3], axis=0), axis=1)
    return np.where(both, angle, np.nan), np.where(both, distance, np.nan)


def _fastest(values: Optional[np.ndarray], t: np.ndarray) -> tuple[Optional[float], Optional[float]]:
    """The largest of ``(N - 1,)`` per-interval amounts divided by the interval, and when (the
    interval's start, seconds); ``(None, None)`` if none is known."""
    if values is None or not np.isfinite(values).any():
        return None, None
    rates = values / np.diff(t)
    worst = int(np.nanargmax(rates))
    return float(rates[worst]), float(t[worst])


def _interpolate_gaps(q: np.ndarray, t: np.ndarray, solved: np.ndarray) -> np.ndarray:
    """``(N, 7)`` joint angles with unsolved rows linearly interpolated in time between solved
    neighbours (held at the ends; zeros when nothing is solved)."""
    out = np.zeros_like(q)
    if solved.any():
        for joint in range(q.shape[1]):
            out[:, joint] = np.interp(t, t[solved], q[solved, joint])
    return out


def _interval_to_samples(values: np.ndarray) -> np.ndarray:
    """``(N - 1,)`` per-interval values -> ``(N,)`` per sample, the worse of its two intervals."""
    padded = np.full(len(values) + 2, np.nan)
    padded[1:-1] = values
    with np.errstate(invalid="ignore"):
        return np.fmax(padded[:-1], padded[1:])
