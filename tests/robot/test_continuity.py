"""IK along a path must stay on one continuous branch when one exists (the demo's left-arm "jumps").

Ground truth: the targets are FK of a known smooth joint path inside the iiwa's ranges, so a
continuous answer exists. The warm start is put on the other shoulder branch of the first pose,
(A1 + 180, -A2, A3 + 180, ...): the same flange pose (A1-A2-A3 is a Z-Y-Z spherical shoulder),
and on that branch A1 runs into its +170 degree end while the true path sweeps A1 further. A
plain warm-started track has to flip branch there (a ~180 degree jump); the fixed IK re-solves
the path on the branch that passes.
"""

import numpy as np
import pytest

from handtraj.tensorpipe.robot.feasibility import check_feasibility
from handtraj.tensorpipe.robot.kinematics import IK_OK, Arm, rotation_angle
from handtraj.tensorpipe.process.outputs import Trajectory


def _true_path(n: int = 40) -> np.ndarray:
    """``(n, 7)`` radians: A1 sweeps -30 -> +30 degrees, the rest moves gently, all well inside."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    start = np.array([-30.0, 40.0, 20.0, -70.0, 10.0, 60.0, 0.0])
    end = np.array([30.0, 50.0, 10.0, -80.0, -10.0, 70.0, 20.0])
    return np.deg2rad(start + s * (end - start))


def _shoulder_flipped(q: np.ndarray) -> np.ndarray:
    flipped = q.copy()
    flipped[0] += np.pi
    flipped[1] = -q[1]
    flipped[2] += np.pi
    return np.pi - np.mod(np.pi - flipped, 2 * np.pi)


def test_shoulder_flip_is_the_same_pose(robot_config):
    """Same orientation exactly; the position within a millimetre (the URDF's A1 and A3 axes are
    offset by a fraction of a millimetre), so it is a warm start on the other branch."""
    arm = Arm(robot_config, np.eye(4))
    q = _true_path()[0]
    same, flipped = arm.fk_flange_base(q)[0], arm.fk_flange_base(_shoulder_flipped(q))[0]
    np.testing.assert_allclose(flipped[:3, :3], same[:3, :3], atol=1e-9)
    assert np.linalg.norm(flipped[:3, 3] - same[:3, 3]) < 1e-3


def test_warm_start_on_a_dead_end_branch_is_resolved_without_a_jump(robot_config):
    arm = Arm(robot_config, np.eye(4))
    q_true = _true_path()
    targets = arm.fk(q_true)
    flipped = _shoulder_flipped(q_true[0])  # A1 = 150 degrees: +30 more and it is past 170
    assert np.degrees(flipped[0]) + 60 > robot_config.arm.joint_limits_deg[0][1]

    result = arm.ik(targets, q_start=flipped)
    assert np.all(result.status == IK_OK)
    steps = np.degrees(np.max(np.abs(np.diff(result.q, axis=0)), axis=1))
    assert steps.max() < robot_config.ik.max_joint_step_deg  # fails without the repair: ~180 deg
    assert steps.max() < 5.0  # and it is a smooth path, not a row of 29-degree steps
    reached = arm.fk(result.q)  # every answer is a verified pose on the path
    np.testing.assert_allclose(reached[:, :3, 3], targets[:, :3, 3], atol=robot_config.ik.position_tolerance_m)
    assert np.degrees(rotation_angle(reached[:, :3, :3], targets[:, :3, :3])).max() < robot_config.ik.orientation_tolerance_deg
    assert result.track_breaks >= 1


def test_smooth_reachable_path_is_judged_without_jumps(robot_config):
    """The same through check_feasibility: a smooth, reachable path is judged without jumps."""
    arm = Arm(robot_config, robot_config.bases.single.matrix)
    q_true = _true_path()
    trajectory = Trajectory.from_matrices(np.arange(len(q_true)) / 30.0, arm.fk(q_true))
    check = check_feasibility({"right": trajectory}, robot_config).arms["right"]
    assert check.summary()["counts"]["jump"] == 0
    assert check.summary()["counts"]["target_jump"] == 0
    assert np.nanmax(check.joint_step_deg) < robot_config.ik.max_joint_step_deg


def test_self_motion_leaves_the_range_end_and_holds_the_pose(robot_config):
    arm = Arm(robot_config, np.eye(4))
    q = np.deg2rad([160.0, 40.0, 20.0, -70.0, 10.0, 60.0, 0.0])  # A1 10 degrees from its end
    target = arm.fk_flange_base(q)[0]
    refined = arm._refine(q, target)
    assert arm._limit_cost(refined) < arm._limit_cost(q)
    assert np.degrees(refined[0]) < 160.0  # A1 moved away from +170 ...
    reached = arm.fk_flange_base(refined)[0]  # ... and the flange did not move
    assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < robot_config.ik.position_tolerance_m
    assert np.degrees(rotation_angle(reached[:3, :3], target[:3, :3])) < robot_config.ik.orientation_tolerance_deg
    step = np.degrees(np.max(np.abs(refined - q)))
    assert step <= robot_config.ik.null_space_steps * robot_config.ik.null_space_step_deg + 0.5


def test_choice_of_candidates_matches_brute_force(robot_config):
    """The dynamic programme of Arm._choose against trying every sequence (plain reference)."""
    import itertools

    arm = Arm(robot_config, np.eye(4))
    rng = np.random.default_rng(3)
    rows = np.array([0, 1, 2, 4, 5])  # row 3 unsolved: the move 2 -> 4 spans two intervals
    t = np.arange(6) / 100.0  # (N,) seconds of all samples, 100 Hz
    limits = arm.limits
    candidates = []
    for count in (2, 3, 1, 3, 2):
        options = [rng.uniform(limits[:, 0] * 0.3, limits[:, 1] * 0.3) for _ in range(count)]
        candidates.append(options)
    candidates[2].append(limits[:, 1] - 1e-3)  # one candidate at a range end
    v_max = robot_config.arm.velocity_limits_rad_s

    def cost(sequence):
        total = 1e3 * sum(arm._near_limit(q) for q in sequence)
        for k in range(1, len(sequence)):
            move = np.abs(sequence[k] - sequence[k - 1])
            gap = rows[k] - rows[k - 1]
            total += 1e6 * (np.degrees(move.max()) / gap > robot_config.ik.max_joint_step_deg)
            total += max(t[rows[k]] - t[rows[k - 1]], float(np.max(move / v_max)))
        return total

    best = min(itertools.product(*candidates), key=cost)
    chosen = arm._choose(rows, [list(c) for c in candidates], t)
    assert cost(chosen) == pytest.approx(cost(best))
    for got, want in zip(chosen, best):
        np.testing.assert_array_equal(got, want)
