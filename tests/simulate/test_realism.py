"""The simulator as varied as real hands: bone proportions, finger-correlated 2D errors, fast motions."""

from __future__ import annotations

import numpy as np
import pytest

from handtraj.kernels.hand_model import FINGER_CHAINS, FINGER_NAMES, PARENT
from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.simulate import load_simulation_config
from handtraj.tensorpipe.simulate.config import FREE_MOTIONS, NOISE_LEVELS
from handtraj.tensorpipe.simulate.detector import detect
from handtraj.tensorpipe.simulate.kinematics import person_bone_lengths
from handtraj.tensorpipe.simulate.motions import FREE_RATES_HZ, Performance


def test_bones_vary_bone_by_bone_like_real_hands():
    """After removing each person's overall scale, bones differ from the table by >= 10 % (sd),
    some beyond 0.7-1.3, none beyond the anatomical clip."""
    config = load_simulation_config()
    hand_model = load_processing_config().hand
    generic = np.array([hand_model.bone_lengths_m[f] for f in FINGER_NAMES])
    rng = np.random.default_rng(0)
    ratios = np.stack([person_bone_lengths(hand_model, config.hand, rng) / generic for _ in range(400)])
    scale = np.exp(np.log(ratios).mean(axis=(1, 2), keepdims=True))
    relative = ratios / scale
    assert 0.10 <= np.log(relative).std() <= 0.16
    assert np.log(scale).std() > 0.03  # people differ in size too
    outside = (relative < 0.7) | (relative > 1.3)
    assert 0.002 < outside.mean() < 0.1 and outside.any(axis=(1, 2)).mean() > 0.2
    low, high = config.hand.bone_ratio_limits
    assert ratios.min() >= low * scale.min() - 1e-12 and (ratios / scale).max() < high / 0.8
    # seeded: the same generator state gives the same person
    a = person_bone_lengths(hand_model, config.hand, np.random.default_rng(5))
    np.testing.assert_array_equal(a, person_bone_lengths(hand_model, config.hand, np.random.default_rng(5)))


def test_finger_errors_are_correlated_along_the_finger():
    """Joints of one finger share most of their error; joints of different fingers do not."""
    config = load_simulation_config().detector
    quiet = {"pixel_sigma_px": 0.3, "correlated_sigma_px": 0.3, "outlier": 0.0, "swap": 0.0, "finger_swap": 0.0,
             "drop_visible": 0.0, "drop_occluded": 0.0, "hand_drop": 0.0}
    from dataclasses import replace

    config = replace(config, **quiet)
    F_ = 3000
    uv = np.full((F_, 2, 21, 2), 200.0)
    error = detect(uv, np.zeros((F_, 2, 21), bool), 512, 424, config, np.random.default_rng(1)).keypoints[..., 0] - 200.0
    e = error[:, 0]
    same = np.corrcoef(e[:, 7], e[:, 8])[0, 1]  # index DIP and tip
    other = np.corrcoef(e[:, 8], e[:, 16])[0, 1]  # index tip and ring tip
    assert same > 0.8 and abs(other) < 0.15
    assert abs(np.std(e[:, 8]) - np.hypot(config.finger_sigma_px, np.hypot(0.3, 0.3))) < 0.35
    # the whole finger drifts slowly: frame-to-frame correlation of the shared offset
    assert np.corrcoef(e[1:, 8], e[:-1, 8])[0, 1] > 0.7
    # the independent level switches the shared part off: fingers' joints decorrelate
    indep = replace(config, **NOISE_LEVELS["independent"]["detector"])
    e = detect(uv, np.zeros((F_, 2, 21), bool), 512, 424, indep, np.random.default_rng(1)).keypoints[:, 0, :, 0] - 200.0
    assert abs(np.corrcoef(e[:, 7], e[:, 8])[0, 1]) < 0.15


def test_finger_swaps_exchange_neighbouring_fingers_and_are_marked():
    from dataclasses import replace

    config = replace(load_simulation_config().detector, finger_swap=0.2, drop_visible=0.0, hand_drop=0.0, swap=0.0,
                     outlier=0.0, pixel_sigma_px=0.0, correlated_sigma_px=0.0, finger_sigma_px=0.0)
    uv = np.tile(np.arange(21, dtype=float)[None, None, :, None] * 10 + 50, (200, 2, 1, 2))
    det = detect(uv, np.zeros((200, 2, 21), bool), 512, 424, config, np.random.default_rng(2))
    moved = np.abs(det.keypoints[..., 0] - uv[..., 0]) > 1e-9
    np.testing.assert_array_equal(moved, det.finger_swapped)
    assert 0.1 < det.finger_swapped.any(-1).mean() < 0.3
    assert not det.finger_swapped[..., [0, 1, 2, 3, 4, 5, 9, 13, 17]].any()  # thumb, wrist and knuckles stay


def _joint_angles_ok(kp, hand_model):
    for hand in (0, 1):
        for finger, chain in enumerate(FINGER_CHAINS):
            limits = np.radians(hand_model.joint_limits_deg[FINGER_NAMES[finger]])
            for step in range(1, 4):
                a = kp[:, hand, chain[step - 1]] - kp[:, hand, PARENT[chain[step - 1]]]
                b = kp[:, hand, chain[step]] - kp[:, hand, chain[step - 1]]
                angle = np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1))
                assert np.all(angle <= limits[step - 1][1] + 1e-9), (FINGER_NAMES[finger], step)


@pytest.mark.parametrize("motion", FREE_MOTIONS)
def test_fast_motions_have_power_at_their_rate(motion):
    """Flap, grab, clap and shake put their power at the drawn rate (3-5 Hz content), keep bones
    and joint limits, and report a proper palm frame."""
    config = load_simulation_config(overrides={"motion": motion, "seed": 0})
    hand_model = load_processing_config().hand
    perf = Performance(config, hand_model, np.random.default_rng(4))
    rate = 100.0
    t = np.arange(0, 10, 1 / rate)
    state = perf.state(t)
    kp = state.keypoints
    for hand in (0, 1):
        lengths = np.linalg.norm(kp[:, hand, 1:] - kp[:, hand, list(PARENT[1:])], axis=-1)
        np.testing.assert_allclose(lengths, np.broadcast_to(perf.bones[hand].reshape(-1), lengths.shape), rtol=1e-9)
    _joint_angles_ok(kp, hand_model)
    R = state.palm_rotation
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    # the signal each movement drives: wrist-relative fingertip (flap, grab), wrist (clap, shake)
    point = kp[:, 1, 12] - kp[:, 1, 0] if motion in ("flap", "grab") else kp[:, 1, 0]
    x = point - point.mean(0)
    power = (np.abs(np.fft.rfft(x * np.hanning(len(t))[:, None], axis=0)) ** 2).sum(-1)
    freq = np.fft.rfftfreq(len(t), 1 / rate)
    f0 = perf.free[1].frequency_hz
    low, high = FREE_RATES_HZ[motion]
    assert low <= f0 <= high
    band = np.abs(freq - f0) < 0.35
    assert power[band].sum() > 0.4 * power[freq > 0.3].sum()
    assert (freq[1:][power[1:].argmax()] - f0) < 0.4
    if motion == "clap":  # the palms meet
        gap = np.abs(kp[:, 0, 9, 0] - kp[:, 1, 9, 0])
        assert gap.min() < 0.05 and gap.max() > 0.25


def test_distance_spans_the_working_range():
    for distance in (0.6, 1.5):
        config = load_simulation_config(overrides={"motion": "grab", "scene": {"distance_m": distance}})
        perf = Performance(config, load_processing_config().hand, np.random.default_rng(0))
        z = perf.state(np.linspace(0, 2, 20)).keypoints[..., 2]
        assert abs(np.median(z) - distance) < 0.1
