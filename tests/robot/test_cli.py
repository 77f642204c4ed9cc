import json

import numpy as np
import pytest
from click.testing import CliRunner

from handtraj.tensorpipe.cli import cli
from handtraj.tensorpipe.process.outputs import OutputError, read_trajectories, read_trajectory_csv

from .conftest import gentle_trajectory, write_output_folder


def test_robot_command_writes_feasibility_and_exports(tmp_path):
    out = write_output_folder(tmp_path / "out", {"left": gentle_trajectory(hand="left", centre=(0.25, 0.1, 1.2)),
                                                  "right": gentle_trajectory(centre=(-0.25, 0.1, 1.2))})
    result = CliRunner().invoke(cli, ["robot", str(out), "--export", "joint", "--export", "cartesian", "--export", "ros"])
    assert result.exit_code == 0, result.output
    assert "left hand: FEASIBLE" in result.output and "right hand: FEASIBLE" in result.output
    report = json.loads((out / "robot" / "feasibility.json").read_text())
    assert report["feasible"] and report["frame"] == "camera"
    assert report["hands"]["left"]["per_sample"]["verdict"] == ["ok"] * 12
    assert report["collision"]["checked"]
    for name in ("joints", "cartesian"):
        for hand in ("left", "right"):
            assert (out / "robot" / f"{name}_{hand}.csv").exists()
    assert (out / "robot" / "joint_trajectory_right_0.yaml").exists()
    cartesian = np.loadtxt(out / "robot" / "cartesian_right.csv", delimiter=",", comments="#", skiprows=3)
    assert cartesian.shape == (12, 8) and np.all(np.abs(cartesian[:, 2:5]) < 1500)  # mm


def test_robot_command_on_a_target_frame_asks_for_a_base_file(tmp_path):
    out = write_output_folder(tmp_path / "out", {"right": gentle_trajectory(frame="leather")}, frame="leather")
    result = CliRunner().invoke(cli, ["robot", str(out)])
    assert result.exit_code != 0
    assert "frame 'leather'" in result.output and "--base" in result.output
    base = tmp_path / "base.yaml"
    base.write_text("frame: leather\nsingle: {xyz_m: [0.0, 0.6, 1.6], rpy_deg: [90, 0, 0]}\n")
    assert CliRunner().invoke(cli, ["robot", str(out), "--base", str(base)]).exit_code == 0


def test_robot_command_reports_a_missing_folder_without_traceback(tmp_path):
    result = CliRunner().invoke(cli, ["robot", str(tmp_path / "nope")])
    assert result.exit_code != 0 and "not a folder" in result.output
    assert "Traceback" not in result.output


def test_reader_names_the_file_and_row(tmp_path):
    path = tmp_path / "trajectory_right.csv"
    path.write_text("t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid\n0,0,0,1,1,0,0,0,0,0,0,1\n0.1,0,0,1,2,0,0,0,0,0,0,1\n")
    with pytest.raises(OutputError, match=r"trajectory_right.csv, line 3: quaternion"):
        read_trajectory_csv(path)
    path.write_text("t,x,y,z\n0,0,0,1\n")
    with pytest.raises(OutputError, match="header must be t,x,y,z,qw"):
        read_trajectory_csv(path)
    path.write_text("t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid\n0.1,0,0,1,1,0,0,0,0,0,0,1\n0.1,0,0,1,1,0,0,0,0,0,0,1\n")
    with pytest.raises(OutputError, match="line 3: the time does not increase"):
        read_trajectory_csv(path)


def test_reader_keeps_going_past_a_bad_row(tmp_path):
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "metadata.json").write_text('{"frame": {"name": "camera"}}')
    (folder / "trajectory_left.csv").write_text(
        "t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid\n0,0,0,1,1,0,0,0,0,0,0,1\n0.1,zero,0,1,1,0,0,0,0,0,0,1\n"
        "0.2,0,0,1,1,0,0,0,0,0,0,0\n")
    trajectory = read_trajectories(folder, lenient=True)["left"]
    assert trajectory.bad_rows == [3]
    assert trajectory.valid.tolist() == [True, False]  # bad row dropped (no time), valid=0 kept as invalid


def test_reader_takes_the_frame_as_process_writes_it(tmp_path):
    """metadata.json's frame is a mapping with a name; a bare string is refused, naming the file."""
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "trajectory_left.csv").write_text("t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid\n0,0,0,1,1,0,0,0,0,0,0,1\n")
    (folder / "metadata.json").write_text('{"frame": {"name": "table", "camera_to_target": null}}')
    assert read_trajectories(folder)["left"].frame == "table"
    (folder / "metadata.json").write_text('{"frame": "table"}')
    with pytest.raises(OutputError, match="metadata.json: frame must be a mapping"):
        read_trajectories(folder)


def test_robot_command_points_to_placement_when_reach_fails(tmp_path):
    far = write_output_folder(tmp_path / "far", {"right": gentle_trajectory(centre=(-0.25, 0.1, 3.5))})
    result = CliRunner().invoke(cli, ["robot", str(far)])
    assert result.exit_code == 0, result.output
    assert "right hand: NOT feasible" in result.output and "unreachable" in result.output
    assert "hint: right fails on reach or joint ranges; `--place`" in result.output
    near = write_output_folder(tmp_path / "near", {"right": gentle_trajectory(centre=(-0.25, 0.1, 1.2))})
    assert "hint:" not in CliRunner().invoke(cli, ["robot", str(near)]).output


def test_robot_command_prints_no_nanobind_leak_report_at_exit(tmp_path):
    """roboticstoolbox's class-level caches kept its nanobind objects alive past nanobind's exit
    check when torch is imported too (kinematics._release_models frees them)."""
    import subprocess
    import sys

    out = write_output_folder(tmp_path / "out", {"right": gentle_trajectory(n=6)})
    code = ("import torch, sys; from handtraj.tensorpipe.cli import main; "
            f"sys.argv = ['tensorpipe', 'robot', {str(out)!r}]; main()")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "FEASIBLE" in result.stdout
    assert "nanobind" not in result.stderr, result.stderr[-2000:]
def test_robot_never_writes_over_a_users_file_or_into_a_session(tmp_path):
    out = write_output_folder(tmp_path / "out", {"right": gentle_trajectory(centre=(-0.25, 0.1, 1.2))})
    mine = tmp_path / "D"
    mine.mkdir()
    (mine / "feasibility.json").write_text("my notes")
    result = CliRunner().invoke(cli, ["robot", str(out), "--out", str(mine), "--force"])
    assert result.exit_code == 1 and "feasibility.json exists and was not written by tensorpipe" in result.output
    assert (mine / "feasibility.json").read_text() == "my notes"
    session = tmp_path / "session"
    session.mkdir()
    (session / "session.json").write_text("{}")
    result = CliRunner().invoke(cli, ["robot", str(out), "--out", str(session)])
    assert result.exit_code == 1 and "is a recorded session" in result.output
    assert sorted(p.name for p in session.iterdir()) == ["session.json"]
    # Its own earlier files: replaced with --force only.
    assert CliRunner().invoke(cli, ["robot", str(out)]).exit_code == 0
    again = CliRunner().invoke(cli, ["robot", str(out)])
    assert again.exit_code == 1 and "--force" in again.output
    assert CliRunner().invoke(cli, ["robot", str(out), "--force"]).exit_code == 0
