"""``tensorpipe live``: a short simulated session replayed through the whole live pipeline, the
messages received on a loopback UDP socket; drops counted when a stage is too slow; the live
filter equal to the offline causal one; the queue's drop policy."""

from __future__ import annotations

import math
import sys
import threading
import time

import numpy as np
import pytest
import torch

from handtraj.tensorpipe.live.messages import SCHEMA, PoseReceiver, check_message
from handtraj.tensorpipe.live.stages import END, DropQueue

FRAMES = 16


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from handtraj.tensorpipe.simulate import load_simulation_config, simulate_session

    # every frame of the 30 fps camera stored (no simulated disk): a 30 fps session
    config = load_simulation_config(overrides={"duration_s": 1.0, "seed": 5, "motion": "periodic", "hands": 2,
                                               "timing": {"store_time_mean_s": 0.0, "store_time_sd_s": 0.0,
                                                          "stall_probability": 0.0}})
    out = tmp_path_factory.mktemp("live") / "session"
    simulate_session(out, config)
    return out

def _settings(port: int, lag: int = 0, **pipeline):
    from handtraj.tensorpipe.live.settings import load_live_settings

    # the lift on the stage's thread unless asked: a worker process compiles the fit again per run
    pipeline = {"print_every_s": 0.0, "lift_process": False, **pipeline}
    return load_live_settings(overrides={"udp": {"port": port}, "pipeline": pipeline,
                                         "fit": {"iterations": 3, "calibration_frames": 8, "lag": lag},
                                         "palm": {"calibration_frames": 8, "min_frames": 2}})


def _calibration_workers() -> list[int]:
    """The pids of this process's children that are calibration workers (Linux /proc; [] elsewhere)."""
    import os
    from pathlib import Path

    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            command = (proc / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and b"handtraj.kernels.background" in command:
            found.append(int(proc.name))
    return found


def _config():
    from handtraj.tensorpipe.config import load_processing_config

    return load_processing_config(overrides={"filter": {"zero_phase": False}})


@pytest.mark.parametrize("lag, lift_process", [(0, True), (1, False)])
def test_replayed_session_arrives_on_udp_with_the_schema_and_near_the_truth(session, lag, lift_process):
    """Every frame once, in order, near the truth; with fit.lag 1 the lift stage holds each frame
    until the next one is solved and flushes the last at the end of the stream; the lift in its
    worker process (pipeline.lift_process, the default) or on the stage's thread."""
    from handtraj.tensorpipe.live.cli import run_live

    receiver = PoseReceiver()
    switch_interval = sys.getswitchinterval()
    # lossless and unpaced: every frame is lifted, whatever the machine's load
    result = run_live(_settings(receiver.port, lag, when_full="wait", lift_process=lift_process), _config(), replay=session,
                      keypoints=session / "openpose_json", ros=False, max_frames=FRAMES, paced=False)
    messages = receiver.close()
    assert sys.getswitchinterval() == switch_interval  # pipeline.switch_interval_s holds for the run only
    assert _calibration_workers() == []  # the run stopped its worker processes (lift, calibration)
    assert result.frames == FRAMES and result.stop_reason == "end of source"
    assert result.published == {"left": FRAMES, "right": FRAMES}
    assert all(q["dropped"] == 0 for q in result.queues.values())
    assert len(messages) == 2 * FRAMES
    for message in messages:
        check_message(message)
        assert message["schema"] == SCHEMA and message["frame_id"] == "camera"
    truth = np.load(session / "ground_truth" / "truth.npz")
    times = np.asarray(truth["timestamps"])
    errors = []
    for hand, name in enumerate(("left", "right")):
        mine = [m for m in messages if m["hand"] == name]
        t = [m["t"] for m in mine]
        assert t == sorted(t) and len(set(t)) == len(t), "timestamps increase per hand"
        assert [m["frame"] for m in mine] == list(range(FRAMES))
        valid = [m for m in mine if m["valid"]]
        # no orientation before the palm template has its first complete palm frames
        assert len(valid) >= 5, f"{name}: only {len(valid)} valid poses"
        for m in valid:
            row = int(np.argmin(np.abs(times - m["t"])))
            errors.append(np.linalg.norm(np.asarray(m["position"]) - truth["keypoints3d"][row, hand, 5]))
            assert m["latency_ms"] >= 0
    # the causal filter lags and the table hand is in use for the first frames: centimetres, not metres
    assert float(np.median(errors)) < 0.03, np.median(errors)
    assert result.latency["from_capture"]["published"]["count"] == FRAMES


class SlowKeypoints:
    """The stored keypoints behind a detector that takes 0.15 s a frame (slower than 30 fps)."""

    def __init__(self, path, session) -> None:
        from handtraj.tensorpipe.live.detection import StoredKeypoints

        self.inner = StoredKeypoints(path, session)
        self.source = "slow"

    def keypoints(self, frame):
        time.sleep(0.15)
        return self.inner.keypoints(frame)


def test_a_slow_stage_drops_frames_and_counts_them(session):
    from handtraj.tensorpipe.live.cli import run_live
    from handtraj.tensorpipe.session import Session

    receiver = PoseReceiver()
    slow = SlowKeypoints(session / "openpose_json", Session.open(session))
    result = run_live(_settings(receiver.port, queue_size=1), _config(), replay=session, ros=False,
                      max_frames=FRAMES, paced=True, keypoints=session / "openpose_json", keypoint_provider=slow)
    messages = receiver.close()
    detect = result.queues["detect"]
    assert detect["offered"] == FRAMES
    assert detect["dropped"] > 0 and detect["high_water"] <= 1
    assert result.stage_frames["detect"] + detect["dropped"] == FRAMES
    for stage, before in (("lift", "detect"), ("smooth", "lift"), ("publish", "smooth")):
        queue = result.queues[stage]
        assert queue["offered"] == result.stage_frames[before]
        assert result.stage_frames[stage] + queue["dropped"] == queue["offered"]
    assert result.published == {"left": result.stage_frames["publish"], "right": result.stage_frames["publish"]}
    assert len(messages) == sum(result.published.values())


def test_drop_queue_drops_the_oldest_and_counts():
    queue = DropQueue("q", 2)
    for item in range(5):
        queue.put(item)
    queue.put(END)
    assert [queue.get() for _ in range(3)] == [3, 4, END]
    assert queue.counters() == {"offered": 5, "dropped": 3, "high_water": 2}


def test_drop_queue_waits_when_asked():
    queue = DropQueue("q", 1, "wait")
    queue.put(0)
    threading.Timer(0.1, queue.get).start()
    queue.put(1)  # blocks until the timer took item 0
    assert queue.get() == 1 and queue.counters()["dropped"] == 0


def test_live_filter_equals_the_offline_causal_filter():
    from handtraj.kernels.kalman import kalman_filter, quaternion_exp, rotation_smoother
    from handtraj.tensorpipe.live.hand_state import CausalChannels, CausalRotation

    generator = torch.Generator().manual_seed(0)
    T = 25
    t = torch.cumsum(0.02 + 0.03 * torch.rand(T, generator=generator, dtype=torch.float64), 0)
    z = torch.randn(3, T, generator=generator, dtype=torch.float64) * 0.01 + torch.linspace(0, 0.1, T, dtype=torch.float64)
    variance = torch.full((3, T), 1e-4, dtype=torch.float64)
    variance[:, 7] = math.inf  # a missing frame
    z[:, 12] += 0.2  # an outlier the gate meets
    q = quaternion_exp(torch.randn(T, 3, generator=generator, dtype=torch.float64) * 0.2)
    q_var = torch.full((T,), 1e-3, dtype=torch.float64)
    q_var[9] = math.inf
    channels, rotation = CausalChannels(3, 4.0, 2, 16.3, pooled=True), CausalRotation(6.0, 2)
    live_z = torch.stack([channels.step(float(t[k]), z[:, k], variance[:, k]) for k in range(T)], -1)
    live_q = torch.stack([rotation.step(float(t[k]), q[k] if math.isfinite(q_var[k]) else None, float(q_var[k]))
                          for k in range(T)])
    batch = kalman_filter(z, variance, t, 4.0, 2, gate=16.3, gate_dim=0).mean[..., 0]
    batch_q = rotation_smoother(q, q_var, t, 6.0, 2, causal=True).quaternion
    torch.testing.assert_close(live_z, batch, rtol=0, atol=1e-12)
    torch.testing.assert_close(live_q, batch_q, rtol=0, atol=1e-12)


def test_live_is_in_the_command_table_and_its_help_is_light():
    import subprocess
    import sys

    from handtraj.tensorpipe.cli import COMMANDS

    assert COMMANDS["live"] == "handtraj.tensorpipe.live.cli:live"
    code = ("import sys; from handtraj.tensorpipe.cli import main; main(['live', '--help']); "
            "print(sorted(m for m in ('torch', 'mediapipe', 'rerun', 'rclpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "--replay" in out.stdout and out.stdout.strip().endswith("[]"), out.stdout + out.stderr


class NoHands:
    """A detector that finds nothing (the fake device shows no hand)."""

    source = "none"

    def keypoints(self, frame):
        out = np.full((2, 21, 3), np.nan, dtype=np.float32)
        out[..., 2] = 0.0
        return out


def test_fake_device_streams_invalid_poses_and_records_the_frames(tmp_path):
    from handtraj.tensorpipe.live.cli import run_live
    from handtraj.tensorpipe.session import Session

    receiver = PoseReceiver()
    result = run_live(_settings(receiver.port, when_full="wait"), _config(), device_name="fake", ros=False,
                      max_frames=8, record_to=tmp_path / "recorded", keypoint_provider=NoHands())
    messages = receiver.close()
    assert result.frames == 8 and len(messages) == 16
    assert all(not m["valid"] and m["position"] is None for m in messages)
    assert result.recording["written"] == 8 and result.recording["dropped"] == 0
    recorded = Session.open(tmp_path / "recorded")
    assert len(recorded) == 8 and recorded.manifest["ended_cleanly"]
    assert recorded.depth(0).shape == (424, 512)
    # the fake device's frames as `record` stores them: uint16 mm depth, the device's own timestamps
    assert recorded.manifest["depth_unit"] == "uint16_mm"
    assert np.all(np.diff(recorded.timestamps) > 0)


def test_bad_arguments_are_refused_with_a_message(tmp_path, capsys):
    from handtraj.tensorpipe.cli import main

    assert main(["live", "--keypoints", str(tmp_path)]) == 2  # stored keypoints need a replay
    assert main(["live", "--replay", str(tmp_path), "--quiet", "--no-udp"]) == 1  # not a session
    assert "session.json" in capsys.readouterr().err


def test_a_fit_lag_outside_the_window_is_refused():
    from handtraj.tensorpipe.config import ConfigError
    from handtraj.tensorpipe.live.settings import load_live_settings

    assert load_live_settings(overrides={"fit": {"lag": 2}}).fit.lag == 2
    with pytest.raises(ConfigError, match="fit.lag"):
        load_live_settings(overrides={"fit": {"lag": 6, "window": 6}})
    with pytest.raises(ConfigError, match="switch_interval_s"):
        load_live_settings(overrides={"pipeline": {"switch_interval_s": 0.0}})
    with pytest.raises(ConfigError, match="wrist_check_frames"):
        load_live_settings(overrides={"fit": {"wrist_check_frames": -1}})
    with pytest.raises(ConfigError, match="fit.background"):
        load_live_settings(overrides={"fit": {"background": "fork"}})
    with pytest.raises(ConfigError, match="fit.background_nice"):
        load_live_settings(overrides={"fit": {"background_nice": 20}})
    with pytest.raises(ConfigError, match="fit.solver"):
        load_live_settings(overrides={"fit": {"solver": "adam"}})
    assert load_live_settings().fit.solver == "batched"
    mode = lambda background, lossless: load_live_settings(  # noqa: E731
        overrides={"fit": {"background": background}}).fit.calibration_mode(lossless)
    assert (mode("auto", False), mode("auto", True)) == ("process", False)
    assert (mode("thread", True), mode("process", True), mode("inline", False)) == ("thread", "process", False)


def test_rerun_view_writes_a_recording(tmp_path):
    pytest.importorskip("rerun")
    from handtraj.tensorpipe.live.rerun_view import RerunSink

    sink = RerunSink(save=str(tmp_path / "live.rrd"))
    base = {"schema": SCHEMA, "hand": "right", "frame": 0, "t": 0.0, "stamp": 0.0, "calibrated": False,
            "frame_id": "camera", "latency_ms": 1.0}
    sink.publish({**base, "valid": True, "position": [0.1, 0.0, 1.0], "quaternion": [1.0, 0.0, 0.0, 0.0],
                  "aperture": 0.05, "grasp": False})
    sink.publish({**base, "frame": 1, "t": 0.033, "valid": False, "position": None, "quaternion": None,
                  "aperture": None, "grasp": None})
    sink.close()
    assert sink.counters() == {"sent": 1}
    assert (tmp_path / "live.rrd").stat().st_size > 0


def test_ros_sink_publishes_poses_where_rclpy_is_importable():
    pytest.importorskip("rclpy")
    from handtraj.tensorpipe.live.ros import RosSink

    sink = RosSink("handtraj_live_test", "handtraj_test", "camera", "handtraj_test_")
    message = {"schema": SCHEMA, "hand": "left", "frame": 0, "t": 0.0, "stamp": 1700000000.25, "valid": True,
               "position": [0.1, 0.2, 1.0], "quaternion": [1.0, 0.0, 0.0, 0.0], "aperture": None, "grasp": None,
               "calibrated": False, "frame_id": "camera", "latency_ms": 1.0}
    sink.publish(message)
    sink.publish({**message, "valid": False, "position": None, "quaternion": None})  # not published
    sink.close()
    assert sink.counters() == {"sent": 1}


class SwappingKeypoints:
    """The stored keypoints with left and right exchanged in a few frames, as a detector does."""

    def __init__(self, path, session, frames) -> None:
        from handtraj.tensorpipe.live.detection import StoredKeypoints

        self.inner = StoredKeypoints(path, session)
        self.frames, self.source = set(frames), "swapping"

    def keypoints(self, frame):
        hands = self.inner.keypoints(frame)
        return hands[::-1].copy() if frame.position in self.frames else hands


def test_a_frame_with_swapped_hands_is_exchanged_back(session):
    from handtraj.tensorpipe.live.cli import run_live
    from handtraj.tensorpipe.session import Session

    receiver = PoseReceiver()
    swapping = SwappingKeypoints(session / "openpose_json", Session.open(session), frames=(7, 11))
    result = run_live(_settings(receiver.port, when_full="wait"), _config(), replay=session, ros=False,
                      max_frames=FRAMES, paced=False, keypoints=session / "openpose_json", keypoint_provider=swapping)
    receiver.close()
    # the simulated detections themselves swap now and then: at least the two made here
    assert result.identities["swaps"] >= 2
    off = load_processing_config_without_tracking()
    receiver = PoseReceiver()
    swapping = SwappingKeypoints(session / "openpose_json", Session.open(session), frames=(7, 11))
    untracked = run_live(_settings(receiver.port, when_full="wait"), off, replay=session, ros=False,
                         max_frames=FRAMES, paced=False, keypoints=session / "openpose_json", keypoint_provider=swapping)
    receiver.close()
    assert untracked.identities["swaps"] == 0


def load_processing_config_without_tracking():
    from handtraj.tensorpipe.config import load_processing_config

    return load_processing_config(overrides={"filter": {"zero_phase": False}, "tracking": {"enabled": False}})


def test_the_palm_template_starts_again_when_the_fits_model_changes():
    # the online fit moves a hand's wrist behind the knuckles (or fits its lengths): the template
    # built from the joints before it no longer fits them, and is built again from the next frames
    from handtraj.tensorpipe.live.hand_state import HandState
    from handtraj.tensorpipe.live.settings import load_live_settings

    generator = torch.Generator().manual_seed(3)
    base = torch.randn(21, 3, generator=generator, dtype=torch.float64) * 0.03 + torch.tensor([0.0, 0.0, 0.8],
                                                                                          dtype=torch.float64)
    mirrored = base.clone()
    mirrored[0, 2] -= 0.08  # the wrist in front of the knuckles
    settings = load_live_settings(overrides={"palm": {"calibration_frames": 6, "min_frames": 2}})
    state = HandState(1, _config(), settings.palm)
    valid, sigma = torch.ones(21, dtype=torch.bool), torch.full((21,), 0.005, dtype=torch.float64)
    for k in range(8):
        state.step(k / 30.0, mirrored, valid, sigma, calibrated=False, revision=0)
    before = state.palm.template.clone()
    assert state.palm.frozen
    for k in range(8, 16):
        state.step(k / 30.0, base, valid, sigma, calibrated=False, revision=1)
    span = lambda template, a, b: float((template[a] - template[b]).norm())  # noqa: E731  (template rows: 0 1 5 9 13 17)
    wrist_to_middle = float((base[0] - base[9]).norm())
    assert span(state.palm.template, 0, 3) == pytest.approx(wrist_to_middle, abs=1e-9)
    assert span(before, 0, 3) != pytest.approx(wrist_to_middle, abs=1e-3)


def _lift_inputs(frames: int = 8):
    """Both hands' made-up detections and depths (a straight fan of joints at ~0.9 m)."""
    import torch

    generator = torch.Generator().manual_seed(3)
    joints = torch.arange(21, dtype=torch.float64)
    uv = torch.stack((200.0 + 3 * joints, 200.0 + 2 * (joints % 5)), dim=-1)
    for f in range(frames):
        noise = 0.3 * torch.randn(2, 21, 2, generator=generator, dtype=torch.float64)
        keypoints = torch.cat((uv.expand(2, -1, -1) + noise, torch.ones(2, 21, 1, dtype=torch.float64)), dim=-1)
        yield f / 30.0, keypoints, (0.9 + 0.002 * joints + 0.001 * f).expand(2, -1).clone()


def _lifts():
    from handtraj.kernels.intrinsics import PinholeCamera
    from handtraj.tensorpipe.live.hand_state import OnlineLift
    from handtraj.tensorpipe.live.lift_process import LiftProcess
    from handtraj.tensorpipe.live.settings import load_live_settings

    camera = PinholeCamera(365.0, 365.0, 256.0, 212.0, 512, 424)
    fit = load_live_settings(overrides={"fit": {"compile": False, "iterations": 4, "calibration_frames": 100,
                                                "wrist_check_frames": 0}}).fit
    return OnlineLift(camera, _config(), fit), LiftProcess(camera, _config(), fit)


def test_the_lift_in_its_worker_process_gives_the_same_frames():
    here, there = _lifts()
    try:
        assert there.warm_up() is False and there.lag == 0 and not there.compiles
        assert _calibration_workers(), "the worker process runs"
        for t, keypoints, depth in _lift_inputs():
            mine, theirs = here.step(t, keypoints, depth), there.step(t, keypoints, depth)
            torch_testing_close(theirs.points, mine.points)
            assert theirs.valid.equal(mine.valid) and theirs.revision.equal(mine.revision)
        assert there.flush() == []
    finally:
        here.close()
        there.close()
    assert _calibration_workers() == []


def test_a_lift_whose_worker_process_died_goes_on_in_this_process():
    here, there = _lifts()
    try:
        frames = list(_lift_inputs(4))
        there.step(*frames[0])
        there._process._popen.kill()
        with pytest.warns(RuntimeWarning, match="worker process died"):
            lifted = there.step(*frames[1])
        assert lifted is not None and lifted.points.shape == (2, 21, 3)
        assert there.step(*frames[2]).valid.any()
    finally:
        here.close()
        there.close()


def torch_testing_close(actual, expected):
    import torch

    torch.testing.assert_close(actual, expected, equal_nan=True)


def test_a_lossless_replay_gives_the_same_poses_every_time(session):
    """With the queues waiting, fit.background auto calibrates in the step that completes the
    calibration's frames: the poses do not depend on how fast the machine ran the run."""
    from handtraj.tensorpipe.live.cli import run_live

    runs = []
    for _ in range(2):
        receiver = PoseReceiver()
        result = run_live(_settings(receiver.port, when_full="wait"), _config(), replay=session,
                          keypoints=session / "openpose_json", ros=False, max_frames=FRAMES, paced=False)
        runs.append(sorted((m["hand"], m["frame"], m["calibrated"], tuple(m["position"] or ()), tuple(m["quaternion"] or ()))
                           for m in receiver.close()))
        assert result.published == {"left": FRAMES, "right": FRAMES}
    assert runs[0] == runs[1]
    assert any(calibrated for _, _, calibrated, _, _ in runs[0])  # the bone lengths came in during the run
