import csv

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.robot.export import (JOINT_NAMES, joint_trajectory_message, kuka_abc, kuka_frames,
                                              write_joint_csv, write_ros_yaml)


def test_kuka_abc_round_trips_through_scipy_zyx_intrinsic():
    rotations = Rotation.random(50, random_state=7)
    abc = kuka_abc(rotations.as_matrix())
    back = Rotation.from_euler("ZYX", abc, degrees=True)  # KUKA: Rz(A) Ry'(B) Rx''(C)
    np.testing.assert_allclose(back.as_matrix(), rotations.as_matrix(), atol=1e-9)
    assert np.all(np.abs(abc[:, 1]) <= 90)  # B in [-90, 90], A and C in [-180, 180]


def test_convention_kuka_a_b_c_are_about_z_then_new_y_then_new_x():
    a, b, c = 30.0, 20.0, 10.0
    rz = Rotation.from_euler("z", a, degrees=True).as_matrix()
    ry = Rotation.from_euler("y", b, degrees=True).as_matrix()
    rx = Rotation.from_euler("x", c, degrees=True).as_matrix()
    np.testing.assert_allclose(kuka_abc(rz @ ry @ rx), [a, b, c], atol=1e-9)


def test_kuka_frames_are_in_millimetres():
    pose = np.eye(4)
    pose[:3, 3] = [0.5, -0.25, 0.125]
    np.testing.assert_allclose(kuka_frames(pose[None])[0], [500, -250, 125, 0, 0, 0], atol=1e-9)


def test_joint_csv_has_header_segment_t_and_the_joint_names(tmp_path):
    t = np.array([0.0, 0.1])
    q = np.array([np.arange(7) * 0.1, np.arange(7) * 0.2])
    path = write_joint_csv(tmp_path / "joints.csv", t, q, comments=["hand right; verdict: feasible"])
    rows = list(csv.reader(path.open()))
    assert rows[0] == ["# hand right; verdict: feasible"]
    assert rows[1] == ["segment", "t", *JOINT_NAMES]
    np.testing.assert_allclose([float(v) for v in rows[2]], [0.0, 0.0, *np.arange(7) * 0.1])


def test_ros_joint_trajectory_yaml(tmp_path):
    t = np.array([1.0, 1.5, 2.25])
    q = np.repeat(0.8 * (t - 1.0)[:, None], 7, axis=1)  # 0.8 rad/s on every joint
    path = write_ros_yaml(tmp_path / "trajectory.yaml", t, q, frame_id="iiwa_base", comments=["segment 0"])
    assert path.read_text().startswith("# segment 0\n")
    message = yaml.safe_load(path.read_text())
    assert set(message) == {"header", "joint_names", "points"}
    assert message["joint_names"] == JOINT_NAMES and message["header"]["frame_id"] == "iiwa_base"
    assert [p["time_from_start"] for p in message["points"]] == [
        {"sec": 0, "nanosec": 0}, {"sec": 0, "nanosec": 500_000_000}, {"sec": 1, "nanosec": 250_000_000}]
    assert message["points"][1]["positions"] == pytest.approx([0.4] * 7)
    for point in message["points"]:
        assert point["velocities"] == pytest.approx([0.8] * 7)
        assert point["accelerations"] == pytest.approx([0.0] * 7, abs=1e-9)
        assert set(point) == {"positions", "velocities", "accelerations", "effort", "time_from_start"}


def test_ros_message_refuses_a_segment_with_a_hole():
    q = np.stack([np.zeros(7), np.full(7, np.nan), np.ones(7)])
    with pytest.raises(ValueError, match="finite"):
        joint_trajectory_message(np.array([0.0, 1.0, 2.0]), q)
