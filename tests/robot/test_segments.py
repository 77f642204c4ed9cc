"""Exports per feasible segment: never across a hole, nothing for an infeasible verdict unless
asked, the verdict in the files, configurable names and frame, a gripper joint from the aperture,
and verdicts that do not depend on the run."""

import json

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from handtraj.tensorpipe.cli import cli
from handtraj.tensorpipe.robot.config import load_robot_config
from handtraj.tensorpipe.robot.export import export_report, feasible_segments, refused_hands
from handtraj.tensorpipe.robot.arm_check import check_arm
from handtraj.tensorpipe.robot.feasibility import check_feasibility
from handtraj.tensorpipe.robot.kinematics import Arm
from handtraj.tensorpipe.process.outputs import POSE_COLUMNS as COLUMNS, read_trajectories

from .conftest import gentle_trajectory, write_output_folder


def _holed(hand="right", centre=(-0.25, 0.1, 1.2)):
    trajectory = gentle_trajectory(n=16, hand=hand, centre=centre)
    trajectory.valid[6:9] = False  # a hole of three samples
    return trajectory


def test_segments_stop_at_a_hole_and_each_gets_its_own_trajectory(tmp_path, robot_config):
    trajectories = {"right": _holed()}
    report = check_feasibility(trajectories, robot_config)
    check = report.arms["right"]
    assert check.feasible
    pieces = feasible_segments(check)
    assert [(s.start, s.stop) for s in pieces] == [(0, 6), (9, 16)]
    files = export_report(report, trajectories, tmp_path, ("joint", "ros"))
    names = sorted(f.name for f in files)
    assert names == ["joint_trajectory_right_0.yaml", "joint_trajectory_right_1.yaml", "joints_right.csv",
                     "segments_right.json"]
    t = check.t
    for k, (start, stop) in enumerate([(0, 6), (9, 16)]):
        message = yaml.safe_load((tmp_path / f"joint_trajectory_right_{k}.yaml").read_text())
        assert len(message["points"]) == stop - start  # nothing from the hole
        np.testing.assert_allclose(message["points"][0]["positions"], check.q[start])
        np.testing.assert_allclose(message["points"][-1]["positions"], check.q[stop - 1])
        assert message["header"]["frame_id"] == "base_link"
        last = message["points"][-1]["time_from_start"]
        assert last["sec"] + last["nanosec"] * 1e-9 == pytest.approx(t[stop - 1] - t[start])
        # velocities from this segment alone: the last point's equals its last interval's
        expected = (check.q[stop - 1] - check.q[stop - 2]) / (t[stop - 1] - t[stop - 2])
        np.testing.assert_allclose(message["points"][-1]["velocities"], expected, atol=1e-9)
        assert len(message["points"][0]["accelerations"]) == 7
    table = np.loadtxt(tmp_path / "joints_right.csv", delimiter=",", comments="#", skiprows=3)
    assert table.shape == (13, 9) and np.isfinite(table).all()
    assert list(table[:, 0]) == [0] * 6 + [1] * 7
    manifest = json.loads((tmp_path / "segments_right.json").read_text())
    assert manifest["verdict"] == "feasible"
    assert [(s["t_start_s"], s["t_end_s"]) for s in manifest["segments"]] == [(t[0], t[5]), (t[9], t[15])]


def test_nothing_is_exported_for_an_infeasible_verdict_unless_asked(tmp_path):
    far = gentle_trajectory(centre=(0.0, 0.1, 4.0))  # 2.3 m beyond the base: unreachable
    far.position[:4] = gentle_trajectory(centre=(-0.0, 0.1, 1.2)).position[:4]  # a reachable start
    out = write_output_folder(tmp_path / "out", {"right": far})
    result = CliRunner().invoke(cli, ["robot", str(out), "--export", "joint", "--export", "ros"])
    assert result.exit_code == 1
    assert "NOT feasible, nothing exported" in result.output
    assert sorted(p.name for p in (out / "robot").iterdir() if not p.name.startswith(".")) == ["feasibility.json"]

    result = CliRunner().invoke(cli, ["robot", str(out), "--export", "joint", "--export", "ros", "--allow-infeasible",
                                      "--force"])
    assert result.exit_code == 0, result.output
    text = (out / "robot" / "joints_right.csv").read_text()
    assert text.startswith("# hand right; verdict: NOT feasible") and "--allow-infeasible" in text
    manifest = json.loads((out / "robot" / "segments_right.json").read_text())
    assert manifest["exported_with_allow_infeasible"] and not manifest["feasible"]
    table = np.loadtxt(out / "robot" / "joints_right.csv", delimiter=",", comments="#", skiprows=4, ndmin=2)
    assert np.isfinite(table).all() and len(table) <= 4  # only samples that passed
    for path in (out / "robot").glob("joint_trajectory_right_*.yaml"):
        assert "verdict: NOT feasible" in path.read_text()


def test_joint_names_and_frame_come_from_the_settings(tmp_path):
    out = write_output_folder(tmp_path / "out", {"right": gentle_trajectory()})
    config = tmp_path / "robot.yaml"
    config.write_text("export: {frame_id: iiwa_link_0}\n")
    result = CliRunner().invoke(cli, ["robot", str(out), "--export", "ros", "--export", "joint",
                                      "--joint-names", "iiwa_joint", "--config", str(config)])
    assert result.exit_code == 0, result.output
    message = yaml.safe_load((out / "robot" / "joint_trajectory_right_0.yaml").read_text())
    assert message["joint_names"] == [f"iiwa_joint_{i}" for i in range(1, 8)]
    assert message["header"]["frame_id"] == "iiwa_link_0"
    assert (out / "robot" / "joints_right.csv").read_text().splitlines()[2].startswith("segment,t,iiwa_joint_1,")


def test_gripper_joint_from_the_aperture_column(tmp_path):
    out = write_output_folder(tmp_path / "out", {"right": gentle_trajectory()})
    path = out / "trajectory_right.csv"
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS)
    aperture = np.linspace(0.0, 0.12, len(lines) - 1)  # metres: closed .. wider than fully open
    grasp = (aperture < 0.05).astype(int)
    rows = [lines[0] + ",aperture,grasp"] + [f"{line},{a:.4f},{g}" for line, a, g in zip(lines[1:], aperture, grasp)]
    path.write_text("\n".join(rows) + "\n")
    trajectory = read_trajectories(out)["right"]
    np.testing.assert_allclose(trajectory.aperture, aperture, atol=1e-4)

    result = CliRunner().invoke(cli, ["robot", str(out), "--export", "ros", "--export", "joint"])
    assert result.exit_code == 0, result.output
    gripper = load_robot_config().export.gripper
    expected = np.clip((aperture - gripper.aperture_closed_m) / (gripper.aperture_open_m - gripper.aperture_closed_m), 0, 1)
    expected = gripper.position_closed + expected * (gripper.position_open - gripper.position_closed)
    message = yaml.safe_load((out / "robot" / "joint_trajectory_right_0.yaml").read_text())
    assert message["joint_names"][-1] == "finger_width" and len(message["joint_names"]) == 8
    np.testing.assert_allclose([p["positions"][-1] for p in message["points"]], expected, atol=2e-4)
    header = (out / "robot" / "joints_right.csv").read_text().splitlines()[2].split(",")
    assert header[-2:] == ["finger_width", "grasp"]
    table = np.loadtxt(out / "robot" / "joints_right.csv", delimiter=",", comments="#", skiprows=3)
    np.testing.assert_allclose(table[:, -2], expected, atol=2e-4)
    np.testing.assert_array_equal(table[:, -1], grasp)


def test_without_gripper_columns_the_exports_have_the_arm_joints_only(tmp_path, robot_config):
    trajectories = {"right": gentle_trajectory()}
    report = check_feasibility(trajectories, robot_config)
    export_report(report, trajectories, tmp_path, ("ros", "joint"))
    message = yaml.safe_load((tmp_path / "joint_trajectory_right_0.yaml").read_text())
    assert len(message["joint_names"]) == 7
    assert (tmp_path / "joints_right.csv").read_text().splitlines()[2].split(",")[-1] == "joint_a7"
    assert refused_hands(report) == []


def test_verdicts_are_the_same_on_every_run_and_after_other_solves(robot_config):
    # reach's edge: the warm start fails at some samples and the random restarts decide
    trajectory = gentle_trajectory(n=10, centre=(0.0, 0.1, 2.35))
    first = check_feasibility({"right": trajectory}, robot_config)
    # the same arm solving the same samples again (its random restarts are drawn per target)
    arm = Arm(robot_config, robot_config.bases.single.matrix)
    again = [check_arm(trajectory, arm, robot_config) for _ in range(2)]
    for other in [*again, check_feasibility({"right": trajectory}, robot_config).arms["right"]]:
        np.testing.assert_array_equal(first.arms["right"].flags, other.flags)
        np.testing.assert_array_equal(first.arms["right"].q, other.q)
        assert first.arms["right"].verdicts() == other.verdicts()


def test_a_later_run_leaves_no_stale_segment_behind(tmp_path, robot_config):
    trajectories = {"right": _holed()}
    report = check_feasibility(trajectories, robot_config)
    export_report(report, trajectories, tmp_path, ("ros", "joint"))
    assert (tmp_path / "joint_trajectory_right_1.yaml").exists()
    (tmp_path / "notes.yaml").write_text("mine\n")  # not ours: never touched
    whole = {"right": gentle_trajectory(n=16, centre=(-0.25, 0.1, 1.2))}  # no hole: one segment
    export_report(check_feasibility(whole, robot_config), whole, tmp_path, ("ros", "joint"))
    assert not (tmp_path / "joint_trajectory_right_1.yaml").exists()
    assert (tmp_path / "joint_trajectory_right_0.yaml").exists() and (tmp_path / "notes.yaml").exists()
    # now the verdict is NOT feasible: every earlier export of that hand goes
    far = {"right": gentle_trajectory(centre=(0.0, 0.1, 4.0))}
    assert export_report(check_feasibility(far, robot_config), far, tmp_path, ("ros", "joint")) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.yaml"]
