from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.evaluate import vicon
from handtraj.tensorpipe.process.outputs import OutputError, read_trajectory_csv
from handtraj.tensorpipe.viz.inputs import VizInputError, frame_poses_camera, load_run, read_keypoints3d

from .conftest import FRAMES, T0, hand_poses


def test_trajectory_csv_round_trip(processed):
    trajectory = read_trajectory_csv(processed / "trajectory_left.csv")
    assert trajectory.position.shape == (len(trajectory), 3) and trajectory.valid.all()
    expected = hand_poses(trajectory.t, 0)[1]
    np.testing.assert_allclose(trajectory.rotation_matrices(), expected, atol=1e-6)


def test_rotation_matrices_match_scipy_and_hide_invalid(processed):
    trajectory = read_trajectory_csv(processed / "trajectory_right.csv")
    assert not trajectory.valid.all()
    matrices = trajectory.rotation_matrices()
    assert np.isnan(matrices[~trajectory.valid]).all()
    quaternion_xyzw = trajectory.quaternion[trajectory.valid][:, [1, 2, 3, 0]]
    np.testing.assert_allclose(matrices[trajectory.valid], Rotation.from_quat(quaternion_xyzw).as_matrix(), atol=1e-6)


def test_trajectory_csv_errors_name_file_and_line(tmp_path):
    path = tmp_path / "trajectory_left.csv"
    path.write_text("t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid\n0,0,0,1,1,0,0,0,0,0,0,1\n0.1,zero,0,1,1,0,0,0,0,0,0,1\n")
    with pytest.raises(OutputError, match=r"trajectory_left.csv, line 3"):
        read_trajectory_csv(path)
    path.write_text("t,x,y,z\n0,0,0,1\n")
    with pytest.raises(OutputError, match=r"header must be"):
        read_trajectory_csv(path)


def test_keypoints3d_errors_name_file_and_array(processed):
    path = processed / "keypoints3d.npz"
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["keypoints"] = arrays["keypoints"][:, :, :20]
    np.savez(path, **arrays)
    with pytest.raises(VizInputError, match=r"keypoints3d.npz: array 'keypoints' has shape \(16, 2, 20, 3\)"):
        read_keypoints3d(path)
    del arrays["uv"]
    np.savez(path, **arrays)
    with pytest.raises(VizInputError, match=r"keypoints3d.npz: lacks the arrays \['uv'\]"):
        read_keypoints3d(path)


def test_load_run_requires_metadata(tmp_path):
    with pytest.raises(VizInputError, match="metadata.json is missing"):
        load_run(tmp_path)
    with pytest.raises(VizInputError, match="does not exist"):
        load_run(tmp_path / "absent")


def test_damaged_optional_result_is_a_warning(processed):
    (processed / "evaluation" / "metrics.json").write_text("{not json")
    run = load_run(processed)
    assert run.evaluation is None and any("metrics.json" in w for w in run.warnings)


def test_frame_positions_by_time_absolute_and_relative(processed):
    from handtraj.tensorpipe.session import Session

    run = load_run(processed)
    session = Session.open(run.session_path())
    np.testing.assert_array_equal(run.frame_positions(session), np.arange(FRAMES))
    run.keypoints.positions = None  # an output without positions: the times must match
    np.testing.assert_array_equal(run.frame_positions(session), np.arange(FRAMES))
    run.keypoints.t = run.keypoints.t - T0  # a clock relative to the first frame
    np.testing.assert_array_equal(run.frame_positions(session), np.arange(FRAMES))
    run.keypoints.t = run.keypoints.t + 50.0  # no frame at these times
    assert (run.frame_positions(session) == -1).all()


def test_frame_poses_from_trajectories_when_raw_pose_absent(processed):
    run = load_run(processed)
    run.keypoints.raw_position = run.keypoints.raw_rotation = None
    positions, rotations = frame_poses_camera(run)
    expected = hand_poses(run.keypoints.t, 0)[1]
    np.testing.assert_allclose(rotations[:, 0], expected, atol=1e-6)
    assert np.isnan(positions[5:7, 1]).all()  # the right hand's gap stays a gap
    np.testing.assert_allclose(positions[:, 0], run.keypoints.keypoints[:, 0, 5], atol=1e-6)


def test_frame_poses_undo_output_transform(processed):
    """Output in a robot frame: poses come back into the camera frame for drawing."""
    run = load_run(processed)
    run.keypoints.raw_position = run.keypoints.raw_rotation = None
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    transform[:3, 3] = [0.5, -0.2, 1.0]
    for trajectory in run.trajectories.values():
        trajectory.quaternion[~trajectory.valid] = [1.0, 0.0, 0.0, 0.0]
        trajectory.position = trajectory.position @ transform[:3, :3].T + transform[:3, 3]
        rotation = Rotation.from_matrix(transform[:3, :3]) * Rotation.from_quat(trajectory.quaternion[:, [1, 2, 3, 0]])
        trajectory.quaternion = rotation.as_quat()[:, [3, 0, 1, 2]]
    run.metadata["frame"] = {"name": "robot_base", "camera_to_target": transform.tolist()}  # as process writes it
    positions, rotations = frame_poses_camera(run)
    np.testing.assert_allclose(positions[:, 0], run.keypoints.keypoints[:, 0, 5], atol=1e-6)
    np.testing.assert_allclose(rotations[:, 0], hand_poses(run.keypoints.t, 0)[1], atol=1e-6)


def test_ground_truth_read_from_session(processed):
    from .conftest import keypoints_at

    truth = load_run(processed).ground_truth()
    assert truth is not None and truth.in_camera_frame
    assert truth.position.shape == (len(truth.t), 2, 3) and truth.rotation is not None and truth.keypoints is not None
    np.testing.assert_allclose(truth.keypoints, keypoints_at(truth.t))
    np.testing.assert_allclose(truth.rotation[:, 0], hand_poses(truth.t, 0)[1])


def test_ground_truth_from_evaluation_lies_over_our_trajectory(processed_bare, tmp_path):
    """Known answer: Vicon markers = our hands moved by a known rigid transform and clock offset;
    undoing metrics.json's registration must give our camera-frame positions back."""
    import json

    import shutil

    from .conftest import keypoints_at

    shutil.rmtree(processed_bare.parent / "session" / "ground_truth")  # only the evaluation's truth remains
    rate, frames = 60.0, 70
    rotation = Rotation.from_euler("xyz", [90, 0, 30], degrees=True).as_matrix()
    translation = np.array([1.5, -0.4, 0.9])
    capture_t = np.arange(frames) / rate  # Vicon's clock starts at 0 ...
    offset = -T0  # ... ours at T0: t_truth = t_ours + offset
    ours = keypoints_at(capture_t - offset)[:, :, 5]
    truth_m = ours @ rotation.T + translation
    path = vicon.write_nexus_csv(tmp_path / "vicon.csv", rate, {"LFIN": truth_m[:, 0] * 1000, "RFIN": truth_m[:, 1] * 1000},
                                 first_frame=1)
    times = vicon.read_nexus_csv(path).times
    offset = float(times[0] - T0)
    ours = keypoints_at(times - offset)[:, :, 5]
    metrics = {"truth": str(path), "clock": {"offset_s": offset},
               "frame": {"rotation": rotation.tolist(), "translation_m": translation.tolist(), "scale": 1.0},
               "hands": {"left": {}, "right": {}}}
    (processed_bare / "evaluation").mkdir()
    (processed_bare / "evaluation" / "metrics.json").write_text(json.dumps(metrics))
    truth = load_run(processed_bare).ground_truth()
    assert truth is not None and not truth.in_camera_frame and truth.source == path
    np.testing.assert_allclose(truth.t, times - offset, atol=1e-9)
    np.testing.assert_allclose(truth.position, ours, atol=2e-6)  # Nexus CSV keeps micrometres


def test_broken_evaluation_truth_is_a_note(processed_bare):
    import json
    import shutil

    shutil.rmtree(processed_bare.parent / "session" / "ground_truth")
    (processed_bare / "evaluation").mkdir()
    (processed_bare / "evaluation" / "metrics.json").write_text(json.dumps({"truth": "/nonexistent.csv", "hands": {}}))
    run = load_run(processed_bare)
    assert run.ground_truth() is None and any("ground truth of the evaluation" in w for w in run.warnings)
