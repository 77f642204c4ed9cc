"""Robot stage: can a KUKA LBR iiwa 14 follow the hand trajectories? Feasibility, time scaling,
placement, two-arm collisions and exports (joint CSV, KUKA Cartesian, ROS 2 JointTrajectory).

roboticstoolbox-python (the ``robot`` extra) is imported only when a check runs.
"""

from .arm_check import REASONS, ArmCheck
from .config import RobotConfig, load_robot_config
from .feasibility import FeasibilityError, FeasibilityReport, check_feasibility
from .trajectory import Trajectory, read_processing_output, read_trajectory_csv

__all__ = [
    "REASONS", "ArmCheck", "FeasibilityError", "FeasibilityReport", "RobotConfig", "Trajectory",
    "check_feasibility", "load_robot_config", "read_processing_output", "read_trajectory_csv",
]
