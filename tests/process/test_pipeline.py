"""End to end on an exact synthetic session, the tensor API, and the bad input of issue 5."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from handtraj.kernels.camera import PinholeCamera, project
from handtraj.kernels.orientation import (
    frames_from_keypoints,
    quaternion_to_rotation,
    rotation_angle_between,
    rotation_to_quaternion,
)
from handtraj.kernels.resample import resample_positions, resample_rotations
from handtraj.tensorpipe.config import ConfigError, load_processing_config
from handtraj.tensorpipe.keypoints.store import KeypointSet, KeypointStoreError, write_keypoints
from handtraj.tensorpipe.process import outputs
from handtraj.tensorpipe.process.pipeline import (
    ProcessWarning,
    lift_keypoints,
    run_process,
    trajectories_from_keypoints,
)
from .synthetic import make_scene, render_depth, write_scene_session


class Truth:
    def __init__(self, t, position, rotation):
        self.t, self.position, self.rotation = t, position, rotation


def truth_trajectory(scene, t_query) -> Truth:
    """Exact position ``(N, 2, 3)`` / rotation ``(N, 2, 3, 3)`` of both hands at ``t_query`` (linear / slerp
    between the exact frames, fine at 15 Hz for this slow motion)."""
    points = torch.from_numpy(scene.points)
    R, _ = frames_from_keypoints(points, (0, 9, 12))
    q = rotation_to_quaternion(R).movedim(0, 1)
    t_src = torch.from_numpy(scene.t)
    t_query = torch.as_tensor(np.asarray(t_query, dtype=np.float64))
    valid = torch.ones(2, len(scene.t), dtype=torch.bool)
    position, _, _ = resample_positions(t_src, points[:, :, 5].movedim(0, 1), valid, t_query, 1.0)
    quaternion, _, _ = resample_rotations(t_src, q, valid, t_query, 1.0)
    return Truth(t_query, position.movedim(0, 1), quaternion_to_rotation(quaternion).movedim(0, 1))


def test_end_to_end_files_and_accuracy(processed, scene):
    out = processed.out_dir
    # the four outputs and the output_guard manifest of what process wrote (nothing half-written left)
    assert sorted(p.name for p in out.iterdir()) == [".tensorpipe-outputs.json", "keypoints3d.npz", "metadata.json",
                                                     "trajectory_left.csv", "trajectory_right.csv"]
    result = outputs.read_process_output(out)
    assert result.frame == "camera"
    meta = result.metadata
    assert meta["lifting"] == "fit" and meta["settings"]["lifting"]["method"] == "fit"
    assert meta["bone_lengths"]["source"] == "fitted per hand"
    assert meta["counts"]["left"]["frames_detected"] == 45 and meta["counts"]["right"]["valid_fraction"] > 0.95
    # 3D keypoints: exact ITP within a few mm of the joint centres on this scene
    arrays = result.keypoints3d()
    assert arrays["keypoints"].shape == (45, 2, 21, 3) and arrays["source"].dtype == np.int8
    error = np.linalg.norm(arrays["keypoints"] - scene.points, axis=-1)
    assert np.nanmedian(error) < 0.006
    # trajectories: 100 Hz clock on the session's time base, position and orientation close to truth
    for h, hand in enumerate(("left", "right")):
        table = result.trajectories[hand]
        assert np.allclose(np.diff(table.t), 0.01, atol=1e-6)
        assert table.t[0] == pytest.approx(scene.t[0], abs=1e-6)
        truth = truth_trajectory(scene, table.t)
        position_error = np.linalg.norm(table.position - truth.position[:, h].numpy(), axis=-1)
        assert np.nanmedian(position_error) < 0.01
        R = quaternion_to_rotation(torch.from_numpy(table.quaternion))
        angle = rotation_angle_between(R, truth.rotation[:, h])
        assert float(np.nanmedian(angle.numpy())) < math.radians(6)
        q = table.quaternion[table.valid]
        assert (np.sum(q[1:] * q[:-1], axis=1) > 0).all()  # sign-continuous
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-6)


def test_rerun_into_previous_output_and_refuse_foreign_folder(session_dir, processed, tmp_path):
    with pytest.raises(outputs.OutputError, match="--force"):  # a previous output: replaced on request only
        run_process(session_dir, processed.out_dir, lifting="naive")
    run_process(session_dir, processed.out_dir, lifting="naive", force=True)
    assert outputs.read_metadata(processed.out_dir)["lifting"] == "naive"
    run_process(session_dir, processed.out_dir, force=True)  # put the default back for other tests
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.pdf").write_text("not ours")
    with pytest.raises(outputs.OutputError, match="--force"):
        run_process(session_dir, foreign)
    with pytest.raises(outputs.OutputError, match="session"):
        run_process(session_dir, session_dir, force=True)


def test_lifting_modes_thesis_figures(session_dir, scene):
    """naive / itp-sweep / itp on the same frames: every mode lifts, exact ITP is the most accurate."""
    errors = {}
    for lifting in ("naive", "itp-sweep", "itp"):
        result = run_process(session_dir, None, lifting=lifting)
        errors[lifting] = float(np.nanmean(np.linalg.norm(result.keypoints.points.numpy() - scene.points, axis=-1)))
    assert errors["itp"] < errors["itp-sweep"] and errors["itp"] < 0.01


def test_camera_to_target_transform(session_dir, processed, tmp_path):
    rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = [0.5, -0.2, 0.1]
    config = load_processing_config(overrides={"output": {"camera_to_target": matrix.tolist(), "frame_name": "robot_base"}})
    result = run_process(session_dir, tmp_path / "robot", config=config)
    assert outputs.read_metadata(tmp_path / "robot")["frame"]["name"] == "robot_base"
    camera = processed.trajectories
    moved = result.trajectories
    expected = camera.position.numpy() @ rotation.T + matrix[:3, 3]
    np.testing.assert_allclose(moved.position.numpy(), expected, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(moved.rotation.numpy(), rotation @ camera.rotation.numpy(), atol=1e-9, equal_nan=True)
    with pytest.raises(ConfigError, match="frame_name"):
        load_processing_config(overrides={"output": {"camera_to_target": matrix.tolist()}})


def test_tensor_api_lift_and_trajectories(scene):
    camera = PinholeCamera.thesis_kinect_v2()
    frames = 12
    depth = torch.from_numpy(np.stack([render_depth(scene.points[f], camera) for f in range(frames)]))
    uv = torch.from_numpy(scene.uv[:frames])
    keypoints = torch.cat([uv, torch.full(uv.shape[:-1] + (1,), 0.9, dtype=uv.dtype)], dim=-1)
    lifted = lift_keypoints(keypoints, depth, camera, bone_lengths=torch.from_numpy(scene.bone_lengths))
    assert lifted.points.shape == (frames, 2, 21, 3) and lifted.points.dtype == torch.float64
    error = torch.linalg.vector_norm(lifted.points - torch.from_numpy(scene.points[:frames]), dim=-1)
    assert float(error.nanmedian()) < 0.006
    stages = trajectories_from_keypoints(lifted.points, lifted.valid, scene.t[:frames])
    out = stages.output
    assert out.position.shape[1:] == (2, 3) and out.quaternion.shape[1:] == (2, 4) and out.valid.any()
    assert stages.raw_rotation.shape == (frames, 2, 3, 3)


def test_trajectories_exact_on_clean_keypoints(scene):
    """No noise, filter on: the zero-phase filtered trajectory stays on the slow true motion."""
    points = torch.from_numpy(scene.points)
    stages = trajectories_from_keypoints(points, torch.ones(points.shape[:-1], dtype=torch.bool), scene.t)
    out = stages.output
    truth = truth_trajectory(scene, out.t)
    error = torch.linalg.vector_norm(out.position - truth.position, dim=-1)
    inner = slice(50, -50)  # ends: the filter's edge handling
    assert float(error[inner].max()) < 0.003
    angle = rotation_angle_between(out.rotation, truth.rotation)
    assert float(angle[inner].max()) < math.radians(2)


def test_flipped_orientation_frame_is_dropped_before_filtering(scene):
    """One wrong keypoint 12 (turned half a turn about the 0-9 axis) flips that frame's
    orientation by 180 deg. Kept, the zero-phase filter spreads it into a swing of tens of degrees
    over its neighbours; dropped as an outlier, the frame is interpolated and the output stays on
    the true motion."""
    points = torch.from_numpy(scene.points).clone()
    f = 22
    wrist, mcp, tip = points[f, 0, 0], points[f, 0, 9], points[f, 0, 12]
    axis = (mcp - wrist) / torch.linalg.vector_norm(mcp - wrist)
    along = wrist + axis * torch.dot(tip - wrist, axis)
    points[f, 0, 12] = 2 * along - tip  # the tip mirrored through the 0-9 axis
    valid = torch.ones(points.shape[:-1], dtype=torch.bool)
    triple = {"orientation_method": "triple"}
    cfg = load_processing_config(overrides={"trajectory": triple})
    kept_cfg = load_processing_config(overrides={"trajectory": {**triple, "orientation_outlier_window_s": 0.0}})
    stages = trajectories_from_keypoints(points, valid, scene.t, cfg)
    kept = trajectories_from_keypoints(points, valid, scene.t, kept_cfg)
    assert stages.orientation_outliers.nonzero().tolist() == [[f, 0]]
    assert not stages.raw_valid[f, 0] and kept.raw_valid[f, 0]
    truth = truth_trajectory(scene, stages.output.t)
    inner = slice(50, -50)
    error = rotation_angle_between(stages.output.rotation[inner, 0], truth.rotation[inner, 0])
    error_kept = rotation_angle_between(kept.output.rotation[inner, 0], truth.rotation[inner, 0])
    assert float(error.max()) < math.radians(3)
    assert float(error_kept.max()) > math.radians(10)
    # the palm frame does not use the fingertip: nothing to drop, still on the true motion
    palm = trajectories_from_keypoints(points, valid, scene.t)
    assert not palm.orientation_outliers.any() and palm.orientation_method == ("palm", "palm")
    assert float(rotation_angle_between(palm.output.rotation[inner, 0], truth.rotation[inner, 0]).max()) < math.radians(3)


def test_thesis_fixed_rate_assumption(scene):
    """Real timestamps vs the thesis' assumed 15 Hz: with jittered frames, assuming a fixed rate
    misplaces samples in time; the resampler puts them where they were recorded."""
    points = torch.from_numpy(scene.points)
    valid = torch.ones(points.shape[:-1], dtype=torch.bool)
    cfg = load_processing_config(overrides={"filter": {"enabled": False}})
    real = trajectories_from_keypoints(points, valid, scene.t, cfg, 15.0).uniform
    assumed_t = scene.t[0] + np.arange(len(scene.t)) / 15.0  # what the thesis assumed
    assumed = trajectories_from_keypoints(points, valid, assumed_t, cfg, 15.0).uniform
    n = min(real.t.shape[0], assumed.t.shape[0])
    truth = truth_trajectory(scene, real.t[:n])
    err_real = torch.linalg.vector_norm(real.position[:n] - truth.position, dim=-1).nanmean()
    err_assumed = torch.linalg.vector_norm(assumed.position[:n] - truth.position, dim=-1).nanmean()
    assert float(err_real) < 0.5 * float(err_assumed)


# ---------------------------------------------------------------------------- bad input
def test_no_keypoint_store(tmp_path, scene):
    from handtraj.tensorpipe.session import SessionWriter

    camera = PinholeCamera.thesis_kinect_v2()
    with SessionWriter(tmp_path / "bare", camera, nominal_rate_hz=15.0, depth_unit="float32_m") as writer:
        writer.write_frame(np.zeros((424, 512, 3), np.uint8), np.ones((424, 512), np.float32), 0.0)
    with pytest.raises(KeypointStoreError, match="detect"):
        run_process(tmp_path / "bare", tmp_path / "out")


def test_hand_never_seen_warns_and_writes_invalid(tmp_path, scene):
    session = write_scene_session(tmp_path / "one_hand", make_scene(frames=20, seed=1))
    keypoint_set = _store(session)
    keypoint_set.keypoints[:, 0] = float("nan")
    keypoint_set.keypoints[:, 0, :, 2] = 0
    with pytest.warns(ProcessWarning, match="left hand is never detected"):
        result = run_process(session, tmp_path / "out", keypoints=keypoint_set)
    left = outputs.read_trajectory_csv(tmp_path / "out" / "trajectory_left.csv")
    assert not left.valid.any() and np.isnan(left.position).all()
    assert outputs.read_trajectory_csv(tmp_path / "out" / "trajectory_right.csv").valid.mean() > 0.9
    assert "nan" not in (tmp_path / "out" / "trajectory_left.csv").read_text().lower()
    assert any("left hand" in w for w in result.metadata["warnings"])


def test_all_depth_invalid(tmp_path):
    from handtraj.tensorpipe.session import SessionWriter

    scene = make_scene(frames=10, seed=2)
    camera = PinholeCamera.thesis_kinect_v2()
    path = tmp_path / "dark"
    with SessionWriter(path, camera, nominal_rate_hz=15.0) as writer:
        for f in range(10):
            writer.write_frame(np.zeros((424, 512, 3), np.uint8), np.zeros((424, 512), np.uint16), float(scene.t[f]))
    keypoints = np.concatenate([scene.uv, np.full(scene.uv.shape[:-1] + (1,), 0.9)], axis=-1)
    write_keypoints(path, keypoints, np.arange(10), "synthetic", {})
    with pytest.warns(ProcessWarning, match="no valid depth"):
        result = run_process(path, tmp_path / "out")
    assert not result.trajectories.valid.any()
    assert result.metadata["bone_lengths"]["source"] == "config"


def test_single_frame(tmp_path):
    session = write_scene_session(tmp_path / "single", make_scene(frames=1, seed=3))
    with pytest.warns(ProcessWarning, match="single frame"):
        result = run_process(session, tmp_path / "out")
    assert result.trajectories.t.shape == (1,) and bool(result.trajectories.valid.all())


def test_frames_out_of_order_are_sorted(tmp_path):
    scene = make_scene(frames=20, seed=4)
    order = np.arange(20)
    order[[5, 6]] = order[[6, 5]]
    shuffled = type(scene)(t=scene.t[order], points=scene.points[order], uv=scene.uv[order], bone_lengths=scene.bone_lengths)
    session = write_scene_session(tmp_path / "shuffled", shuffled)
    with pytest.warns(ProcessWarning, match="out of time order"):
        result = run_process(session, tmp_path / "out")
    assert (np.diff(result.timestamps) > 0).all()
    arrays = outputs.read_keypoints3d(tmp_path / "out" / "keypoints3d.npz")
    assert arrays["positions"][5] == 6 and (np.diff(arrays["t"]) > 0).all()


def test_bad_config_values(tmp_path, session_dir):
    bad = tmp_path / "bad.yaml"
    bad.write_text("filter:\n  cutof_hz: 2\n")
    with pytest.raises(ConfigError, match="unknown key"):
        run_process(session_dir, None, config=bad)
    bad.write_text("filter:\n  method: butterworth\n  cutoff_hz: 8\n")
    with pytest.raises(ConfigError, match="Nyquist"):
        run_process(session_dir, None, config=bad)
    bad.write_text("hand:\n  bone_lengths_m:\n    index: [-0.09, 0.04, 0.02, 0.02]\n")
    with pytest.raises(ConfigError, match="index"):
        run_process(session_dir, None, config=bad)
    with pytest.raises(ConfigError, match="lifting"):
        run_process(session_dir, None, lifting="magic")


def test_keypoints_of_another_session(tmp_path, session_dir):
    keypoint_set = _store(session_dir)
    keypoint_set.positions = keypoint_set.positions + 1000
    with pytest.raises(Exception, match="another session"):
        run_process(session_dir, None, keypoints=keypoint_set)


def _store(session) -> KeypointSet:
    from handtraj.tensorpipe.keypoints.store import load_keypoints

    return load_keypoints(session)


def test_short_gap_interpolated_long_gap_splits(session_dir, tmp_path):
    keypoint_set = _store(session_dir)
    for frames in (slice(10, 12), slice(20, 31)):  # ~0.13 s and ~0.7 s without the right hand
        keypoint_set.keypoints[frames, 1] = float("nan")
        keypoint_set.keypoints[frames, 1, :, 2] = 0
    result = run_process(session_dir, tmp_path / "gaps", keypoints=keypoint_set)
    right = result.metadata["counts"]["right"]
    assert right["segments"] == 2 and right["samples_interpolated"] > 0 and right["samples_invalid"] > 50
    left = result.metadata["counts"]["left"]
    assert left["segments"] == 1 and left["samples_interpolated"] == 0
    table = outputs.read_trajectory_csv(tmp_path / "gaps" / "trajectory_right.csv")
    hole = (table.t > result.timestamps[20] + 0.01) & (table.t < result.timestamps[30] - 0.01)
    assert hole.any() and not table.valid[hole].any()


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA present")
def test_cuda_asked_without_cuda(session_dir):
    from handtraj.tensorpipe.process.pipeline import ProcessError

    with pytest.raises(ProcessError, match="--device cpu"):
        run_process(session_dir, None, device="cuda")


def test_openpose_json_folder_as_keypoints(tmp_path, scene):
    """--keypoints can be OpenPose's own --write_json output; a session naming one uses it by default."""
    from handtraj.tensorpipe.keypoints.openpose_json import write_openpose_json
    from handtraj.tensorpipe.session import SessionWriter

    small = make_scene(frames=15, seed=6)
    camera = PinholeCamera.thesis_kinect_v2()
    path = tmp_path / "with_openpose"
    with SessionWriter(path, camera, nominal_rate_hz=15.0, depth_unit="float32_m", extra={"openpose_json": "openpose_json"}) as writer:
        for f in range(15):
            writer.write_frame(np.zeros((424, 512, 3), np.uint8), render_depth(small.points[f], camera), float(small.t[f]))
    confidence = np.full(small.uv.shape[:-1] + (1,), 0.8)
    hands = np.concatenate([small.uv, confidence], axis=-1)
    for f in range(15):
        write_openpose_json(path / "openpose_json", f, hands[f, 0], hands[f, 1], prefix="take")
    explicit = run_process(path, tmp_path / "explicit", keypoints=path / "openpose_json")
    assert explicit.metadata["keypoints"]["backend"] == "openpose-json"
    write_keypoints(path, hands, np.arange(15), "exact", {})
    from_store = run_process(path, None, keypoints=path / "keypoints" / "exact.npz")
    # OpenPose writes 6 significant digits: the same lifting within a few millimetres (the fit
    # stops after its iteration budget, so inputs a micro-pixel apart end a little apart)
    difference = np.linalg.norm(explicit.keypoints.points.numpy() - from_store.keypoints.points.numpy(), axis=-1)
    assert np.nanmax(difference) < 0.006 and explicit.keypoints.valid.equal(from_store.keypoints.valid)
    (path / "keypoints" / "exact.npz").unlink()
    (path / "keypoints" / "exact.json").unlink()
    with pytest.warns(ProcessWarning, match="no keypoint store"):
        default = run_process(path, tmp_path / "default")
    assert default.metadata["keypoints"]["backend"] == "openpose-json"


def test_occluding_plate_exact_beats_naive(tmp_path, scene):
    """The leather-like plate covers the finger tips (measured 15 cm in front): exact ITP keeps
    the occluded joints far closer than the depth under them, and the hand scale stays right:
    joints measured on the plate are further from the wrist's depth than any hand reaches, so
    their bones (which look shorter by z_plate / z_hand = 0.85) do not vote."""
    session = write_scene_session(tmp_path / "plate", scene, occluder_row=200)
    errors, occluded = {}, None
    for lifting in ("naive", "itp"):
        result = run_process(session, None, lifting=lifting)
        points = result.keypoints.points.numpy()
        if occluded is None:  # the naive depth sits on the plate where the joint is hidden
            occluded = points[..., 2] < scene.points[..., 2] - 0.05
        errors[lifting] = np.linalg.norm(points - scene.points, axis=-1)[occluded].mean()
        if lifting == "itp":
            assert result.keypoints.valid.all()
            assert abs(result.metadata["bone_lengths"]["scale"] - 1.0) < 0.02
    assert occluded.sum() > 100
    assert errors["itp"] < 0.5 * errors["naive"]


def test_dropped_joints_are_filled_in_2d_and_their_chain_survives(session_dir, tmp_path, scene):
    """The detector drops the index PIP (7) for two frames and the middle MCP (9) for six: the
    short gap is interpolated in 2D before depth sampling (marked ``gap_filled``); the long one is
    left missing, and the middle finger beyond it is bridged from the wrist."""
    keypoint_set = _store(session_dir)
    keypoint_set.keypoints[10:12, 0, 7, 2] = 0.0
    keypoint_set.keypoints[20:26, 0, 9, 2] = 0.0
    result = run_process(session_dir, tmp_path / "drops", keypoints=keypoint_set)
    arrays = outputs.read_keypoints3d(tmp_path / "drops" / outputs.KEYPOINTS_NAME)
    filled = arrays["gap_filled"]
    assert filled[10:12, 0, 7].all() and filled.sum() == 2
    assert result.metadata["counts"]["keypoints_gap_filled"] == 2
    # the clean scene turns smoothly: no frame is dropped as an orientation outlier
    assert arrays["orientation_outlier"].shape == filled.shape[:2] and not arrays["orientation_outlier"].any()
    assert result.metadata["counts"]["left"]["frames_orientation_outliers"] == 0
    lifted = result.keypoints
    error = np.linalg.norm(lifted.points.numpy() - scene.points, axis=-1)
    # the filled pixel is a chord of the motion, its depth sampled there: centimetre-level
    assert lifted.valid[10:12, 0, 5:9].all() and error[10:12, 0, 7].max() < 0.02
    assert not lifted.valid[20:26, 0, 9].any()
    assert lifted.valid[20:26, 0, 10:13].all() and error[20:26, 0, 10:13].max() < 0.02


def test_hand_scale_is_estimated_from_the_long_bones(tmp_path):
    """A hand 8 % larger than the configured model, seen without occlusion: the scale factor
    comes out within 3 %, voted on by the long bones only, and is reported in the metadata."""
    big = make_scene(frames=30, seed=1)
    centre = big.points[:, :, :1]
    big.points[:] = centre + 1.08 * (big.points - centre)
    big.uv[:] = project(torch.from_numpy(big.points), PinholeCamera.thesis_kinect_v2()).numpy()
    session = write_scene_session(tmp_path / "big", big)
    result = run_process(session, None, lifting="itp")
    bones = result.metadata["bone_lengths"]
    assert abs(bones["scale"] / 1.08 - 1) < 0.03
    voted = [name for name, used in bones["estimated"].items() if used]
    assert 3 <= len(voted) <= 10 and all(bones["samples"][name] >= 10 for name in voted)
    assert bones["source"] == "estimated scale x config" and bones["model"] == "scaled_prior"
    # the fit's own per-hand lengths: every bone, the same overall size
    fitted = run_process(session, None).metadata["bone_lengths"]
    assert fitted["model"] == "per_hand_fit" and abs(fitted["scale"] / 1.08 - 1) < 0.05


def test_swapped_hands_in_the_keypoints_are_exchanged_back_before_lifting(tmp_path, scene):
    """OpenPose (and any detector) swaps left and right in single frames; process keeps identities by continuity."""
    path = tmp_path / "swaps"
    write_scene_session(path, scene)
    hands = np.concatenate([scene.uv, np.full(scene.uv.shape[:-1] + (1,), 0.9)], axis=-1)
    swapped = hands.copy()
    frames = [7, 23, 41]
    swapped[frames] = swapped[frames][:, ::-1]
    write_keypoints(path, swapped, np.arange(len(scene.t)), "swapped", {})
    result = run_process(path, None, keypoints=path / "keypoints" / "swapped.npz")
    assert result.metadata["keypoints"]["tracking"]["tracking_swaps"] == len(frames)
    error = np.linalg.norm(result.keypoints.points.numpy() - scene.points, axis=-1)
    assert np.nanmax(error[frames]) < 0.03  # each hand where it is, not where the other one is (~0.2 m away)
    off = run_process(path, None, keypoints=path / "keypoints" / "swapped.npz",
                      config=load_processing_config(overrides={"tracking": {"enabled": False}}))
    assert off.metadata["keypoints"]["tracking"]["tracking_swaps"] == 0
    assert np.nanmax(np.linalg.norm(off.keypoints.points.numpy() - scene.points, axis=-1)[frames]) > 0.1


def test_swapped_hands_in_openpose_json_are_exchanged_in_the_work_spool(tmp_path, scene):
    """As the CLI runs it (OUT given, no arrays kept): the OpenPose keypoints live in OUT's work
    spool, corrected there a block at a time; the user's JSON files are not touched."""
    import json

    from handtraj.tensorpipe.keypoints.openpose_json import write_openpose_json

    path = tmp_path / "swaps_json"
    write_scene_session(path, scene)
    hands = np.concatenate([scene.uv, np.full(scene.uv.shape[:-1] + (1,), 0.9)], axis=-1)
    frames = [7, 23, 41]
    hands[frames] = hands[frames][:, ::-1]
    folder = path / "openpose_json"
    for f in range(len(scene.t)):
        write_openpose_json(folder, f, hands[f, 0], hands[f, 1], prefix="take")
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    result = run_process(path, tmp_path / "out", keypoints=folder, keep_arrays=False)
    assert result.metadata["keypoints"]["tracking"]["tracking_swaps"] == len(frames)
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert not any(p.name.startswith(".tensorpipe-staging") for p in (tmp_path / "out").iterdir())
    assert json.loads((tmp_path / "out" / "metadata.json").read_text())["keypoints"]["tracking"]["tracking_swaps"] == 3
    from handtraj.tensorpipe.process.pipeline import summary_lines

    assert any("3 frame(s) with the hands exchanged back" in line for line in summary_lines(result))
