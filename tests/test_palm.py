"""Palm template and weighted Kabsch (kernels/palm.py): known rotations, the template from a
session, the palm frame's convention, and its agreement with the thesis triple."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from handtraj.kernels.orientation import frames_from_keypoints, rotation_angle_between
from handtraj.kernels.palm import (
    PALM_KEYPOINTS,
    PALMAR_SIGN,
    estimate_palm_template,
    fit_palm,
    palm_axes,
    palmar_sign,
    weighted_kabsch,
)

def right_hand(flexion_deg: float = 30.0) -> np.ndarray:
    """``(21, 3)`` an anatomical right hand: wrist at 0, z distal, thumb towards -x, palm facing +y."""
    points = np.zeros((21, 3))
    points[1] = [-0.025, 0.01, 0.025]  # thumb CMC: radial and a little palmar
    mcp_x = {5: -0.021, 9: 0.0, 13: 0.018, 17: 0.034}
    mcp_z = {5: 0.071, 9: 0.085, 13: 0.080, 17: 0.072}
    bend = math.radians(flexion_deg)
    for mcp in (5, 9, 13, 17):
        base = np.array([mcp_x[mcp], 0.0, mcp_z[mcp]])
        points[mcp] = base
        heading, position = 0.0, base
        for step, joint in enumerate((mcp + 1, mcp + 2, mcp + 3)):
            heading += bend
            position = position + 0.03 * np.array([0.0, math.sin(heading), math.cos(heading)])
            points[joint] = position
    for step, joint in enumerate((2, 3, 4)):  # thumb roughly towards the index
        points[joint] = points[1] + (step + 1) * np.array([0.006, 0.012, 0.025])
    return points


def as_tensor(x, dtype, device):
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def test_kabsch_recovers_a_known_rotation_with_one_point_missing(dtype, device):
    rng = np.random.default_rng(0)
    template = right_hand()[list(PALM_KEYPOINTS)]
    template = template - template.mean(0)
    truth = Rotation.random(random_state=1)
    target = truth.apply(template) + [0.1, -0.2, 1.1] + rng.normal(0, 0.0001, template.shape)
    target[3] = np.nan  # the middle MCP is occluded
    weights = np.where(np.isnan(target).any(-1), 0.0, 1.0)
    R, t, valid = weighted_kabsch(as_tensor(template, dtype, device), as_tensor(target, dtype, device),
                                  as_tensor(weights, dtype, device))
    assert bool(valid) and R.dtype == dtype and R.device.type == device.type
    angle = rotation_angle_between(R.double().cpu(), torch.from_numpy(truth.as_matrix()))
    assert math.degrees(float(angle)) < 0.5
    assert float(torch.linalg.det(R.double())) == pytest.approx(1.0, abs=1e-5)


def test_kabsch_matches_scipy_align_vectors_weighted():
    """Reference: scipy's Rotation.align_vectors (Wahba's problem) on centred random clouds."""
    rng = np.random.default_rng(2)
    for trial in range(5):
        source = rng.normal(0, 0.04, (6, 3))
        weights = rng.uniform(0.1, 2.0, 6)
        target = Rotation.random(random_state=trial).apply(source) + rng.normal(0, 0.003, (6, 3))
        R, _, _ = weighted_kabsch(torch.from_numpy(source), torch.from_numpy(target), torch.from_numpy(weights))
        cs = (weights[:, None] * source).sum(0) / weights.sum()
        ct = (weights[:, None] * target).sum(0) / weights.sum()
        reference, _ = Rotation.align_vectors(target - ct, source - cs, weights=weights)
        np.testing.assert_allclose(R.numpy(), reference.as_matrix(), atol=1e-9)


def test_kabsch_refuses_too_few_or_collinear_points_and_never_reflects():
    template = torch.randn(6, 3, dtype=torch.float64)
    _, _, valid = weighted_kabsch(template, template, torch.tensor([1.0, 1, 0, 0, 0, 0], dtype=torch.float64))
    assert not bool(valid)
    line = torch.linspace(0, 1, 6, dtype=torch.float64)[:, None] * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    _, _, valid = weighted_kabsch(line, line, torch.ones(6, dtype=torch.float64))
    assert not bool(valid)
    mirrored = template * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    R, _, valid = weighted_kabsch(template, mirrored, torch.ones(6, dtype=torch.float64))
    assert bool(valid) and float(torch.linalg.det(R)) == pytest.approx(1.0)


def turning_palms(frames: int, seed: int, rotations_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A right hand's six palm points ``(6, 3)`` and ``(F, 6, 3)`` of them at random rotations and
    places in front of the camera, 1 mm of noise."""
    rng = np.random.default_rng(seed)
    palm = right_hand()[list(PALM_KEYPOINTS)]
    rotations = Rotation.random(frames, random_state=rotations_seed)
    out = np.stack([rotations[f].apply(palm) for f in range(frames)]) + rng.normal(0, [0.1, 0.1, 1.0], (frames, 1, 3))
    return palm, out + rng.normal(0, 0.001, out.shape)


def test_template_from_a_session_is_the_palm_shape_despite_bad_frames():
    palm, frames = turning_palms(60, seed=3, rotations_seed=4)
    F = 60
    frames[::10, 2] += 0.03  # a wrong index MCP in one frame of ten
    valid = np.ones((F, 6), bool)
    valid[5::7, 4] = False
    template, count = estimate_palm_template(torch.from_numpy(frames), torch.from_numpy(valid))
    assert int(count) == F  # a frame missing one point counts too
    R, _, _ = weighted_kabsch(template, torch.from_numpy(palm - palm.mean(0)), torch.ones(6, dtype=torch.float64))
    aligned = template @ R.T
    assert float(torch.linalg.vector_norm(aligned - torch.from_numpy(palm - palm.mean(0)), dim=-1).max()) < 0.002
    none, zero = estimate_palm_template(torch.from_numpy(frames[:3]), torch.from_numpy(valid[:3]))
    assert int(zero) == 3 and bool(torch.isnan(none).all())  # fewer than min_frames
    none, zero = estimate_palm_template(torch.from_numpy(frames[:0]), torch.from_numpy(valid[:0]))
    assert int(zero) == 0 and bool(torch.isnan(none).all())  # no frame at all


def test_convention_palm_frame_axes():
    """z wrist -> middle MCP, y palmar (where the fingers flex), x = y x z (towards the little
    finger on a right hand), right-handed; the mirrored left hand gets x towards its thumb."""
    hand = right_hand()
    for side, points in ((1, hand), (0, hand * [-1.0, 1.0, 1.0])):  # left = mirror image in x
        palm = torch.from_numpy(points[list(PALM_KEYPOINTS)])
        R, valid = palm_axes(palm, PALMAR_SIGN[side])
        assert bool(valid)
        np.testing.assert_allclose(R[:, 2].numpy(), [0.0, 0.0, 1.0], atol=1e-9)
        assert float(R[1, 1]) > 0.99  # palmar = +y, the side the fingers flex to
        assert float(torch.linalg.det(R)) == pytest.approx(1.0)
        little_minus_index = points[17] - points[5]
        assert (float(R[:, 0] @ torch.from_numpy(little_minus_index)) > 0) == (side == 1)
        sign = palmar_sign(torch.from_numpy(points)[None], torch.ones(1, 21, dtype=torch.bool), -PALMAR_SIGN[side])
        assert float(sign) == PALMAR_SIGN[side]  # decided by the flexion, not by the (wrong) default


def test_palm_frame_is_the_thesis_triple_frame_for_a_flexed_middle_finger():
    """With the middle finger flexed in its own plane the thesis frame (0, 9, 12) and the palm
    frame agree; when the fingertip moves sideways (abduction, a finger not flexing in the plane
    of the wrist) the triple turns and the palm frame does not; a straight finger makes the
    triple degenerate, not the palm."""
    hand = right_hand(30.0)
    palm = torch.from_numpy(hand[list(PALM_KEYPOINTS)])
    template = palm - palm.mean(0)
    axes, _ = palm_axes(template, 1.0)
    turn = Rotation.from_rotvec([0.3, -0.4, 0.9])
    moved = torch.from_numpy(turn.apply(hand) + [0.0, 0.1, 0.9])
    variance = torch.full((6,), 0.0003 ** 2, dtype=torch.float64)  # 0.3 mm: ~0.2 deg over a 4 cm palm
    R_palm, centre, var_rot, ok = fit_palm(moved[list(PALM_KEYPOINTS)], variance, template, axes)
    R_triple, _ = frames_from_keypoints(moved, (0, 9, 12))
    assert bool(ok) and math.degrees(float(rotation_angle_between(R_palm, R_triple))) < 0.5
    assert 0 < float(var_rot) < math.radians(1) ** 2
    sideways = right_hand(30.0)
    sideways[12] += [0.012, 0.0, 0.0]
    curled = torch.from_numpy(turn.apply(sideways) + [0.0, 0.1, 0.9])
    R_palm2, _, _, _ = fit_palm(curled[list(PALM_KEYPOINTS)], variance, template, axes)
    R_triple2, _ = frames_from_keypoints(curled, (0, 9, 12))
    assert math.degrees(float(rotation_angle_between(R_palm2, R_palm))) < 1e-4
    assert math.degrees(float(rotation_angle_between(R_triple2, R_triple))) > 5
    straight = torch.from_numpy(turn.apply(right_hand(0.0)))
    _, triple_ok = frames_from_keypoints(straight, (0, 9, 12))
    _, _, _, palm_ok = fit_palm(straight[list(PALM_KEYPOINTS)], variance, template, axes)
    assert not bool(triple_ok) and bool(palm_ok)


def test_rotation_variance_is_the_kabsch_fits_own_scatter():
    """Monte Carlo: Kabsch fits of a flat palm under isotropic noise scatter per axis (mean over the
    three axes) as rotation_variance says; the old 3 / trace(A) form understated the in-plane axes."""
    from handtraj.kernels.palm import rotation_variance

    rng = np.random.default_rng(3)
    template = right_hand()[list(PALM_KEYPOINTS)]
    template = template - template.mean(0)
    sigma = 0.005
    n = 4000
    noisy = template[None] + rng.normal(0, sigma, (n, *template.shape))
    R, _, ok = weighted_kabsch(torch.from_numpy(template), torch.from_numpy(noisy), torch.ones(n, len(template), dtype=torch.float64))
    rotvec = Rotation.from_matrix(R.numpy()).as_rotvec()
    empirical = float((rotvec ** 2).sum(-1).mean() / 3)
    predicted = float(rotation_variance(torch.from_numpy(template), torch.full((len(template),), sigma ** 2, dtype=torch.float64)))
    assert bool(ok.all())
    assert predicted == pytest.approx(empirical, rel=0.1)


def test_template_from_the_usable_frames_alone_is_the_sessions_bit_for_bit(dtype, device):
    """template_from_frames on just the usable frames' palm points (the streamed trajectory stage
    keeps only those, hands padded to one length) gives estimate_palm_template of the whole
    session, bits and frame counts."""
    from handtraj.kernels.palm import palm_usable, template_from_frames

    rng = np.random.default_rng(7)
    palm = right_hand()[list(PALM_KEYPOINTS)]
    F = 80
    rotations = Rotation.random(2 * F, random_state=8)
    frames = np.stack([rotations[f].apply(palm) for f in range(2 * F)]).reshape(2, F, 6, 3)
    frames = frames + rng.normal(0, 0.002, frames.shape)
    valid = rng.random((2, F, 6)) > 0.15
    valid[1, :30, :3] = False  # the hands' usable counts differ
    points = as_tensor(np.where(valid[..., None], frames, np.nan), dtype, device)
    valid = torch.from_numpy(valid).to(device)
    whole, count = estimate_palm_template(points, valid)
    usable = palm_usable(points, valid)
    n = usable.sum(-1)
    kept = torch.full((2, int(n.max()), 6, 3), float("nan"), dtype=dtype, device=device)
    filled = torch.zeros(kept.shape[:2], dtype=torch.bool, device=device)
    for h in range(2):
        kept[h, :n[h]] = points[h][usable[h]]
        filled[h, :n[h]] = True
    compact, compact_count = template_from_frames(kept, filled)
    assert torch.equal(compact_count, count) and bool(torch.isfinite(whole).all())
    torch.testing.assert_close(compact, whole, rtol=0, atol=0)


def test_template_from_frames_that_each_miss_a_point(dtype, device):
    """No frame has all six palm points (the wrist or the thumb CMC hidden in every frame, as in a
    pinch): the template still comes out, the true palm within the noise, from frames aligned on
    the points they have."""
    palm, frames = turning_palms(40, seed=5, rotations_seed=6)
    F = 40
    valid = np.ones((F, 6), bool)
    valid[::2, 0] = False  # the wrist in every other frame
    valid[1::2, 1] = False  # the CMC in the others
    valid[::5, 4] = False  # and a knuckle now and then
    points = as_tensor(np.where(valid[..., None], frames, np.nan), dtype, device)
    template, count = estimate_palm_template(points, torch.from_numpy(valid).to(device))
    assert int(count) == F
    truth = as_tensor(palm - palm.mean(0), dtype, device)
    R, _, _ = weighted_kabsch(template, truth, torch.ones(6, dtype=dtype, device=device))
    error = torch.linalg.vector_norm(template @ R.T - truth, dim=-1)
    assert float(error.max()) < 0.002
    # a point seen in fewer than min_frames frames gives no template
    sparse = valid.copy()
    sparse[4:, 0] = False
    none, _ = estimate_palm_template(points, torch.from_numpy(sparse).to(device), min_frames=5)
    assert bool(torch.isnan(none).all())


@pytest.mark.parametrize("shift_m", [0.0, 0.005, -0.005, 0.02, -0.02, 0.0049])
def test_palmar_sign_from_block_counts_is_the_median_decision(dtype, device, shift_m):
    """palmar_counts summed over blocks of palmar_offsets decide as palmar_sign's median does,
    with offsets on the threshold, an even number of them and a hand never seen."""
    from handtraj.kernels.palm import palmar_counts, palmar_offsets, palmar_sign_from_counts

    rng = np.random.default_rng(11)
    F = 50
    points = np.stack([right_hand(rng.uniform(-20, 40)) for _ in range(2 * F)]).reshape(2, F, 21, 3)
    points[..., 6:, 1] += rng.normal(0, 0.002, points[..., 6:, 1].shape)
    points = as_tensor(points, dtype, device)
    # move every flexing joint to the plane's side so the median lands on the threshold
    offsets = palmar_offsets(points, torch.ones(points.shape[:-1], dtype=torch.bool, device=device))
    normal_shift = shift_m - torch.nanmedian(offsets.flatten(-2), -1).values
    points[..., 6:, 1] += normal_shift[:, None, None].to(dtype)
    valid = torch.from_numpy(rng.random((2, F, 21)) > 0.1).to(device)
    valid[0, :, 6] = False  # an odd count of offsets for one hand
    default = torch.tensor(PALMAR_SIGN, dtype=dtype, device=device)
    for v in (valid, torch.zeros_like(valid)):
        expected = palmar_sign(points, v, default)
        counts = sum(palmar_counts(palmar_offsets(points[:, s:s + 7], v[:, s:s + 7])) for s in range(0, F, 7))
        assert torch.equal(palmar_sign_from_counts(counts, default, dtype), expected)
    with pytest.raises(ValueError, match="min_offset_m"):
        palmar_counts(offsets, 0.0)
