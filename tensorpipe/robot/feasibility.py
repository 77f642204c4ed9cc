"""Can the arm follow the trajectory? Per-sample verdicts and the infeasible segments.

For each hand: the hand poses become TCP targets (``tool.hand_to_tool`` rotation), inverse
kinematics runs along the trajectory warm-started from the previous sample and every answer is
checked by forward kinematics (:mod:`.kinematics`), then each sample is tested for

- ``unreachable``: no joint angles put the TCP there;
- ``joint_limit``: only joint angles outside the iiwa's ranges (or within ``limit_margin_deg``);
- ``singularity``: manipulability below ``singularity.manipulability_min``;
- ``jump``: the joints move more than ``ik.max_joint_step_deg`` between two samples although the
  target moves little (IK found no continuous branch: the TCP would leave the path in between);
- ``target_jump``: the target itself turns more than ``ik.max_target_rotation_step_deg`` or moves
  more than ``ik.max_target_position_step_m`` between two consecutive samples (a hand-orientation
  flip in the input, not something any joint path can follow); replaces ``jump`` there;
- ``speed`` / ``acceleration``: joint rates above the published / assumed limits;
- ``collision``: the two arms' capsules overlap (two hands only).

Time scaling then stretches the trajectory where only speed or acceleration fail.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional

import numpy as np

from handtraj.tensorpipe import __version__
from handtraj.tensorpipe.config import to_mapping
from handtraj.tensorpipe.process.outputs import Trajectory, read_trajectories

from .arm_check import BIT, REASONS, ArmCheck, check_arm, segments
from .collision import arm_distance
from .config import RobotConfig, load_robot_config
from .kinematics import Arm
from .placement import search_placement
from .timing import scale_time_together, window_samples


class FeasibilityError(ValueError):
    """Inputs the check cannot work with (frames that do not match, no valid sample)."""


def synchronise_time_scaling(left: ArmCheck, right: ArmCheck, config: RobotConfig) -> str:
    """Both hands hold one leather piece: slow both down by the larger stretch of each interval.

    Needs both trajectories on the same time grid (what `tensorpipe process` writes); returns a
    note for the report.
    """
    if left.timing is None and right.timing is None or not config.time_scaling.enabled:
        return ""
    if left.t.shape != right.t.shape or not np.allclose(left.t, right.t, atol=config.collision.time_tolerance_s):
        return "time scaling NOT synchronised: the two trajectories are on different time grids"
    v_max, a_max = config.arm.velocity_limits_rad_s, config.arm.acceleration_limits_rad_s2
    qs = [c.q_path for c in (left, right)]
    settings = config.time_scaling
    left.timing, right.timing = scale_time_together(qs, left.t, [left.connected, right.connected], v_max, a_max,
                                                    settings.max_iterations, settings.smoothing_samples,
                                                    window_samples(left.t, config.arm.acceleration_window_s),
                                                    settings.method)
    return "time scaling synchronised: both arms use the larger stretch of every interval"


@dataclass
class FeasibilityReport:
    """Result of :func:`check_feasibility`: one :class:`ArmCheck` per hand, collisions, placement."""

    arms: dict[str, ArmCheck]
    frame: str
    config: RobotConfig
    collision: Optional[dict] = None
    placement: Optional[dict] = None

    @property
    def feasible(self) -> bool:
        return all(a.feasible for a in self.arms.values())

    @property
    def feasible_after_time_scaling(self) -> bool:
        return all(a.feasible_after_time_scaling for a in self.arms.values())

    def to_json(self, per_sample: bool = True) -> dict:
        return {
            "software_version": __version__,
            "arm": self.config.arm.model,
            "frame": self.frame,
            "tool": {"name": self.config.tool.name, "flange_to_tcp": self.config.tool.flange_to_tcp.round(6).tolist()},
            "feasible": self.feasible,
            "feasible_after_time_scaling": self.feasible_after_time_scaling,
            "reasons": list(REASONS),
            "hands": {hand: {**check.summary(), **({"per_sample": check.per_sample()} if per_sample else {})}
                      for hand, check in self.arms.items()},
            "collision": self.collision,
            "placement": self.placement,
            "settings": to_mapping(self.config),
        }


def choose_bases(trajectories: Mapping[str, Trajectory], config: RobotConfig) -> dict[str, np.ndarray]:
    """Base pose per hand with valid samples: ``left`` / ``right`` for two hands, ``single`` for one."""
    active = [hand for hand, trajectory in trajectories.items() if trajectory.valid.any()]
    if not active:
        raise FeasibilityError("no valid sample in any trajectory: nothing to check")
    if len(active) == 1:
        return {active[0]: config.bases.single.matrix}
    return {hand: getattr(config.bases, hand).matrix for hand in active}


def collision_check(left: ArmCheck, right: ArmCheck, arms: Mapping[str, Arm], config: RobotConfig) -> dict:
    """Capsule clearance between the two arms at simultaneous samples; flags both arms' samples."""
    settings = config.collision
    index_right = np.searchsorted(right.t, left.t).clip(0, len(right.t) - 1)
    previous = (index_right - 1).clip(0)
    closer = np.abs(right.t[previous] - left.t) < np.abs(right.t[index_right] - left.t)
    index_right = np.where(closer, previous, index_right)
    simultaneous = np.abs(right.t[index_right] - left.t) <= settings.time_tolerance_s
    both = simultaneous & np.isfinite(left.q).all(axis=1) & np.isfinite(right.q[index_right]).all(axis=1)
    radii = np.array([settings.link_radius_m] * 4 + [settings.tool_radius_m])
    result = {"checked": True, "model": "capsules along base-A2-A4-A6-flange-TCP, radii "
              f"{settings.link_radius_m} m (links) and {settings.tool_radius_m} m (gripper); "
              "arm-arm only, no environment or self-collision",
              "samples_compared": int(both.sum()), "min_clearance_m": None, "segments": []}
    if not both.any():
        return result
    rows_left = np.flatnonzero(both)
    points_left = arms["left"].link_points(left.q[rows_left])
    points_right = arms["right"].link_points(right.q[index_right[rows_left]])
    clearance, pair = arm_distance(points_left, points_right, radii)
    result["min_clearance_m"] = float(np.min(clearance))
    hit = clearance < 0
    flags = np.zeros(len(left.t), dtype=np.int64)
    flags[rows_left[hit]] = BIT["collision"]
    left.flags |= flags
    right.flags[index_right[rows_left[hit]]] |= BIT["collision"]
    depth = np.full(len(left.t), np.nan)
    depth[rows_left] = -clearance
    result["segments"] = segments(flags, left.t, {"collision": depth})  # "worst" = overlap in metres
    return result


def check_feasibility(
    trajectories: Mapping[str, Trajectory] | str | Path,
    config: RobotConfig | None = None,
    *,
    place: bool | None = None,
    bases: Mapping[str, np.ndarray] | None = None,
    progress: bool = False,
) -> FeasibilityReport:
    """Check whether the arm(s) can follow the trajectories.

    Args:
        trajectories: ``{"left": Trajectory, "right": Trajectory}`` (either may be missing) or
            the processing output folder ``OUT``.
        config: robot settings (default: the bundled ``robot_iiwa14.yaml``).
        place: search a translation of the whole demonstration that makes it feasible
            (default: ``config.placement.enabled``).
        bases: ``(4, 4)`` base pose per hand in the trajectory frame, instead of the config's.
        progress: progress bars on stderr while IK runs (shown on a terminal only).

    Raises:
        FeasibilityError: the trajectory frame differs from the frame the base poses are given in,
            or no valid sample.
    """
    config = config or load_robot_config()
    if not isinstance(trajectories, Mapping):
        trajectories = read_trajectories(trajectories, lenient=True)
    frames = {t.frame for t in trajectories.values()}
    if len(frames) != 1:
        raise FeasibilityError(f"trajectories are in different frames: {sorted(frames)}")
    frame = frames.pop()
    if bases is None:
        if frame != config.bases.frame:
            raise FeasibilityError(
                f"the trajectories are in frame {frame!r} but the robot base poses are given relative to "
                f"{config.bases.frame!r}; pass a base file (--base) whose `frame` is {frame!r}")
        bases = choose_bases(trajectories, config)
    arms = {hand: Arm(config, base) for hand, base in bases.items()}
    place = config.placement.enabled if place is None else place

    offset = np.zeros(3)
    placement = None
    if place:
        placement = search_placement({h: trajectories[h] for h in arms}, arms, config)
        offset = np.asarray(placement["offset_m"] if placement["found"] else np.zeros(3))

    checks = {hand: check_arm(trajectories[hand], arm, config, offset, progress=progress) for hand, arm in arms.items()}
    collision = None
    if len(checks) == 2:
        note = synchronise_time_scaling(checks["left"], checks["right"], config)
        for check in checks.values():
            check.timing_note = note
        if config.collision.enabled:
            collision = collision_check(checks["left"], checks["right"], arms, config)
        else:
            collision = {"checked": False, "model": "collisions between the arms are NOT checked (collision.enabled: false)"}
    elif len(checks) == 1:
        collision = {"checked": False, "model": "one arm: no arm-arm collision; the environment is not checked"}
    return FeasibilityReport(checks, frame, config, collision, placement)
