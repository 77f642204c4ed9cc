import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.robot.arm_check import BIT, segments
from handtraj.tensorpipe.robot.feasibility import FeasibilityError, check_feasibility
from handtraj.tensorpipe.process.outputs import Trajectory

from .conftest import gentle_trajectory


def _with_rotation(trajectory: Trajectory, rotations: Rotation) -> Trajectory:
    """The same positions with the hand turned by ``rotations`` about its own axes."""
    matrices = trajectory.matrices()
    matrices[:, :3, :3] = matrices[:, :3, :3] @ rotations.as_matrix()
    return Trajectory.from_matrices(trajectory.t, matrices, trajectory.valid, trajectory.frame, trajectory.hand)


def test_slow_circle_in_front_of_the_arm_is_feasible(robot_config):
    report = check_feasibility({"right": gentle_trajectory()}, robot_config)
    check = report.arms["right"]
    assert report.feasible, check.summary()["segments"]
    assert check.verdicts() == ["ok"] * 12
    assert check.summary()["max_ik_position_error_m"] < 1e-3


@pytest.mark.parametrize("axis", ["z", "x"])
def test_thesis_orientation_flip_is_flagged_before_the_robot_meets_it(robot_config, axis):
    """Thesis section 5.2 / Figure 72: hand frames flipped by 180 degrees between samples sent
    the simulated iiwa into joint limits or a singularity, found only in CoppeliaSim. Here the
    flip sample is flagged and nothing before it."""
    trajectory = gentle_trajectory()
    angles = np.where(np.arange(12) >= 6, 180.0, 0.0)
    flipped = _with_rotation(trajectory, Rotation.from_euler(axis, angles[:, None], degrees=True))
    check = check_feasibility({"right": flipped}, robot_config).arms["right"]
    assert not check.feasible
    assert check.verdicts()[:6] == ["ok"] * 6
    # the arm would swing ~130-180 degrees between two samples because the input turned 180: a
    # discontinuity of the target, reported as such (not as an IK branch flip)
    assert "target_jump" in check.verdicts()[6].split("+")
    assert "jump" not in check.verdicts()[6].split("+")
    assert [s["start_index"] for s in check.summary()["segments"] if s["reason"] == "target_jump"] == [6]
    assert not check.feasible_after_time_scaling  # slowing down does not fix a flip


def test_unreachable_samples_form_a_segment(robot_config):
    trajectory = gentle_trajectory()
    trajectory.position[5:8, 2] += 1.5  # 1.5 m further from the camera: out of reach
    check = check_feasibility({"right": trajectory}, robot_config).arms["right"]
    found = [s for s in check.summary()["segments"] if s["reason"] == "unreachable"]
    assert [(s["start_index"], s["end_index"]) for s in found] == [(5, 7)]
    assert check.verdicts()[4] == "ok"


def test_speed_only_failure_is_fixed_by_time_scaling(robot_config):
    n = 16
    trajectory = gentle_trajectory(n=n, rate_hz=30.0)
    trajectory.position[:] = trajectory.position[0]  # hold still, spin about the gripper axis
    spin = np.linspace(0.0, 120.0, n)  # 8 deg per 1/30 s = 240 deg/s on A7 (limit 135)
    check = check_feasibility({"right": _with_rotation(trajectory, Rotation.from_euler("z", spin[:, None], degrees=True))},
                              robot_config).arms["right"]
    summary = check.summary()
    assert summary["counts"]["speed"] > 0
    assert check.geometric_failures() == 0
    assert summary["feasible_after_time_scaling"] and summary["time_scaling_succeeded"]
    assert summary["scaled_duration_s"] > 1.5 * summary["duration_s"]  # A7 alone would need 240/135
    assert summary["max_target_angular_speed_deg_s"] == pytest.approx(240.0, rel=1e-6)  # the input's own rate
    assert summary["max_target_speed_m_s"] == pytest.approx(0.0, abs=1e-9)
    velocity = np.diff(check.q, axis=0) / np.diff(check.timing.t)[:, None]
    assert np.all(np.abs(velocity) <= robot_config.arm.velocity_limits_rad_s + 1e-9)


def test_invalid_samples_are_not_checked(robot_config):
    trajectory = gentle_trajectory()
    trajectory.valid[3] = False
    check = check_feasibility({"right": trajectory}, robot_config).arms["right"]
    assert check.verdicts()[3] == "not_checked"
    assert check.summary()["checked"] == 11


def test_two_arms_on_top_of_each_other_collide_and_apart_they_do_not(robot_config):
    left, right = gentle_trajectory(hand="left", centre=(0.25, 0.1, 1.2)), gentle_trajectory(hand="right", centre=(-0.25, 0.1, 1.2))
    apart = check_feasibility({"left": left, "right": right}, robot_config)
    assert apart.collision["checked"] and apart.collision["min_clearance_m"] > 0
    assert apart.collision["segments"] == []

    base = robot_config.bases.single.matrix
    shifted = base.copy()
    shifted[0, 3] += 0.05
    near = gentle_trajectory(hand="left", centre=(0.05, 0.1, 1.2))
    same = check_feasibility({"left": near, "right": gentle_trajectory()}, robot_config,
                             bases={"left": shifted, "right": base})
    assert same.collision["min_clearance_m"] < 0
    assert all("collision" in v for v in same.arms["left"].verdicts())


def test_frame_mismatch_is_refused(robot_config):
    with pytest.raises(FeasibilityError, match="frame 'leather'"):
        check_feasibility({"right": gentle_trajectory(frame="leather")}, robot_config)


def test_placement_finds_a_translation_for_an_out_of_reach_demonstration(robot_config):
    from handtraj.tensorpipe.robot.config import PlacementConfig

    config = robot_config.with_(placement=PlacementConfig(enabled=True, step_m=0.25, range_m=0.5, check_samples=3))
    trajectory = gentle_trajectory(n=8)
    trajectory.position[:, 2] -= 0.5  # 0.5 m towards the camera: beyond the arm's reach
    assert not check_feasibility({"right": trajectory}, robot_config).feasible_after_time_scaling
    report = check_feasibility({"right": trajectory}, config)
    assert report.placement["found"]
    assert report.placement["offset_m"][2] > 0  # moved back towards the robot
    assert report.arms["right"].geometric_failures() == 0


def test_segments_of_reason_bits():
    flags = np.array([0, BIT["speed"], BIT["speed"] | BIT["singularity"], 0, BIT["speed"]])
    found = segments(flags, np.arange(5) * 0.1)
    assert [(s["reason"], s["start_index"], s["end_index"]) for s in found] == [
        ("speed", 1, 2), ("singularity", 2, 2), ("speed", 4, 4)]


def test_two_hands_are_slowed_down_together(robot_config):
    n = 16
    left = gentle_trajectory(n=n, rate_hz=30.0, hand="left", centre=(0.25, 0.1, 1.2))
    left.position[:] = left.position[0]
    spinning = _with_rotation(left, Rotation.from_euler("z", np.linspace(0, 120, n)[:, None], degrees=True))
    still = gentle_trajectory(n=n, rate_hz=30.0, centre=(-0.25, 0.1, 1.2))
    still.position[:] = still.position[0]
    report = check_feasibility({"left": spinning, "right": still}, robot_config)
    left_check, right_check = report.arms["left"], report.arms["right"]
    assert left_check.summary()["counts"]["speed"] > 0 and right_check.summary()["counts"]["speed"] == 0
    np.testing.assert_allclose(left_check.timing.t, right_check.timing.t)
    assert report.feasible_after_time_scaling
    assert "synchronised" in left_check.summary()["time_scaling_note"]


def test_the_move_across_invalid_samples_is_checked_too(robot_config):
    trajectory = gentle_trajectory(n=12, rate_hz=30.0)
    trajectory.position[:] = trajectory.position[0]
    trajectory.position[7:, 0] += 0.25  # 25 cm while the hand was not seen for 0.1 s
    trajectory.valid[5:7] = False
    check = check_feasibility({"right": trajectory}, robot_config).arms["right"]
    verdicts = check.verdicts()
    assert verdicts[5] == verdicts[6] == "not_checked"
    assert "speed" in verdicts[4] and "speed" in verdicts[7]
    assert verdicts[:2] == ["ok"] * 2  # (the 0.1 s acceleration window reaches sample 3 into the move)
