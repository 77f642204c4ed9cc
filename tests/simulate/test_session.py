"""Simulated sessions: the recording format, OpenPose JSON, Vicon CSV, truth, determinism, CLI."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from click.testing import CliRunner

from handtraj.tensorpipe.calibration import read_opencv_calibration
from handtraj.tensorpipe.cli import cli
from handtraj.tensorpipe.evaluate.vicon import read_nexus_csv
from handtraj.tensorpipe.keypoints.store import load_keypoints
from handtraj.tensorpipe.session import Session
from handtraj.tensorpipe.simulate import simulate_session
from handtraj.tensorpipe.simulate.kinematics import thesis_frame


def test_session_opens_with_irregular_timestamps(short_session, short_config):
    result, truth = short_session
    session = Session.open(result.session)
    assert len(session) == result.frames == len(truth["timestamps"])
    np.testing.assert_allclose(session.timestamps, truth["timestamps"], atol=1e-6)
    steps = np.diff(session.timestamps)
    nominal = 1.0 / short_config.timing.device_rate_hz
    assert steps.min() > 0.5 * nominal and steps.max() > 1.5 * nominal  # frames were dropped
    assert result.offered > result.frames
    assert session.manifest["extra"]["simulated"] is True
    depth = session.depth(0)
    assert depth.shape == (424, 512) and depth.dtype == np.float32
    assert 0.0 < (depth == 0).mean() < 0.2
    assert session.rgb(0).shape == (424, 512, 3)


def test_thesis_depth_sees_skin_not_the_joint_centre(short_session):
    """Known weakness: the depth under a visible knuckle (keypoint 5) is its skin, about a
    metacarpal radius in front of the joint centre; the thesis used it as the joint's depth."""
    result, truth = short_session
    session = Session.open(result.session)
    errors = []
    for f in range(len(session)):
        depth = session.depth(f)
        for hand in (0, 1):
            if truth["occluder_kind"][f, hand, 5] != 0:
                continue
            u, v = np.rint(truth["uv"][f, hand, 5]).astype(int)
            measured = depth[v, u]
            if measured > 0:
                errors.append(truth["keypoints3d"][f, hand, 5, 2] - measured)
    errors = np.asarray(errors)
    assert len(errors) > 5
    # the sensor sees the skin ~1-2 cm in front of the knuckle's centre, plus noise
    assert 0.004 < np.median(errors) < 0.03


def test_openpose_json_round_trip(short_session):
    result, truth = short_session
    files = sorted(result.openpose_dir.glob("*_keypoints.json"))
    assert len(files) == result.frames
    assert files[0].name == f"{result.session.name}_000000000000_keypoints.json"
    data = json.loads(files[0].read_text())
    assert set(data) == {"version", "people"}
    keypoint_set = load_keypoints(result.openpose_dir, session=Session.open(result.session))
    read = keypoint_set.keypoints.numpy()
    written = truth["detections"]
    found = written[..., 2] > 0
    assert found.mean() > 0.7
    np.testing.assert_allclose(read[..., :2][found], written[..., :2][found], rtol=1e-5, atol=1e-3)


def test_vicon_csv_world_frame_and_clock(short_session, short_config):
    result, truth = short_session
    capture = read_nexus_csv(result.vicon_csv)
    assert capture.rate_hz == 60.0
    names = {m.split(":")[-1] for m in capture.markers}
    assert {"LFIN", "RFIN", "LWRA", "LWRB", "RWRA", "RWRB"} <= names
    assert {f"LEA{i}" for i in range(1, 11)} <= names
    # vicon clock = camera clock + offset; the world frame is a rigid transform of the camera's
    offset = float(truth["clock_offset_s"])
    transform = truth["world_from_camera"]
    np.testing.assert_allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-12)
    f = len(truth["timestamps"]) // 2
    k = int(np.argmin(np.abs(capture.times - (truth["timestamps"][f] + offset))))
    knuckle_world = transform[:3, :3] @ truth["keypoints3d"][f, 1, 5] + transform[:3, 3]
    rfin = capture.marker_m("RFIN")[k]
    if np.all(np.isfinite(rfin)):
        # the marker sits on the back of the hand: a metacarpal radius + a marker radius away
        gap = np.linalg.norm(rfin - knuckle_world)
        assert 0.012 < gap < 0.035
    assert capture.times[-1] > truth["timestamps"][-1] + offset
    rotation = capture.segments[[s for s in capture.segments if s.endswith("RHand")][0]].matrices()[k]
    expected = transform[:3, :3] @ truth["rotation"][f, 1]
    if np.all(np.isfinite(rotation)):
        assert np.abs(rotation - expected).max() < 0.05  # 60 Hz sample vs the camera instant


def test_truth_convention_thesis_frame(short_session):
    _, truth = short_session
    kp = truth["keypoints3d"]
    R = truth["rotation"]
    np.testing.assert_allclose(R, thesis_frame(kp), atol=1e-12)
    z = kp[..., 9, :] - kp[..., 0, :]
    np.testing.assert_allclose(R[..., :, 2], z / np.linalg.norm(z, axis=-1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(truth["position"], kp[..., 5, :])
    assert truth["occluded"].any() and (~truth["occluded"]).any()


def test_deterministic_from_seed(tmp_path, short_config):
    from dataclasses import replace

    config = replace(short_config, duration_s=0.4)
    a = simulate_session(tmp_path / "a", config)
    b = simulate_session(tmp_path / "b", config)
    c = simulate_session(tmp_path / "c", replace(config, seed=config.seed + 1))
    sa, sb, sc = (Session.open(r.session) for r in (a, b, c))
    np.testing.assert_array_equal(sa.depth(1), sb.depth(1))
    assert not np.array_equal(sa.depth(1), sc.depth(1))
    ja = sorted(p.read_text() for p in a.openpose_dir.glob("*.json"))
    jb = sorted(p.read_text() for p in b.openpose_dir.glob("*.json"))
    assert [x.replace("/a", "") for x in ja] == [x.replace("/b", "") for x in jb]
    ta, tb = np.load(a.truth), np.load(b.truth)
    np.testing.assert_array_equal(ta["keypoints3d"], tb["keypoints3d"])
    assert (a.vicon_csv.read_bytes()) == (b.vicon_csv.read_bytes())


def test_never_overwrites_a_session(short_session, short_config):
    result, _ = short_session
    runner = CliRunner()
    out = runner.invoke(cli, ["simulate", "--out", str(result.session), "--duration", "0.3"])
    assert out.exit_code != 0
    assert "Traceback" not in out.output


def test_cli_flags_and_errors(tmp_path):
    runner = CliRunner()
    out = runner.invoke(cli, ["simulate", "--motion", "traction", "--hands", "1", "--duration", "0.3",
                              "--distance", "1.8", "--pixel-noise", "3", "--seed", "7", "--out", str(tmp_path / "s")])
    assert out.exit_code == 0, out.output
    assert "traction (1 moving hand)" in out.output
    manifest = json.loads((tmp_path / "s" / "session.json").read_text())
    sim = manifest["extra"]["simulation"]
    assert sim["scene"]["distance_m"] == 1.8 and sim["detector"]["pixel_sigma_px"] == 3 and sim["seed"] == 7
    truth = np.load(tmp_path / "s" / "ground_truth" / "truth.npz")
    assert truth["moving"].tolist() == [False, True]
    bad = runner.invoke(cli, ["simulate", "--distance", "9", "--out", str(tmp_path / "t")])
    assert bad.exit_code != 0 and "distance_m" in bad.output and "Traceback" not in bad.output


def test_real_calibration_with_distortion(tmp_path, shared_data):
    """A real iai_kinect2 calib_ir.yaml (with distortion): the truth projects through it."""

    calibration = sorted(shared_data.glob("kinect2-calibrations/*/calib_ir.yaml"))[0]
    runner = CliRunner()
    out = runner.invoke(cli, ["simulate", "--duration", "0.3", "--calibration", str(calibration), "--out", str(tmp_path / "s")])
    assert out.exit_code == 0, out.output
    session = Session.open(tmp_path / "s")
    camera = read_opencv_calibration(calibration)
    assert session.camera.fx == pytest.approx(camera.fx) and session.camera.has_distortion
    truth = np.load(tmp_path / "s" / "ground_truth" / "truth.npz")
    import torch

    from handtraj.kernels.camera import project

    uv = project(torch.from_numpy(truth["keypoints3d"]), camera).numpy()
    np.testing.assert_allclose(uv, truth["uv"], atol=1e-6)


def test_full_disk_during_simulate_is_one_line_naming_the_file(tmp_path, monkeypatch):
    import builtins
    import errno

    from click.testing import CliRunner

    from handtraj.tensorpipe import session as session_module
    from handtraj.tensorpipe.simulate.cli import simulate

    written = []

    class FullDisk:
        """A file whose write() fails as on a full disk once a few depth frames are stored."""

        def __init__(self, handle):
            self.handle = handle

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.handle.close()

        def write(self, data):
            self.handle.write(data[:7])
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):
            return getattr(self.handle, name)

    def fake_open(file, mode="r", *args, **kwargs):
        handle = builtins.open(file, mode, *args, **kwargs)
        if str(file).endswith(".npy.tmp"):
            written.append(file)
            if len(written) > 3:
                return FullDisk(handle)
        return handle

    monkeypatch.setattr(session_module, "open", fake_open, raising=False)
    result = CliRunner().invoke(simulate, ["--out", str(tmp_path / "s"), "--duration", "1"])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    line = result.output.strip().splitlines()[-1]
    # the writer threads store frames in any order: which depth file hit the full disk varies
    assert "No space left on device" in line and re.search(r"frames/\d{6}/\d{6}\.npy", line), line
    assert not list((tmp_path / "s").rglob("*.tmp"))  # nothing half-written left
