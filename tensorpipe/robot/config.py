"""Settings of the robot stage (``configs/robot_iiwa14.yaml``), as frozen dataclasses.

Angles in the YAML are degrees (what data sheets print); the code converts once, in the
properties named ``*_rad``. Poses are ``xyz_m`` + ``rpy_deg`` = (roll, pitch, yaw) with the
project's convention ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (thesis eq. 3.6).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.config import ConfigError, bundled_config, deep_merge, from_mapping, read_yaml, require

__all__ = ["ConfigError", "RobotConfig", "load_robot_config", "pose_matrix"]

DEFAULT_CONFIG = "robot_iiwa14.yaml"
ARMS = ("iiwa14",)


def pose_matrix(xyz_m, rpy_deg) -> np.ndarray:
    """``(4, 4)`` homogeneous transform from a translation in metres and (roll, pitch, yaw) degrees."""
    roll, pitch, yaw = rpy_deg
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()
    matrix[:3, 3] = xyz_m
    return matrix


@dataclass(frozen=True)
class Pose:
    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def matrix(self) -> np.ndarray:
        return pose_matrix(self.xyz_m, self.rpy_deg)


@dataclass(frozen=True)
class ArmConfig:
    # the limits have no defaults: they come from the data sheet values in the YAML
    joint_limits_deg: tuple[tuple[float, float], ...]
    velocity_limits_deg_s: tuple[float, ...]
    acceleration_limits_deg_s2: tuple[float, ...]
    model: str = "iiwa14"
    flange_link: str = "tool0"
    limit_margin_deg: float = 2.0
    acceleration_window_s: float = 0.1

    def __post_init__(self) -> None:
        require(self.acceleration_window_s >= 0, "acceleration_window_s must not be negative")
        require(self.model in ARMS, f"model must be one of {list(ARMS)}, got {self.model!r}")
        n = len(self.joint_limits_deg)
        require(n == 7, f"joint_limits_deg needs 7 [low, high] pairs, got {n}")
        for i, (low, high) in enumerate(self.joint_limits_deg):
            require(low < high, f"joint_limits_deg[{i}]: low {low} must be below high {high}")
        for name in ("velocity_limits_deg_s", "acceleration_limits_deg_s2"):
            values = getattr(self, name)
            require(len(values) == n, f"{name} needs {n} values, got {len(values)}")
            require(all(v > 0 for v in values), f"{name} must be positive, got {list(values)}")
        require(self.limit_margin_deg >= 0, "limit_margin_deg must not be negative")

    @property
    def joint_limits_rad(self) -> np.ndarray:
        """``(7, 2)`` radians."""
        return np.deg2rad(np.asarray(self.joint_limits_deg, dtype=float))

    @property
    def velocity_limits_rad_s(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.velocity_limits_deg_s, dtype=float))

    @property
    def acceleration_limits_rad_s2(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.acceleration_limits_deg_s2, dtype=float))


@dataclass(frozen=True)
class ToolConfig:
    name: str = "OnRobot RG2"
    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.2)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hand_to_tool_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def flange_to_tcp(self) -> np.ndarray:
        """``(4, 4)`` TCP pose in the flange frame."""
        return pose_matrix(self.xyz_m, self.rpy_deg)

    @property
    def hand_to_tool(self) -> np.ndarray:
        """``(3, 3)`` rotation of the TCP frame in the hand frame."""
        return pose_matrix((0, 0, 0), self.hand_to_tool_rpy_deg)[:3, :3]


@dataclass(frozen=True)
class BasesConfig:
    frame: str = "camera"
    left: Pose = field(default_factory=Pose)
    right: Pose = field(default_factory=Pose)
    single: Pose = field(default_factory=Pose)


@dataclass(frozen=True)
class IkConfig:
    position_tolerance_m: float = 0.001
    orientation_tolerance_deg: float = 0.5
    iterations: int = 50
    searches: int = 50
    max_joint_step_deg: float = 30.0
    start_deg: tuple[float, ...] = (0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0)
    candidates: int = 8
    seed: int = 0
    null_space_steps: int = 3
    null_space_influence_deg: float = 30.0
    null_space_step_deg: float = 2.0
    repair_samples: int = 100
    start_lookahead_samples: int = 300
    max_target_rotation_step_deg: float = 30.0
    max_target_position_step_m: float = 0.1

    def __post_init__(self) -> None:
        require(self.position_tolerance_m > 0, "position_tolerance_m must be positive")
        require(self.orientation_tolerance_deg > 0, "orientation_tolerance_deg must be positive")
        require(self.iterations >= 1 and self.searches >= 1, "iterations and searches must be >= 1")
        require(self.max_joint_step_deg > 0, "max_joint_step_deg must be positive")
        require(len(self.start_deg) == 7, f"start_deg needs 7 angles, got {len(self.start_deg)}")
        require(self.candidates >= 1, "candidates must be >= 1")
        require(self.null_space_steps >= 0, "null_space_steps must not be negative (0 = no self-motion)")
        require(self.null_space_influence_deg > 0 and self.null_space_step_deg > 0,
                "null_space_influence_deg and null_space_step_deg must be positive")
        require(self.max_target_rotation_step_deg > 0 and self.max_target_position_step_m > 0,
                "max_target_rotation_step_deg and max_target_position_step_m must be positive")
        require(self.start_lookahead_samples >= 1, "start_lookahead_samples must be >= 1")
        require(self.repair_samples >= 0, "repair_samples must not be negative (0 = no re-solving)")


@dataclass(frozen=True)
class SingularityConfig:
    manipulability_min: float = 0.005

    def __post_init__(self) -> None:
        require(self.manipulability_min >= 0, "manipulability_min must not be negative")


TIME_SCALING_METHODS = ("toppra", "stretch")


@dataclass(frozen=True)
class TimeScalingConfig:
    enabled: bool = True
    method: str = "toppra"
    max_iterations: int = 50
    smoothing_samples: int = 5

    def __post_init__(self) -> None:
        require(self.method in TIME_SCALING_METHODS, f"method must be one of {list(TIME_SCALING_METHODS)}, got {self.method!r}")
        require(self.max_iterations >= 1, "max_iterations must be >= 1")
        require(self.smoothing_samples >= 1, "smoothing_samples must be >= 1")


@dataclass(frozen=True)
class PlacementConfig:
    enabled: bool = False
    step_m: float = 0.05
    range_m: float = 0.4
    max_candidates: int = 400
    check_samples: int = 40
    max_seconds: float = 120.0

    def __post_init__(self) -> None:
        require(self.max_seconds > 0, "max_seconds must be positive")
        require(self.step_m > 0 and self.range_m >= 0, "step_m must be positive, range_m >= 0")
        require(self.max_candidates >= 1 and self.check_samples >= 2, "max_candidates >= 1, check_samples >= 2")


@dataclass(frozen=True)
class CollisionConfig:
    enabled: bool = True
    link_radius_m: float = 0.075
    tool_radius_m: float = 0.05
    time_tolerance_s: float = 0.005

    def __post_init__(self) -> None:
        require(self.link_radius_m >= 0 and self.tool_radius_m >= 0, "capsule radii must not be negative")


#: joint names per naming scheme: ROS-Industrial's kuka_experimental URDF (the model used here)
#: and the iiwa_stack / lbr_fri_ros2_stack descriptions
JOINT_NAMES = {
    "joint_a": tuple(f"joint_a{i}" for i in range(1, 8)),
    "iiwa_joint": tuple(f"iiwa_joint_{i}" for i in range(1, 8)),
}


@dataclass(frozen=True)
class GripperConfig:
    """A two-finger gripper's finger joint, commanded from the hand's aperture (thumb tip to
    index tip, metres): apertures at or below ``aperture_closed_m`` give ``position_closed``, at or
    above ``aperture_open_m`` give ``position_open``, linear in between."""

    joint_name: str = "finger_width"
    aperture_closed_m: float = 0.02
    aperture_open_m: float = 0.10
    position_closed: float = 0.0
    position_open: float = 0.11

    def __post_init__(self) -> None:
        require(bool(self.joint_name), "gripper.joint_name must not be empty")
        require(self.aperture_open_m > self.aperture_closed_m >= 0,
                "gripper: need 0 <= aperture_closed_m < aperture_open_m")

    def position(self, aperture_m: np.ndarray) -> np.ndarray:
        """``(N,)`` metres of hand aperture -> ``(N,)`` finger joint positions (NaN stays NaN)."""
        span = self.aperture_open_m - self.aperture_closed_m
        opening = np.clip((np.asarray(aperture_m, dtype=float) - self.aperture_closed_m) / span, 0.0, 1.0)
        return self.position_closed + opening * (self.position_open - self.position_closed)


@dataclass(frozen=True)
class ExportConfig:
    frame_id: str = "base_link"
    joint_names: str = "joint_a"
    gripper: GripperConfig = field(default_factory=GripperConfig)

    def __post_init__(self) -> None:
        require(self.joint_names in JOINT_NAMES, f"joint_names must be one of {list(JOINT_NAMES)}, got {self.joint_names!r}")

    @property
    def names(self) -> list[str]:
        return list(JOINT_NAMES[self.joint_names])


@dataclass(frozen=True)
class RobotConfig:
    arm: ArmConfig
    tool: ToolConfig = field(default_factory=ToolConfig)
    bases: BasesConfig = field(default_factory=BasesConfig)
    ik: IkConfig = field(default_factory=IkConfig)
    singularity: SingularityConfig = field(default_factory=SingularityConfig)
    time_scaling: TimeScalingConfig = field(default_factory=TimeScalingConfig)
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    collision: CollisionConfig = field(default_factory=CollisionConfig)
    export: ExportConfig = field(default_factory=ExportConfig)

    def with_(self, **sections: Any) -> "RobotConfig":
        """A copy with whole sections replaced (``config.with_(placement=...)``)."""
        return replace(self, **sections)


_SECTIONS = {"bases": BasesConfig, "tool": ToolConfig}


def load_robot_config(
    path: Optional[str | Path] = None,
    *,
    base_file: Optional[str | Path] = None,
    tcp_file: Optional[str | Path] = None,
    overrides: Optional[Mapping[str, Any]] = None,
) -> RobotConfig:
    """The bundled ``robot_iiwa14.yaml``, then ``path``, ``base_file`` (the ``bases`` section),
    ``tcp_file`` (the ``tool`` section) and ``overrides`` laid over it.

    Raises:
        ConfigError: naming the file and the dotted key that is wrong.
    """
    data = bundled_config(DEFAULT_CONFIG)
    where = f"config ({DEFAULT_CONFIG})"
    if path is not None:
        data = deep_merge(data, read_yaml(path))
        where = f"config ({path})"
    for section, file in (("bases", base_file), ("tool", tcp_file)):
        if file is None:
            continue
        extra = read_yaml(file)
        if section in extra and len(extra) == 1:  # a full config file holding just that section
            extra = extra[section]
        # validate against the section's schema first, so the error names this file
        from_mapping(_SECTIONS[section], deep_merge(data[section], extra), str(file))
        data = deep_merge(data, {section: extra})
    if overrides:
        data = deep_merge(data, overrides)
    return from_mapping(RobotConfig, data, where)
