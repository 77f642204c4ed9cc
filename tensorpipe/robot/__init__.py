"""Robot stage: can a KUKA LBR iiwa 14 follow the hand trajectories? Feasibility, time scaling,
placement, two-arm collisions and exports (joint CSV, KUKA Cartesian, ROS 2 JointTrajectory).

roboticstoolbox-python (the ``robot`` extra) is imported only when a check runs.
"""

from .arm_check import REASONS, ArmCheck
from .config import RobotConfig, load_robot_config
from .feasibility import FeasibilityError, FeasibilityReport, check_feasibility

__all__ = [
    "REASONS", "ArmCheck", "FeasibilityError", "FeasibilityReport", "RobotConfig", "check_feasibility",
    "load_robot_config",
]
