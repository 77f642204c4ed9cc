"""`tensorpipe detect` end to end on small sessions: OpenPose JSON (registered and colour pixels),
bad frames, clear messages for missing detectors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from handtraj.kernels.camera import pixel_rays, project
from handtraj.tensorpipe.cli import cli
from handtraj.tensorpipe.keypoints.color_mapping import ColorCalibration
from handtraj.tensorpipe.keypoints.detect import run_detector
from handtraj.tensorpipe.keypoints.openpose_json import write_openpose_json
from .drawn_hand import hand_keypoints
from handtraj.tensorpipe.keypoints.store import load_keypoints
from handtraj.tensorpipe.session import Session


def hand(x: float, y: float, flip: bool = False) -> np.ndarray:
    points = np.column_stack([hand_keypoints((x, y), 60, flip=flip), np.full(21, 0.7)])
    return points


def test_openpose_json_into_the_store_with_a_swap_corrected(tmp_path, make_session):
    session = make_session(tmp_path / "s", frames=6)
    folder = tmp_path / "json"
    for i in range(6):
        left, right = hand(150 + 3 * i, 200, flip=True), hand(350 - 3 * i, 210)
        if i == 3:
            left, right = right, left  # the detector swapped the hands in one frame
        if i == 5:
            continue  # no file for the last frame
        write_openpose_json(folder, i, left, right, prefix="kinect")
    result = CliRunner().invoke(cli, ["detect", str(session), "--json", str(folder)])
    assert result.exit_code == 0, result.output
    assert "corrected 1 frames (1 swaps" in result.output
    assert "frames without file: 1" in result.output
    store = load_keypoints(session)
    assert store.backend == "openpose-json"
    assert store.keypoints.shape == (6, 2, 21, 3)
    k = store.keypoints.numpy()
    assert (k[:5, 0, 0, 0] < 200).all() and (k[:5, 1, 0, 0] > 300).all()  # left stays left after the fix
    meta = json.loads((session / "keypoints" / "openpose-json.json").read_text())
    assert meta["counts"]["tracking_swaps"] == 1 and meta["counts"]["frames_without_file"] == 1
    assert "exchanged" in meta["reasons"]["3"][0]


def test_colour_coordinates_are_mapped_with_the_calibration(tmp_path, make_session, shared_data):
    calib_dir = shared_data / "kinect2-calibrations" / "196605135147"
    session = make_session(tmp_path / "s", frames=2, depth_mm=1000)
    camera = Session.open(session).camera
    calibration = ColorCalibration.from_iai_kinect2(calib_dir)
    truth = hand(256, 212)
    points = pixel_rays(torch.from_numpy(np.rint(truth[:, :2])), camera).numpy() * 1.0
    color_uv = project(torch.from_numpy(points @ calibration.rotation.T + calibration.translation),
                       calibration.color_camera).numpy()
    folder = tmp_path / "json"
    for i in range(2):
        write_openpose_json(folder, i, np.column_stack([color_uv, truth[:, 2]]), None)
    result = CliRunner().invoke(cli, ["detect", str(session), "--json", str(folder), "--coordinates", "color",
                                      "--calibration", str(calib_dir)])
    assert result.exit_code == 0, result.output
    k = load_keypoints(session).keypoints.numpy()
    np.testing.assert_allclose(k[:, 0, :, :2], np.broadcast_to(np.rint(truth[:, :2]), (2, 21, 2)), atol=0.05)


def test_user_errors_are_messages_not_tracebacks(tmp_path, make_session):
    session = make_session(tmp_path / "s", frames=2)
    runner = CliRunner()
    result = runner.invoke(cli, ["detect", str(session), "--backend", "openpose-json"])
    assert result.exit_code == 1 and "needs --json" in result.output
    result = runner.invoke(cli, ["detect", str(session), "--backend", "openpose"])
    assert result.exit_code == 1
    assert "pyopenpose" in result.output and "openpose-json" in result.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("mediapipe:\n  crop_size: 3\n")
    result = runner.invoke(cli, ["detect", str(session), "--config", str(bad)])
    assert result.exit_code == 1 and "crop_size" in result.output
    assert "Traceback" not in result.output


class FailsOnFrame:
    """A detector that raises on one frame (as a native detector may), finding nothing elsewhere."""

    name = "flaky"

    def __init__(self, bad: int):
        self.bad, self.calls, self.resets = bad, 0, 0

    def detect(self, image):
        self.calls += 1
        if self.calls - 1 == self.bad:
            raise RuntimeError("out of memory")
        out = np.full((2, 21, 3), np.nan, np.float32)
        out[..., 2] = 0
        out[0] = hand(100, 100)
        out[1] = hand(600, 100)  # outside the 512 px frame
        return out

    def reset(self):
        self.resets += 1


def test_runner_survives_a_detector_failure_and_a_corrupt_frame(tmp_path, make_session):
    session_dir = make_session(tmp_path / "s", frames=4)
    session = Session.open(session_dir)
    session.file(2).write_bytes(b"\xff\xd8 truncated jpeg")
    detector = FailsOnFrame(bad=1)
    keypoints, reasons, counts = run_detector(session, detector, np.arange(4))
    assert counts == {"detector_error": 1, "unreadable_frame": 1, "outside_image": 2}
    assert "out of memory" in reasons[1][0] and "unreadable" in reasons[2][0]
    assert np.isfinite(keypoints[[0, 3], 0, :, 0]).all()
    assert not np.isfinite(keypoints[:, 1, :, 0]).any()
    assert detector.resets == 2  # tracking state dropped after each bad frame


class SeesFrames:
    """Records each frame it is given; finds no hand."""

    name = "recorder"

    def __init__(self):
        self.seen = []

    def detect(self, image):
        self.seen.append(image.copy())
        out = np.full((2, 21, 3), np.nan, np.float32)
        out[..., 2] = 0
        return out

    def reset(self):
        pass


def test_runner_reads_ahead_in_order(tmp_path, make_session):
    # the next frame is read on another thread: the detector must still get the frames of the
    # positions asked for, in that order, each once
    session_dir = make_session(tmp_path / "s", frames=5, hands=lambda i: [{"centre": (120 + 60 * i, 200), "size": 80}])
    session = Session.open(session_dir)
    positions = np.array([3, 0, 4, 1])
    detector = SeesFrames()
    run_detector(session, detector, positions)
    assert len(detector.seen) == len(positions)
    for image, position in zip(detector.seen, positions):
        assert np.array_equal(image, session.rgb(int(position)))


def test_mediapipe_backend_end_to_end(tmp_path, make_session):
    pytest.importorskip("mediapipe")
    # the left hand (drawn mirrored) leaves in the last frame
    session = make_session(tmp_path / "s", frames=4,
                           hands=lambda i: [{"centre": (170 + 10 * i, 230), "size": 150}]
                           + ([{"centre": (370 - 10 * i, 230), "size": 150, "flip": True}] if i < 3 else []))
    result = CliRunner().invoke(cli, ["detect", str(session), "--backend", "mediapipe"])
    assert result.exit_code == 0, result.output
    assert "missing (not detected): 1" in result.output
    store = load_keypoints(session)
    assert store.backend == "mediapipe" and store.settings["image"] == "registered"
    assert store.hand_present[:3].all() and store.hand_present[3].tolist() == [False, True]
    meta = json.loads((session / "keypoints" / "mediapipe.json").read_text())
    assert list(meta["reasons"]) == ["3"] and meta["reasons"]["3"][0].startswith("left: not detected, lost by the tracker")
    assert meta["settings"]["search_counts"]["palm_searches"] == 1 + 3  # first frame; the lost hand


def test_mediapipe_on_the_stored_colour_frame_maps_onto_the_registered_frame(tmp_path, shared_data):
    pytest.importorskip("mediapipe")
    from handtraj.kernels.camera import PinholeCamera
    from handtraj.tensorpipe.keypoints.color_mapping import color_to_registered
    from .drawn_hand import render_hand
    from handtraj.tensorpipe.session import SessionWriter

    calib_dir = shared_data / "kinect2-calibrations" / "196605135147"
    calibration = ColorCalibration.from_iai_kinect2(calib_dir)
    camera = PinholeCamera.thesis_kinect_v2()
    color, (truth,) = render_hand(1080, 1920, hands=[{"centre": (900, 560), "size": 260}], seed=2)
    bigdepth = np.full((1080, 1920), 1.0, np.float32)
    session = tmp_path / "s"
    with SessionWriter(session, camera, nominal_rate_hz=15.0, streams=("color", "bigdepth")) as writer:
        writer.write_frame(np.full((424, 512, 3), 90, np.uint8), np.full((424, 512), 1000, np.uint16), 0.0,
                           streams={"color": color, "bigdepth": bigdepth})
    result = CliRunner().invoke(cli, ["detect", str(session), "--calibration", str(calib_dir)])
    assert result.exit_code == 0, result.output
    store = load_keypoints(session)
    assert store.settings["image"] == "color"
    right = store.keypoints.numpy()[0, 1]
    expected, _ = color_to_registered(truth, calibration, camera, bigdepth=bigdepth)
    size = np.linalg.norm(expected.max(0) - expected.min(0))
    assert np.median(np.linalg.norm(right[:, :2] - expected, axis=1)) < 0.08 * size
