"""Real Leap Motion recordings as simulator scenes (shared data: ../shared/data/leap-recordings)."""

from __future__ import annotations

import numpy as np
import pytest

from handtraj.kernels.hand_model import RIGHT
from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.simulate import load_simulation_config, simulate_session

pytest.importorskip("lzstring")

from handtraj.tensorpipe.simulate.leap import LeapError, LeapPerformance, bone_lengths, load_leap  # noqa: E402


@pytest.fixture(scope="module")
def recording_path():
    from tests.conftest import SHARED_DATA  # where the shared_data fixture looks

    path = SHARED_DATA / "leap-recordings" / "HandSplay-110fps.json.lz"
    if not path.exists():
        pytest.skip(f"Leap recording not found at {path}")
    return path


@pytest.fixture(scope="module")
def decoded(recording_path, tmp_path_factory):
    """The real recording decoded once (LZString in Python is slow), also as a plain JSON file."""
    import json

    from handtraj.tensorpipe.simulate.leap import read_leap_json

    data = read_leap_json(recording_path)
    path = tmp_path_factory.mktemp("leap") / "HandSplay-110fps.json"
    path.write_text(json.dumps(data))
    return data, path


@pytest.fixture(scope="module")
def recording(decoded):
    return load_leap(decoded[1], load_processing_config().hand)


@pytest.fixture(scope="module")
def short_recording(decoded, tmp_path_factory):
    """The first 0.8 s of the real recording as plain JSON."""
    import json

    data = dict(decoded[0])
    frames = [f for f in data["frames"] if isinstance(f, dict)]
    start = frames[0]["timestamp"]
    data["frames"] = [f for f in frames if f["timestamp"] - start <= 0.8e6]
    path = tmp_path_factory.mktemp("leap") / "HandSplay-short.json"
    path.write_text(json.dumps(data))
    return path


def test_loader_gives_openpose_keypoints_in_metres(recording):
    rec = recording
    assert set(rec.hands) == {RIGHT}
    hand = rec.hands[RIGHT]
    N = len(hand.times)
    assert hand.keypoints.shape == (N, 21, 3) and N > 250 and np.isfinite(hand.keypoints).all()
    assert 100 < rec.frame_rate_hz < 120 and np.all(np.diff(hand.times) > 0)
    assert 2.0 < rec.duration_s < 3.0
    bones = np.median(bone_lengths(hand.keypoints), axis=0)[1:].reshape(5, 4)
    # metres: metacarpals and proximal phalanges 2-10 cm; the little finger's middle and every
    # distal phalanx are the short bones of a real hand (Leap: 16-20 mm)
    assert np.all((bones[:, :2] > 0.02) & (bones[:, :2] < 0.10)), bones
    assert np.all((bones[:, 2:] > 0.012) & (bones[:, 2:] < 0.04)), bones
    # the derived wrist: one middle metacarpal behind the middle MCP, rigid with the palm
    np.testing.assert_allclose(np.linalg.norm(hand.keypoints[:, 9] - hand.keypoints[:, 0], axis=-1), hand.metacarpal_m)
    assert 0.06 < hand.metacarpal_m < 0.10
    # the sensor's palm frame agrees with the plane of the keypoints' palm (independent sources)
    R = hand.palm_rotation
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    plane = np.cross(hand.keypoints[:, 5] - hand.keypoints[:, 0], hand.keypoints[:, 17] - hand.keypoints[:, 0])
    plane /= np.linalg.norm(plane, axis=-1, keepdims=True)
    assert np.median(np.abs((plane * R[:, :, 2]).sum(-1))) > 0.85
    # the palm normal points out of the palm: the flexed fingertips lie on its side of the palm
    tips = hand.keypoints[:, [8, 12, 16, 20]].mean(1) - hand.keypoints[:, 9]
    assert np.median((tips * R[:, :, 2]).sum(-1)) > -0.01


def test_loader_errors_name_the_file(tmp_path):
    hand_model = load_processing_config().hand
    bad = tmp_path / "bad.json.lz"
    bad.write_text("not lz data at all")
    with pytest.raises(LeapError, match="bad.json.lz"):
        load_leap(bad, hand_model)
    empty = tmp_path / "empty.json"
    empty.write_text('{"metadata": {}, "frames": [{"timestamp": 1, "hands": [], "pointables": []}]}')
    with pytest.raises(LeapError, match="empty.json.*no usable hand"):
        load_leap(empty, hand_model)


def test_placement_in_front_of_the_kinect(recording):
    config = load_simulation_config(overrides={"leap": {"distance_m": 0.9}})
    rec = recording
    perf = LeapPerformance(rec, config)
    state = perf.state(np.linspace(0, rec.duration_s, 30))
    assert state.present.tolist() == [False, True] and np.isnan(state.keypoints[:, 0]).all()
    palm = state.keypoints[:, 1, [0, 5, 9, 13, 17]].mean((0, 1))
    assert abs(np.linalg.norm(palm) - 0.9) < 0.08
    # rigid placement: bone lengths unchanged, the palm frame a rotation
    np.testing.assert_allclose(bone_lengths(state.keypoints[:, 1]), bone_lengths(
        np.stack([np.array(rec.hands[RIGHT].keypoints[np.searchsorted(rec.hands[RIGHT].times, t)]) for t in [0.0]])).repeat(30, 0),
        atol=0.01)
    np.testing.assert_allclose(np.linalg.det(state.palm_rotation[:, 1]), 1.0, atol=1e-9)


def test_shuffled_scene_shows_single_poses_of_the_recording(recording):
    """leap.shuffle: each frame time a pose from a pseudo-random time of the recording: the same
    time the same pose, neighbouring frames far apart in the recording, every pose one it holds."""
    times = np.arange(60) / 30.0
    plain = LeapPerformance(recording, load_simulation_config()).state(times).keypoints[:, 1]
    shuffled_perf = LeapPerformance(recording, load_simulation_config(overrides={"leap": {"shuffle": True}}))
    shuffled = shuffled_perf.state(times).keypoints[:, 1]
    np.testing.assert_array_equal(shuffled_perf.state(times[[7, 3]]).keypoints[:, 1], shuffled[[7, 3]])
    step = lambda k: np.linalg.norm(np.diff(k[:, 8], axis=0), axis=-1)  # noqa: E731  index tip, per frame
    assert np.median(step(shuffled)) > 5 * np.median(step(plain))
    shown = shuffled_perf._recording_times(times, recording.hands[RIGHT].times)
    span = recording.hands[RIGHT].times
    assert shown.min() >= span[0] and shown.max() <= span[-1] and np.ptp(shown) > 0.5 * (span[-1] - span[0])


def test_leap_session_opens_and_processes(tmp_path, short_recording):
    """``tensorpipe simulate --leap`` writes a normal session that ``process`` runs on unchanged."""
    import json

    from click.testing import CliRunner

    from handtraj.tensorpipe.cli import cli
    from handtraj.tensorpipe.process import run_process
    from handtraj.tensorpipe.session import Session

    out = CliRunner().invoke(cli, ["simulate", "--leap", str(short_recording), "--duration", "0.7", "--noise", "independent",
                                   "--seed", "2", "--out", str(tmp_path / "leap")])
    assert out.exit_code == 0, out.output
    assert "Leap recording HandSplay-short.json" in out.output
    session = Session.open(tmp_path / "leap")
    sim = json.loads((tmp_path / "leap" / "session.json").read_text())["extra"]["simulation"]
    assert sim["leap"]["duration_s"] == 0.7 and sim["detector"]["finger_sigma_px"] == 0.0
    truth = dict(np.load(tmp_path / "leap" / "ground_truth" / "truth.npz"))
    frames = len(truth["timestamps"])
    assert len(session) == frames >= 5 and truth["timestamps"][-1] <= 0.7
    assert truth["present"].tolist() == [False, True]
    assert truth["palm_rotation"].shape == (frames, 2, 3, 3)
    bones = truth["bone_lengths"][1, 1:]
    assert np.all((bones > 0.012) & (bones < 0.10))
    assert np.isfinite(truth["keypoints3d"][:, 1]).all()
    assert 0.9 < np.median(truth["keypoints3d"][:, 1, :, 2]) < 1.5
    assert session.manifest["extra"]["scene"] == "leap recording HandSplay-short.json"
    out = run_process(tmp_path / "leap", None, keypoints=tmp_path / "leap" / "openpose_json", lifting="naive")
    points = out.keypoints.points.numpy()[:, 1]
    valid = out.keypoints.valid.numpy()[:, 1]
    assert valid.mean() > 0.5
    error = np.linalg.norm(points[valid] - truth["keypoints3d"][np.asarray(out.positions)][:, 1][valid], axis=-1)
    assert np.median(error) < 0.03  # the depth under a joint lies near it: the scene is where the truth says


def test_broken_frames_are_left_out_and_named(decoded, tmp_path, caplog):
    import json
    import logging

    data = dict(decoded[0])
    frames = [dict(f) for f in data["frames"] if isinstance(f, dict)][:40]
    frames[5] = dict(frames[5], hands=[dict(frames[5]["hands"][0], palmNormal=[float("nan")] * 3)])
    frames[7] = dict(frames[7], pointables=frames[7]["pointables"][:3])
    data["frames"] = frames
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(data))
    with caplog.at_level(logging.WARNING):
        rec = load_leap(path, load_processing_config().hand)
    assert len(rec.hands[RIGHT].times) == 38
    assert "broken.json" in caplog.text and "frame 5" in caplog.text and "frame 7" in caplog.text
