"""Orientation frames (thesis eq. 4.1-4.5), quaternion / roll-pitch-yaw conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from handtraj.kernels.orientation import (
    frames_from_keypoints,
    quaternion_multiply,
    quaternion_sign_continuity,
    quaternion_to_rotation,
    rotation_angle_between,
    rotation_outliers,
    rotation_to_quaternion,
    rotation_to_rpy,
    rpy_to_rotation,
)


def frame_reference(points: np.ndarray, triple) -> np.ndarray:
    """Thesis eq. 4.2-4.5 for one hand, written out."""
    o, b, c = triple
    v_ob = points[b] - points[o]
    v_oc = points[c] - points[o]
    z = v_ob
    x = np.cross(v_oc, v_ob)
    y = np.cross(z, x)
    return np.stack([x / np.linalg.norm(x), y / np.linalg.norm(y), z / np.linalg.norm(z)], axis=1)


def random_rotations(n: int, seed: int = 0) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


def test_frames_match_reference(device, dtype, tol):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(4, 2, 21, 3))
    for triple in [(0, 9, 12), (5, 8, 17)]:
        R, valid = frames_from_keypoints(torch.tensor(points, dtype=dtype, device=device), triple)
        assert R.shape == (4, 2, 3, 3) and valid.shape == (4, 2) and bool(valid.all())
        expected = np.array([[frame_reference(points[i, h], triple) for h in range(2)] for i in range(4)])
        np.testing.assert_allclose(R.cpu().double().numpy(), expected, atol=tol * 10)


def test_frame_known_hand_and_rigid_motion(device, dtype, tol):
    """A hand built in its own frame, rotated and moved: the frame recovers the rotation."""
    local = torch.zeros(21, 3, dtype=torch.float64)
    local[9] = torch.tensor([0.0, 0.0, 0.09])  # z: wrist -> middle MCP
    local[12] = torch.tensor([0.0, 0.05, 0.15])  # bent middle finger: in the y-z plane, +y
    rotations = torch.tensor(random_rotations(8))
    translation = torch.tensor([0.1, -0.2, 1.0])
    points = local @ rotations.transpose(-1, -2) + translation
    R, valid = frames_from_keypoints(points.to(device=device, dtype=dtype), (0, 9, 12))
    assert bool(valid.all())
    # x = v(0,12) x v(0,9) = (0, .05, .15) x (0, 0, .09) -> +x; so the local frame is the identity
    torch.testing.assert_close(R.cpu().double(), rotations, atol=tol * 10, rtol=0)


def test_frame_degenerate_is_nan_and_masked(device, dtype):
    points = torch.zeros(3, 21, 3, dtype=dtype, device=device)
    points[:, 9] = torch.tensor([0.0, 0.0, 0.1])
    points[0, 12] = torch.tensor([0.0, 0.0, 0.2])  # collinear with 0 and 9
    points[1, 12] = torch.tensor([0.0, 0.05, 0.2])
    points[1, 9] = float("nan")  # missing keypoint
    points[2, 12] = torch.tensor([0.01, 0.0, 0.2])  # fine
    R, valid = frames_from_keypoints(points, (0, 9, 12))
    assert valid.tolist() == [False, False, True]
    assert torch.isnan(R[:2]).all() and torch.isfinite(R[2]).all()


def test_frame_bad_triple_and_shape():
    with pytest.raises(ValueError, match="triple"):
        frames_from_keypoints(torch.zeros(21, 3), (0, 0, 12))
    with pytest.raises(ValueError, match="shape"):
        frames_from_keypoints(torch.zeros(21, 2), (0, 9, 12))


def test_quaternion_round_trip_and_scipy_order(device, dtype, tol):
    matrices = random_rotations(64, seed=3)
    R = torch.tensor(matrices, dtype=dtype, device=device)
    q = rotation_to_quaternion(R)
    assert q.shape == (64, 4) and bool((q[:, 0] >= 0).all())
    scipy_xyzw = Rotation.from_matrix(matrices).as_quat()
    scipy_wxyz = np.concatenate([scipy_xyzw[:, 3:], scipy_xyzw[:, :3]], axis=1)
    scipy_wxyz *= np.sign(scipy_wxyz[:, :1])
    np.testing.assert_allclose(q.cpu().double().numpy(), scipy_wxyz, atol=tol * 10)
    torch.testing.assert_close(quaternion_to_rotation(q), R, atol=tol * 10, rtol=0)


def test_convention_quaternion_w_first():
    # 90 degrees about z: w = cos 45, z = sin 45
    R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    q = rotation_to_quaternion(R)
    torch.testing.assert_close(q, torch.tensor([math.sqrt(0.5), 0, 0, math.sqrt(0.5)], dtype=torch.float64))


def test_quaternion_nan_passthrough():
    R = torch.full((2, 3, 3), float("nan"))
    R[1] = torch.eye(3)
    q = rotation_to_quaternion(R)
    assert torch.isnan(q[0]).all() and torch.allclose(q[1], torch.tensor([1.0, 0, 0, 0]))
    assert torch.isnan(quaternion_to_rotation(q)[0]).all()


def test_convention_rpy_matches_scipy_extrinsic_xyz(device, dtype, tol):
    matrices = random_rotations(200, seed=5)
    rpy = rotation_to_rpy(torch.tensor(matrices, dtype=dtype, device=device)).cpu().double().numpy()
    # thesis eq. 3.5: R = Rz(yaw) Ry(pitch) Rx(roll) = extrinsic x, then y, then z
    expected = Rotation.from_matrix(matrices).as_euler("xyz", degrees=False)
    np.testing.assert_allclose(rpy, expected, atol=tol * 100)
    # and the intrinsic ZYX reading gives the same angles reversed
    np.testing.assert_allclose(rpy[:, ::-1], Rotation.from_matrix(matrices).as_euler("ZYX"), atol=tol * 100)


def test_rpy_round_trip_and_eq35(device, dtype, tol):
    rpy = torch.tensor([[0.3, -0.4, 2.0], [-1.2, 0.1, -3.0], [0.0, 0.0, 0.0]], dtype=dtype, device=device)
    R = rpy_to_rotation(rpy)
    expected = Rotation.from_euler("xyz", rpy.cpu().double().numpy()).as_matrix()
    np.testing.assert_allclose(R.cpu().double().numpy(), expected, atol=tol * 10)
    torch.testing.assert_close(rotation_to_rpy(R), rpy, atol=tol * 100, rtol=0)


def test_rpy_gimbal_lock_is_finite_and_consistent():
    for pitch in (math.pi / 2, -math.pi / 2):
        R = rpy_to_rotation(torch.tensor([0.7, pitch, 0.0], dtype=torch.float64))
        rpy = rotation_to_rpy(R)
        assert torch.isfinite(rpy).all() and rpy[2] == 0
        torch.testing.assert_close(rpy_to_rotation(rpy), R, atol=1e-9, rtol=0)


def test_sign_continuity_over_time_and_gaps(device, dtype):
    angles = torch.linspace(0, 3 * math.pi, 50, dtype=torch.float64)  # a long turn about z
    q = torch.stack([torch.cos(angles / 2), 0 * angles, 0 * angles, torch.sin(angles / 2)], dim=-1)
    flipped = torch.where((q[:, :1] < 0), -q, q)  # canonical w >= 0: jumps where w crosses 0
    flipped = flipped.to(device=device, dtype=dtype).expand(2, -1, -1).clone()
    valid = torch.ones(2, 50, dtype=torch.bool, device=device)
    valid[1, 20:24] = False
    flipped[1, 20:24] = float("nan")
    out = quaternion_sign_continuity(flipped, valid)
    for row in range(2):
        good = out[row][valid[row]]
        assert bool(((good[1:] * good[:-1]).sum(-1) > 0).all())
    torch.testing.assert_close(out[0].cpu().double().abs(), q.abs(), atol=1e-6, rtol=0)
    assert torch.isnan(out[1, 20:24]).all()


def test_rotation_angle_and_multiply(device, dtype, tol):
    a = torch.tensor(random_rotations(10, seed=7), dtype=dtype, device=device)
    angle = torch.tensor(0.3, dtype=dtype, device=device)
    delta = rpy_to_rotation(torch.stack([angle * 0, angle * 0, angle]))
    torch.testing.assert_close(rotation_angle_between(a, a @ delta), torch.full((10,), 0.3, dtype=dtype, device=device), atol=tol * 1000, rtol=0)
    qa, qd = rotation_to_quaternion(a), rotation_to_quaternion(delta)
    torch.testing.assert_close(quaternion_to_rotation(quaternion_multiply(qa, qd)), a @ delta, atol=tol * 10, rtol=0)


def test_sign_continuity_time_first_axis():
    q = torch.tensor([[1.0, 0, 0, 0], [-1.0, 0, 0, 0], [0.9, 0.1, 0, 0]]).unsqueeze(1).repeat(1, 2, 1)  # (T, H, 4)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    out = quaternion_sign_continuity(q, torch.ones(3, 2, dtype=torch.bool), dim=0)
    assert bool((out[:, :, 0] > 0).all())


def _turning_hand(frames: int, rate_deg_s: float, noise_deg: float, seed: int):
    """Rotations of a hand turning steadily about a slowly moving axis, 15 fps with timing
    jitter, plus per-frame estimation noise: ``R (F, 3, 3)``, ``t (F,)``."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.05, 0.085, frames))
    axis = np.stack([np.cos(0.3 * t), np.sin(0.3 * t), np.full_like(t, 0.5)], 1)
    angle = np.deg2rad(rate_deg_s) * t
    truth = Rotation.from_rotvec(axis / np.linalg.norm(axis, axis=1, keepdims=True) * angle[:, None])
    noise = Rotation.from_rotvec(rng.normal(size=(frames, 3)) * np.deg2rad(noise_deg) / math.sqrt(3))
    return (noise * truth).as_matrix(), t


OUTLIER_SETTINGS = dict(window_s=0.3, max_rate_rad_s=math.radians(360), noise_rad=math.radians(60))


def test_rotation_outliers_finds_flipped_frames_only(device, dtype):
    R, t = _turning_hand(150, rate_deg_s=90, noise_deg=12, seed=3)
    flipped = [20, 21, 70, 121]  # one two-frame run and two single frames
    R[flipped] = R[flipped] @ Rotation.from_euler("x", 170, degrees=True).as_matrix()
    valid = np.ones(150, dtype=bool)
    valid[115:121] = False  # frame 121 starts a run after a gap: judged by its later neighbours
    R[~valid] = np.nan
    out = rotation_outliers(torch.tensor(R, dtype=dtype, device=device), torch.tensor(valid, device=device),
                            torch.tensor(t, dtype=dtype, device=device), **OUTLIER_SETTINGS)
    assert out.device.type == torch.device(device).type
    assert sorted(np.flatnonzero(out.cpu().numpy()).tolist()) == flipped


def test_rotation_outliers_keep_a_fast_real_turn_and_long_runs():
    R, t = _turning_hand(120, rate_deg_s=300, noise_deg=12, seed=4)  # fast but below 360 deg/s
    valid = torch.ones(120, dtype=torch.bool)
    assert not rotation_outliers(torch.tensor(R), valid, torch.tensor(t), **OUTLIER_SETTINGS).any()
    # a flipped run as long as the window cannot be told from a real turn: kept, not guessed
    R[40:46] = R[40:46] @ Rotation.from_euler("y", 170, degrees=True).as_matrix()
    out = rotation_outliers(torch.tensor(R), valid, torch.tensor(t), **OUTLIER_SETTINGS)
    assert not out[40:46].all()


def test_rotation_outliers_batch_and_sparse_frames():
    R, t = _turning_hand(60, rate_deg_s=60, noise_deg=5, seed=5)
    R[30] = R[30] @ Rotation.from_euler("z", 175, degrees=True).as_matrix()
    both = torch.tensor(np.stack([R, R]))  # (2 hands, F, 3, 3)
    valid = torch.ones(2, 60, dtype=torch.bool)
    valid[1, 25:30] = False
    valid[1, 31:36] = False  # hand 1: frame 30 has no neighbour within the window: not judged
    out = rotation_outliers(both, valid, torch.tensor(t), **OUTLIER_SETTINGS)
    assert out[0].nonzero().flatten().tolist() == [30]
    assert not out[1].any()
    with pytest.raises(ValueError, match="valid"):
        rotation_outliers(both, valid[0], torch.tensor(t), **OUTLIER_SETTINGS)
    with pytest.raises(ValueError, match="t must"):
        rotation_outliers(both, valid, torch.tensor(t[:-1]), **OUTLIER_SETTINGS)
