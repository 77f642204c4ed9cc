"""ITP kernels (thesis 4.3.1): batched sweep/exact against the loop reference, synthetic hands with
known joints and occlusions, fallbacks, bone-length estimation, and the hand-model tensors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from handtraj.kernels.camera import PinholeCamera, project
from handtraj.kernels.hand_model import CHAIN_POSITION, FINGER_CHAINS, PARENT
from handtraj.kernels.itp import (
    SOURCE_CLOSEST_POINT,
    SOURCE_CONSTRAINED,
    SOURCE_FUSED,
    SOURCE_MEASURED,
    SOURCE_MISSING,
    SOURCE_NO_ANGLE,
    SOURCE_WRIST_FROM_PALM,
    bone_length_samples,
    bone_vectors,
    estimate_bone_lengths,
    estimate_hand_scale,
    joint_angle,
    lift_hands,
    robust_bone_lengths,
)
from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.hand import (
    angle_limits_tensor,
    bone_lengths_tensor,
    fill_short_gaps,
    surface_offsets_tensor,
)
from .itp_reference import reference_exact, reference_sweep, rotation_matrix, synthetic_hand

CAMERA = PinholeCamera.thesis_kinect_v2()
CAMERA_TUPLE = (CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy)
DEFAULT = load_processing_config()
THESIS = load_processing_config(preset="thesis_grasp")
LENGTHS = bone_lengths_tensor(DEFAULT.hand).numpy()
MARGIN = math.radians(5.0)
#: the two outer joints of every finger: DIP and tip (thumb IP and tip), whose angle test is the
#: thesis' straight-finger range
OCCLUDED = [j for j in range(1, 21) if CHAIN_POSITION[j] >= 2]


# ---------------------------------------------------------------------------- scenes
def occluded_hands(count, seed):
    """Hands in the thesis grasp (MCP flexed, PIP/DIP straight), and the depth of every DIP and
    fingertip replaced by a surface 8 cm nearer (the leather covering the fingers).

    The palm is tilted 35-57 degrees about the camera's x axis so no outer bone is near-perpendicular
    to its viewing ray: the second root of every DIP/tip then bends by more than the thesis'
    10 + 5 degrees, i.e. the constraints determine every occluded joint
    (``test_scene_is_determinate``); the other joints are visible and decided by their depth.
    """
    rng = np.random.default_rng(seed)
    hands = []
    for _ in range(count):
        flexion = [[rng.uniform(10, 60), 0.0, 0.0] for _ in range(5)]
        palm = rotation_matrix([0, 0, 1], rng.uniform(-0.5, 0.5)) @ rotation_matrix([1, 0, 0], rng.uniform(-1.0, -0.6))
        hands.append(synthetic_hand(rng, LENGTHS, flexion, palm_rotation=palm))
    truth = np.stack(hands)
    measured = truth[..., 2].copy()
    measured[:, OCCLUDED] -= 0.08
    return truth, measured


def as_inputs(truth, measured, dtype=torch.float64, device="cpu"):
    points = torch.tensor(truth, dtype=dtype, device=device)
    uv = project(points, CAMERA)
    depth = torch.tensor(measured, dtype=dtype, device=device)
    return points, uv, depth, torch.ones_like(depth)


def lift(uv, depth, confidence, mode, config=THESIS, **kwargs):
    limits = angle_limits_tensor(config.hand, dtype=uv.dtype, device=uv.device)
    lengths = torch.as_tensor(LENGTHS, dtype=uv.dtype, device=uv.device)
    return lift_hands(uv, depth, confidence, CAMERA, lengths, limits, mode=mode, angle_margin_rad=MARGIN, **kwargs)


def random_hands(seed, count=24):
    """Loosely hand-like inputs for the reference comparisons: real hand shapes plus pixel noise
    (constraints no longer exactly satisfiable), random occlusions, missing depths, low confidence."""
    rng = np.random.default_rng(seed)
    uv, depth, confidence = [], [], []
    for _ in range(count):
        flexion = [[rng.uniform(0, 70), rng.uniform(0, 90), rng.uniform(0, 60)] for _ in range(5)]
        truth = synthetic_hand(rng, LENGTHS * rng.uniform(0.9, 1.1), flexion)
        pixels = project(torch.tensor(truth), CAMERA).numpy() + rng.normal(0, 1.5, (21, 2))
        z = truth[:, 2] + rng.normal(0, 0.004, 21)
        z[rng.random(21) < 0.3] -= rng.uniform(0.02, 0.2)  # occluded: a nearer surface
        z[rng.random(21) < 0.1] = np.nan  # no depth
        c = rng.uniform(0.2, 1.0, 21)
        c[rng.random(21) < 0.05] = 0.05  # below min_confidence
        uv.append(pixels)
        depth.append(z)
        confidence.append(c)
    return np.stack(uv), np.stack(depth), np.stack(confidence)


def same_points(a, b, atol):
    a, b = np.asarray(a), np.asarray(b)
    return np.array_equal(np.isnan(a), np.isnan(b)) and np.allclose(np.nan_to_num(a), np.nan_to_num(b), atol=atol, rtol=0)


# ---------------------------------------------------------------------------- against the reference
@pytest.mark.parametrize("fuse", [True, False], ids=["fused", "thesis"])
@pytest.mark.parametrize("config", [DEFAULT, THESIS], ids=["anatomical", "thesis_grasp"])
def test_sweep_matches_loop_reference(fuse, config):
    uv, depth, confidence = random_hands(seed=7)
    limits = angle_limits_tensor(config.hand).numpy()
    result = lift(torch.tensor(uv), torch.tensor(depth), torch.tensor(confidence), "sweep", config, fuse_measured=fuse)
    for hand in range(len(uv)):
        points, source, index = reference_sweep(
            uv[hand].tolist(), depth[hand].tolist(), confidence[hand].tolist(), CAMERA_TUPLE,
            LENGTHS.tolist(), limits.tolist(), step=0.005, margin=MARGIN, agreement=0.015, fuse=fuse,
        )
        # candidates are 5 mm apart: agreement to 1e-9 m means the same candidate was selected
        assert same_points(result.points[hand].numpy(), points, 1e-9), f"hand {hand}"
        assert result.source[hand].tolist() == source, f"hand {hand}"
    # the scenes exercise every rule of the sweep
    codes = set(result.source.flatten().tolist())
    assert {SOURCE_MISSING, SOURCE_MEASURED, SOURCE_CONSTRAINED, SOURCE_WRIST_FROM_PALM} <= codes
    assert (SOURCE_FUSED in codes) == fuse


@pytest.mark.parametrize("config", [DEFAULT, THESIS], ids=["anatomical", "thesis_grasp"])
def test_exact_matches_loop_reference(config):
    uv, depth, confidence = random_hands(seed=11)
    limits = angle_limits_tensor(config.hand).numpy()
    result = lift(torch.tensor(uv), torch.tensor(depth), torch.tensor(confidence), "exact", config)
    for hand in range(len(uv)):
        points, source = reference_exact(
            uv[hand].tolist(), depth[hand].tolist(), confidence[hand].tolist(), CAMERA_TUPLE,
            LENGTHS.tolist(), limits.tolist(), margin=MARGIN, agreement=0.015,
        )
        assert same_points(result.points[hand].numpy(), points, 1e-9), f"hand {hand}"
        assert result.source[hand].tolist() == source, f"hand {hand}"
    assert {SOURCE_FUSED, SOURCE_CONSTRAINED, SOURCE_NO_ANGLE, SOURCE_CLOSEST_POINT, SOURCE_WRIST_FROM_PALM} <= set(
        result.source.flatten().tolist())


def test_exact_without_fusion_ignores_finger_depths():
    """``fuse_measured=False`` is the thesis' premise: only the wrist's depth is used."""
    truth, measured = occluded_hands(10, seed=3)
    points, uv, depth, confidence = as_inputs(truth, measured)
    scrambled = depth.clone()
    scrambled[:, 1:] += torch.rand(scrambled[:, 1:].shape, dtype=torch.float64) * 0.3 - 0.15
    a = lift(uv, depth, confidence, "exact", fuse_measured=False)
    b = lift(uv, scrambled, confidence, "exact", fuse_measured=False)
    assert torch.equal(a.points, b.points) and SOURCE_FUSED not in a.source.tolist()


def test_joint_angle_is_eq_4_7():
    a = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64)
    b = torch.tensor([[3.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(joint_angle(a, b), torch.tensor([0.0, math.pi / 4, math.pi], dtype=torch.float64))


# ---------------------------------------------------------------------------- synthetic ground truth
def test_scene_is_determinate():
    """The occlusion scene's second roots all bend by more than the thesis' range + margin."""
    truth, _ = occluded_hands(20, seed=3)
    for hand in truth:
        for joint in OCCLUDED:
            parent, grand = PARENT[joint], PARENT[PARENT[joint]]
            ray = hand[joint] / hand[joint][2]
            a, b = ray @ ray, ray @ hand[parent]
            other = (2 * b / a - hand[joint][2]) * ray  # the roots are symmetric about b / a
            bent = joint_angle(torch.tensor(hand[parent] - hand[grand]), torch.tensor(other - hand[parent]))
            assert bent > math.radians(15)


def test_exact_recovers_occluded_hands(dtype, device):
    truth, measured = occluded_hands(50, seed=3)
    points, uv, depth, confidence = as_inputs(truth, measured, dtype, device)
    result = lift(uv, depth, confidence, "exact")
    assert result.valid.all()
    error = torch.linalg.vector_norm(result.points - points, dim=-1)
    assert error.max() < 1e-4  # every joint, occluded ones included, within 0.1 mm
    assert (result.source[:, OCCLUDED] == SOURCE_CONSTRAINED).all()  # measured depth was rejected
    visible = [j for j in range(1, 21) if j not in OCCLUDED]
    assert (result.source[:, visible] == SOURCE_FUSED).all()


def test_naive_fails_on_occluded_joints(dtype, device):
    truth, measured = occluded_hands(50, seed=3)
    points, uv, depth, confidence = as_inputs(truth, measured, dtype, device)
    error = torch.linalg.vector_norm(lift(uv, depth, confidence, "naive").points - points, dim=-1)
    visible = [j for j in range(21) if j not in OCCLUDED]
    assert error[:, visible].max() < 1e-4
    assert error[:, OCCLUDED].min() > 0.07  # the depth of the occluder, ~8 cm off


STEP = 0.005  #: the thesis' sweep spacing (section 4.3.1: "an increment of 5 mm")


def half_step_bound(ray, parent, root, length, step=STEP):
    """How far in depth the thesis' pick can lie from the root ``root`` of ``|z r - P| = l``.

    The grid point nearest the root is within ``step / 2`` of it; the thesis keeps the candidate
    with the lowest bone-length error, which is that one unless the length ``g(z) = |z r - P|``
    bends: with ``g'`` and ``g''`` at the root, the better of the two bracketing candidates lies
    at most ``step / 2 + g'' step^2 / (4 |g'|)`` from it (second order; 10 % and 1 um of slack for
    the rest). ``g' = r . L / l`` and ``g'' = (|r|^2 - g'^2) / l`` for ``L = z r - P``: a bone
    along the ray adds nothing, a steep one a few tenths of a millimetre. Shapes ``(N, 3)`` and
    ``(N,)``; returns ``(N,)`` metres."""
    link = root[:, None] * ray - parent
    slope = (ray * link).sum(-1) / length
    bend = ((ray * ray).sum(-1) - slope * slope) / length
    return step / 2 + 1.1 * bend * step * step / (4 * slope.abs()) + 1e-6


def on_grid_hands(count, seed, free_position):
    """``occluded_hands`` whose ancestors of chain position ``free_position`` lie exactly on their
    parent's sweep grid ``z_parent - l + k * STEP``: the bones before that position are scaled
    (directions unchanged, k the nearest grid index), so the sweep places them with no error and
    the joints at ``free_position`` are solved from their true parents. A bone nearly along the
    ray has no grid point within 25 % of a hand's length: it keeps its length and the joints after
    it are not ``tested``. Returns ``truth (N, 21, 3)``, ``measured (N, 21)`` (the occluder 8 cm
    in front of DIPs and tips), ``lengths (N, 21)`` and ``tested (N, 21)`` bool."""
    rng = np.random.default_rng(seed)
    hands, lengths, tested = [], [], []
    for _ in range(count):
        flexion = [[rng.uniform(10, 60), 0.0, 0.0] for _ in range(5)]
        palm = rotation_matrix([0, 0, 1], rng.uniform(-0.5, 0.5)) @ rotation_matrix([1, 0, 0], rng.uniform(-1.0, -0.6))
        wrist = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.7, 1.3)])
        plain = synthetic_hand(rng, LENGTHS, flexion, wrist=wrist, palm_rotation=palm)
        scaled, anchored = LENGTHS.copy(), np.zeros(21, dtype=bool)
        anchored[0] = True  # the measured wrist is the truth
        for joint in range(1, 21):  # parents come first
            parent = PARENT[joint]
            if CHAIN_POSITION[joint] < free_position:
                along = (plain[joint, 2] - plain[parent, 2]) / LENGTHS[joint]  # the bone's z direction
                # z_joint - z_parent = l * along = k * STEP - l  ->  l = k * STEP / (1 + along)
                k = max(round(LENGTHS[joint] * (1 + along) / STEP), 1)
                length = k * STEP / (1 + along)
                if abs(math.log(length / LENGTHS[joint])) <= math.log(1.25):
                    scaled[joint], anchored[joint] = length, anchored[parent]
            elif CHAIN_POSITION[joint] == free_position:
                anchored[joint] = anchored[parent]
        hands.append(synthetic_hand(rng, scaled, flexion, wrist=wrist, palm_rotation=palm))
        lengths.append(scaled)
        tested.append(anchored & (np.array(CHAIN_POSITION) == free_position))
    truth = np.stack(hands)
    measured = truth[..., 2].copy()
    measured[:, OCCLUDED] -= 0.08
    return truth, measured, np.stack(lengths), np.stack(tested)


@pytest.mark.parametrize("position", [0, 1, 2, 3], ids=["wrist_link", "pip", "dip", "tip"])
def test_sweep_places_every_joint_within_half_a_step_of_the_truth(position, dtype, device):
    """Thesis 4.3.1 / Figure 46: candidate depths 5 mm apart from ``z1 - l`` to ``z1 + l``, the one
    with the lowest bone-length error that passes the angle test. With exact inputs (true pixels,
    bones and wrist depth; visible joints measured right, DIPs and tips behind an occluder and
    decided by the angle test) each joint solved from its true parent lies within half a step of
    its true depth along its ray (plus the best-length pick's curvature term, ``half_step_bound``).
    The errors are real: the truth is off the grid, up to the half step."""
    truth, measured, lengths, tested = on_grid_hands(100, seed=31, free_position=position)
    tested = torch.as_tensor(tested)
    assert tested.sum() >= 50  # of the 500 joints at this position (fewer where a bone runs along the ray)
    points, uv, depth, confidence = as_inputs(truth, measured, dtype, device)
    limits = angle_limits_tensor(THESIS.hand, dtype=dtype, device=device)
    bones = torch.as_tensor(lengths, dtype=dtype, device=device)
    sweep = lift_hands(uv, depth, confidence, CAMERA, bones, limits, mode="sweep", sweep_step_m=STEP,
                       angle_margin_rad=MARGIN)
    assert sweep.valid.all()
    z, z_true = sweep.points[..., 2].double().cpu(), points[..., 2].double().cpu()
    # the tested joints' parents were placed on their grid points: they are the truth
    parents = torch.tensor([max(p, 0) for p in PARENT])
    parent_error = (z - z_true)[:, parents][tested]
    assert parent_error.abs().max() < (1e-5 if dtype == torch.float32 else 1e-9)
    truth64 = torch.as_tensor(truth)
    hand, joint = tested.nonzero(as_tuple=True)
    parent = parents[joint]
    ray = truth64[hand, joint] / truth64[hand, joint, 2:3]
    bound = half_step_bound(ray, truth64[hand, parent], truth64[hand, joint, 2], torch.as_tensor(lengths)[hand, joint])
    error = (z - z_true)[hand, joint].abs()
    slack = 2e-5 if dtype == torch.float32 else 0.0
    assert (error <= bound + slack).all(), float((error - bound).max())
    assert error.max() > 0.002 and error.mean() > 0.0005  # the truth lies off the grid: the bound is what holds


def test_sweep_is_within_half_a_step_of_the_root_from_its_parent():
    """In a plain chain each sweep step lands within half a step (``half_step_bound``) of the
    exact root from the parent the sweep placed; measured against the truth that is the half step
    plus the parent's own error carried over (the chain's accumulation, next test)."""
    truth, measured = occluded_hands(50, seed=5)
    points, uv, depth, confidence = as_inputs(truth, measured)
    sweep = lift(uv, depth, confidence, "sweep")
    assert sweep.valid.all()
    for joint in range(1, 21):
        parent = sweep.points[:, PARENT[joint]]
        ray = sweep.points[:, joint] / sweep.points[:, joint, 2:3]
        a, b = (ray * ray).sum(-1), (ray * parent).sum(-1)
        c = (parent * parent).sum(-1) - float(LENGTHS[joint]) ** 2
        sq = torch.sqrt(torch.clamp(b * b - a * c, min=0))
        roots = torch.stack(((b - sq) / a, (b + sq) / a), -1)
        # the root on the true branch: the one nearer the truth
        true_branch = torch.gather(roots, -1, (roots - points[:, joint, 2:3]).abs().argmin(-1, keepdim=True))[:, 0]
        length = torch.full_like(true_branch, float(LENGTHS[joint]))
        bound = half_step_bound(ray, parent, true_branch, length)
        assert ((sweep.points[:, joint, 2] - true_branch).abs() <= bound).all(), joint
        # ... and its bone-length error is within half a step's worth (|d length / dz| <= |ray|)
        residual = (torch.linalg.vector_norm(sweep.points[:, joint] - parent, dim=-1) - float(LENGTHS[joint])).abs()
        assert (residual <= 0.0025 * torch.linalg.vector_norm(ray, dim=-1) + 1e-9).all(), joint


def test_thesis_sweep_error_accumulates_along_the_chain():
    """Thesis weakness: the 5 mm sweep's per-step error propagates from joint to joint (a parent
    off by 2.5 mm moves the sphere the child is searched on), so the fingertips end up centimetres
    off while the exact solve is exact on the same data."""
    truth, measured = occluded_hands(50, seed=5)
    points, uv, depth, confidence = as_inputs(truth, measured)
    error = {mode: torch.linalg.vector_norm(lift(uv, depth, confidence, mode).points - points, dim=-1)
             for mode in ("exact", "sweep")}
    tips = [chain[3] for chain in FINGER_CHAINS]
    mcp = [chain[0] for chain in FINGER_CHAINS]
    assert error["exact"].max() < 1e-6
    assert error["sweep"][:, mcp].max() < 0.004
    assert error["sweep"][:, tips].max() > 0.005  # documented: more than one whole step at some tip
    assert error["sweep"][:, tips].mean() > error["sweep"][:, mcp].mean()


def test_exact_is_differentiable():
    truth, measured = occluded_hands(4, seed=2)
    points, uv, depth, confidence = as_inputs(truth, measured)
    depth.requires_grad_(True)
    result = lift(uv, depth, confidence, "exact")
    (grad,) = torch.autograd.grad(result.points[..., 8, 2].sum(), depth)
    assert torch.isfinite(grad).all() and grad[:, 0].abs().min() > 0  # the tip moves with the wrist


# ---------------------------------------------------------------------------- fallbacks
def one_hand():
    truth, measured = occluded_hands(1, seed=9)
    return as_inputs(truth[0], measured[0])


@pytest.mark.parametrize("mode", ["exact", "sweep", "naive"])
def test_low_confidence_joint_and_its_descendants_are_missing(mode):
    points, uv, depth, confidence = one_hand()
    confidence[6] = 0.05  # index PIP below min_confidence
    result = lift(uv, depth, confidence, mode)
    missing = [6, 7, 8] if mode != "naive" else [6]
    assert not result.valid[missing].any()
    assert torch.isnan(result.points[missing]).all()
    assert (result.source[missing] == SOURCE_MISSING).all()
    others = [j for j in range(21) if j not in missing]
    assert result.valid[others].all()


def test_missing_pixel_is_missing():
    points, uv, depth, confidence = one_hand()
    uv[12] = float("nan")
    result = lift(uv, depth, confidence, "exact")
    assert not result.valid[12] and result.valid[11]


@pytest.mark.parametrize("mode", ["exact", "sweep"])
def test_wrist_without_depth_recovered_from_palm(mode):
    points, uv, depth, confidence = one_hand()
    depth[0] = float("nan")
    result = lift(uv, depth, confidence, mode)
    assert result.source[0] == SOURCE_WRIST_FROM_PALM
    assert result.valid.all()
    # four measured MCPs at their bone lengths pin the wrist on its ray
    assert torch.linalg.vector_norm(result.points[0] - points[0]) < 1e-6
    depth[[5, 9]] = float("nan")
    assert torch.linalg.vector_norm(lift(uv, depth, confidence, mode).points[0] - points[0]) < 1e-6  # two suffice


def test_hand_without_wrist_depth_or_palm_is_missing():
    points, uv, depth, confidence = one_hand()
    depth[[0, 5, 9, 13]] = float("nan")  # one MCP depth left: not enough
    result = lift(uv, depth, confidence, "exact")
    assert not result.valid.any() and torch.isnan(result.points).all()
    assert (result.source == SOURCE_MISSING).all()


def test_low_confidence_wrist_makes_the_hand_missing():
    points, uv, depth, confidence = one_hand()
    confidence[0] = 0.0
    assert not lift(uv, depth, confidence, "exact").valid.any()


def test_ray_missing_the_sphere_takes_the_closest_point():
    points, uv, depth, confidence = one_hand()
    lengths = torch.as_tensor(LENGTHS).clone()
    lengths[5] = 0.01  # no point on the index MCP ray is 1 cm from the wrist
    limits = angle_limits_tensor(THESIS.hand)
    result = lift_hands(uv, depth, confidence, CAMERA, lengths, limits, mode="exact")
    assert result.source[5] == SOURCE_CLOSEST_POINT and result.valid[5]
    wrist, point = result.points[0], result.points[5]
    ray = point / point[2]
    assert abs(float(torch.dot(point - wrist, ray))) < 1e-9  # perpendicular foot of the wrist on the ray


@pytest.mark.parametrize("mode", ["exact", "sweep"])
def test_no_candidate_passing_the_angle_test_is_flagged(mode):
    points, uv, depth, confidence = one_hand()
    limits = angle_limits_tensor(THESIS.hand).clone()
    limits[7] = torch.tensor([3.0, 3.1], dtype=torch.float64)  # an impossible DIP range
    lengths = torch.as_tensor(LENGTHS)
    result = lift_hands(uv, depth, confidence, CAMERA, lengths, limits, mode=mode)
    assert result.source[7] == SOURCE_NO_ANGLE and result.valid[7]
    # the fallback still honours the bone length
    assert abs(float(torch.linalg.vector_norm(result.points[7] - result.points[6])) - LENGTHS[7]) < 0.003


def test_bad_inputs_raise():
    points, uv, depth, confidence = one_hand()
    lengths, limits = torch.as_tensor(LENGTHS), angle_limits_tensor(THESIS.hand)
    with pytest.raises(ValueError, match="mode"):
        lift_hands(uv, depth, confidence, CAMERA, lengths, limits, mode="magic")
    with pytest.raises(ValueError, match=r"\(\*, 21, 2\)"):
        lift_hands(uv[:20], depth, confidence, CAMERA, lengths, limits)
    with pytest.raises(ValueError, match="measured_depth"):
        lift_hands(uv, depth[:20], confidence, CAMERA, lengths, limits)
    with pytest.raises(ValueError, match="angle_limits"):
        lift_hands(uv, depth, confidence, CAMERA, lengths, limits[:20])
    broken = lengths.clone()
    broken[7] = float("nan")
    with pytest.raises(ValueError, match="bone_lengths"):
        lift_hands(uv, depth, confidence, CAMERA, broken, limits)


# ---------------------------------------------------------------------------- shapes, dtypes
@settings(max_examples=15, deadline=None, derandomize=True)
@given(
    shape=st.lists(st.integers(1, 3), min_size=0, max_size=3).map(tuple),
    seed=st.integers(0, 2**16),
    mode=st.sampled_from(["exact", "sweep", "naive"]),
    fx=st.floats(250, 600),
    cx=st.floats(200, 310),
)
def test_property_batch_shapes_broadcast_like_single_hands(shape, seed, mode, fx, cx):
    """Any leading shape gives the same answer as lifting each hand alone, on random cameras."""
    camera = PinholeCamera(fx=fx, fy=fx * 1.01, cx=cx, cy=cx * 0.8, width=512, height=424)
    count = int(np.prod(shape)) if shape else 1
    uv, depth, confidence = random_hands(seed, count)
    uv = torch.as_tensor(uv)
    lengths = torch.as_tensor(LENGTHS) * torch.as_tensor(np.random.default_rng(seed).uniform(0.9, 1.1, (count, 1)))
    limits = angle_limits_tensor(DEFAULT.hand)
    kwargs = dict(mode=mode, angle_margin_rad=MARGIN)
    batched = lift_hands(uv.reshape(*shape, 21, 2), torch.as_tensor(depth).reshape(*shape, 21),
                         torch.as_tensor(confidence).reshape(*shape, 21), camera, lengths.reshape(*shape, 21), limits, **kwargs)
    assert batched.points.shape == (*shape, 21, 3) and batched.source.dtype == torch.int8
    for i in range(count):
        single = lift_hands(uv[i], torch.as_tensor(depth[i]), torch.as_tensor(confidence[i]), camera, lengths[i], limits, **kwargs)
        assert same_points(batched.points.reshape(count, 21, 3)[i].numpy(), single.points.numpy(), 1e-12)
        assert torch.equal(batched.source.reshape(count, 21)[i], single.source)


@settings(max_examples=10, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**16), tilt=st.floats(-1.0, -0.6), mode=st.sampled_from(["exact", "sweep"]))
def test_property_float32_agrees_with_float64(seed, tilt, mode):
    rng = np.random.default_rng(seed)
    flexion = [[rng.uniform(10, 60), 0.0, 0.0] for _ in range(5)]
    truth = synthetic_hand(rng, LENGTHS, flexion, palm_rotation=rotation_matrix([1, 0, 0], tilt))
    measured = truth[:, 2].copy()
    measured[OCCLUDED] -= 0.08
    results = [lift(*as_inputs(truth, measured, dtype)[1:], mode) for dtype in (torch.float32, torch.float64)]
    assert torch.equal(results[0].source, results[1].source)
    # sweep: float32 rounding of a candidate's length error can pick the neighbouring candidate
    tolerance = 2e-4 if mode == "exact" else 0.0051 * 4
    assert torch.allclose(results[0].points.double(), results[1].points, atol=tolerance, rtol=0, equal_nan=True)


# ---------------------------------------------------------------------------- bone lengths
def test_estimate_bone_lengths_is_robust_to_occluded_samples():
    rng = np.random.default_rng(4)
    person = LENGTHS * 1.07  # a bigger hand than the model
    hands = np.stack([synthetic_hand(rng, person, [[rng.uniform(0, 60)] * 3] * 5) for _ in range(200)])
    noisy = hands + rng.normal(0, 0.001, hands.shape)
    valid = rng.random((200, 21)) > 0.1
    occluded = rng.random((200, 21)) < 0.2  # measured on a nearer surface: wrong bone lengths
    noisy[occluded] *= (1 - 0.08 / noisy[occluded][:, 2:3])
    lengths, counts = estimate_bone_lengths(torch.tensor(noisy), torch.tensor(valid), prior=torch.as_tensor(LENGTHS))
    assert torch.isnan(lengths[0]) and counts[0] == 0
    assert (counts[1:] >= 50).all()
    assert torch.allclose(lengths[1:], torch.tensor(person[1:]), atol=0.002)


def test_estimate_bone_lengths_needs_enough_samples():
    hands = torch.tensor(np.stack([synthetic_hand(np.random.default_rng(i), LENGTHS, [[0, 0, 0]] * 5) for i in range(5)]))
    lengths, counts = estimate_bone_lengths(hands, torch.ones(5, 21, dtype=torch.bool), min_samples=10)
    assert torch.isnan(lengths).all() and (counts[1:] == 5).all()


def _nanmedian_bone_lengths(points, valid, prior, mad_threshold=3.0, min_rejection_m=0.002, min_samples=10):
    """The robust step written as whole-array ``nanmedian`` over (N, 21) (the reference)."""
    samples = bone_length_samples(points, valid, prior=prior)
    lengths = torch.linalg.vector_norm(bone_vectors(points.reshape(-1, 21, 3)), dim=-1)
    median = torch.nanmedian(samples, dim=0).values
    spread = 1.4826 * torch.nanmedian((samples - median).abs(), dim=0).values
    inlier = torch.isfinite(samples) & ((samples - median).abs() <= torch.clamp(mad_threshold * spread, min=min_rejection_m))
    counts = inlier.sum(0)
    robust = torch.nanmedian(torch.where(inlier, lengths, float("nan")), dim=0).values
    robust = torch.where(counts >= min_samples, robust, float("nan"))
    robust[0] = float("nan")
    return robust, counts


def test_bone_lengths_gathered_block_by_block_are_the_whole_estimate(dtype, device):
    rng = np.random.default_rng(7)
    hands = np.stack([synthetic_hand(rng, LENGTHS * 1.05, [[rng.uniform(0, 60)] * 3] * 5) for _ in range(301)])
    noisy = hands + rng.normal(0, 0.003, hands.shape)
    points = torch.tensor(noisy, dtype=dtype, device=device).reshape(301, 1, 21, 3)
    valid = torch.tensor(rng.random((301, 1, 21)) > 0.2, device=device)
    prior = torch.as_tensor(LENGTHS, dtype=dtype, device=device)
    whole = estimate_bone_lengths(points, valid, prior=prior)
    columns = [[] for _ in range(21)]
    for start in range(0, 301, 37):  # blocks of frames, only each bone's plausible samples kept
        samples = bone_length_samples(points[start:start + 37], valid[start:start + 37], prior=prior)
        for j in range(21):
            columns[j].append(samples[:, j][torch.isfinite(samples[:, j])])
    blocks = robust_bone_lengths([torch.cat(c) for c in columns])
    reference = _nanmedian_bone_lengths(points, valid, prior)
    for got in (blocks, reference):
        torch.testing.assert_close(got[0], whole[0], rtol=0, atol=0, equal_nan=True)
        assert torch.equal(got[1], whole[1])
    assert bool((whole[1][1:] >= 10).all())


# ---------------------------------------------------------------------------- hand model tensors
def test_hand_tensors_follow_the_bone_and_angle_conventions():
    lengths = bone_lengths_tensor(DEFAULT.hand)
    assert torch.isnan(lengths[0])
    assert lengths[5] == DEFAULT.hand.bone_lengths_m["index"][0] and lengths[8] == DEFAULT.hand.bone_lengths_m["index"][3]
    limits = angle_limits_tensor(THESIS.hand, margin_deg=5.0)
    first_links = [0] + [chain[0] for chain in FINGER_CHAINS]
    assert torch.isnan(limits[first_links]).all()
    # the angle at the MCP (tested when placing the PIP) is the thesis' 0..90, plus the margin
    assert torch.allclose(limits[6], torch.tensor([math.radians(-5), math.radians(95)], dtype=torch.float64))
    assert torch.allclose(limits[7], torch.tensor([math.radians(-15), math.radians(15)], dtype=torch.float64))
    offsets = surface_offsets_tensor(DEFAULT.depth)
    mcp = [5, 9, 13, 17]
    fingers = [j for j in range(1, 21) if j not in mcp]
    assert offsets[0] == DEFAULT.depth.surface_offset_wrist_m
    assert (offsets[mcp] == DEFAULT.depth.surface_offset_mcp_m).all()
    assert (offsets[fingers] == DEFAULT.depth.surface_offset_finger_m).all()


def test_default_bone_lengths_match_a_real_hand_length():
    """Wrist to middle fingertip along a straight finger is the hand length the source states."""
    lengths = DEFAULT.hand.bone_lengths_m
    assert abs(sum(lengths["middle"]) - 0.19) < 0.002
    assert "Buchholz" in DEFAULT.hand.source


def test_itp_lift_uses_the_config_and_person_lengths():
    from handtraj.tensorpipe.process.lifting import itp_lift

    truth, measured = occluded_hands(3, seed=3)
    points, uv, depth, confidence = as_inputs(truth, measured)
    assert THESIS.lifting.method == "itp-sweep"
    assert itp_lift(uv, depth, confidence, CAMERA, THESIS, "itp-sweep").source.max() == SOURCE_FUSED  # no closest point
    result = itp_lift(uv, depth, confidence, CAMERA, THESIS, "itp")
    assert torch.linalg.vector_norm(result.points - points, dim=-1).max() < 1e-6
    person = torch.full((21,), float("nan"), dtype=torch.float64)
    person[8] = LENGTHS[8] * 1.5  # one measured bone replaces the model's, NaN keeps the model
    longer = itp_lift(uv, depth, confidence, CAMERA, THESIS, "itp", bone_lengths=person)
    assert torch.allclose(longer.points[:, :8], result.points[:, :8])
    assert not torch.allclose(longer.points[:, 8], result.points[:, 8])
    assert itp_lift(uv, depth, confidence, CAMERA, THESIS, "naive").source.max() == SOURCE_MEASURED


# ---------------------------------------------------------------------------- exact-mode evidence (pipeline defaults)
def test_hand_scale_recovers_the_person_where_per_bone_estimates_are_biased():
    """Known truth: a hand 8 % larger than the model with 5 % per-bone deviations, measured with
    the ToF camera's bias (occluded ends and knuckles seen in front of the joint). The single
    scale factor is within 2 % of the truth; the per-bone medians are off by much more."""
    rng = np.random.default_rng(8)
    person = LENGTHS * 1.08 * rng.normal(1.0, 0.05, 21)
    person[0] = np.nan
    hands = np.stack([synthetic_hand(rng, np.nan_to_num(person), [[rng.uniform(0, 60), rng.uniform(0, 40), 0.0]] * 5)
                      for _ in range(300)])
    measured = hands + rng.normal(0, 0.002, hands.shape)
    # surface depths: every MCP 2 cm in front (palm thickness), one finger mostly occluded by 4-8 cm
    in_front = np.zeros((300, 21))
    in_front[:, [5, 9, 13]] = 0.02
    in_front[:, [6, 7, 8]] = np.where(rng.random((300, 3)) < 0.7, rng.uniform(0.04, 0.08, (300, 3)), 0.0)
    measured *= (1 - in_front / measured[..., 2])[..., None]
    lengths, counts = estimate_bone_lengths(torch.tensor(measured), torch.ones(300, 21, dtype=torch.bool),
                                            prior=torch.as_tensor(LENGTHS))
    scale, used = estimate_hand_scale(lengths, counts, torch.as_tensor(LENGTHS))
    assert used[1:].sum() >= 6 and not used[0] and not used[torch.as_tensor(LENGTHS) < 0.04].any()
    assert abs(float(scale) / 1.08 - 1) < 0.02
    per_bone_error = (lengths[1:] / torch.as_tensor(person[1:]) - 1).abs()
    scaled_error = (scale * torch.as_tensor(LENGTHS[1:]) / torch.as_tensor(person[1:]) - 1).abs()
    assert float(per_bone_error.max()) > 0.1  # biased bones: a per-bone model inherits the bias
    assert float(scaled_error.max()) < 0.15 and float(scaled_error.mean()) < 0.06  # the person's own spread


def test_hand_scale_without_evidence_is_one_and_is_clamped():
    prior = torch.as_tensor(LENGTHS)
    nothing = torch.full((21,), float("nan"), dtype=torch.float64)
    scale, used = estimate_hand_scale(nothing, torch.zeros(21, dtype=torch.int64), prior)
    assert float(scale) == 1.0 and not used.any()
    huge = prior * 3
    scale, _ = estimate_hand_scale(huge, torch.full((21,), 50), prior)
    assert float(scale) == 1.25


def visible_hands(count, seed):
    truth, _ = occluded_hands(count, seed)
    return truth, truth[..., 2].copy()


def test_fill_short_gaps_interpolates_only_short_gaps(dtype, device):
    F = 12
    t = torch.arange(F, dtype=torch.float64) / 15.0
    keypoints = torch.zeros(F, 2, 21, 3, dtype=dtype, device=device)
    keypoints[..., 0] = 100 + 30 * t.to(dtype).to(device)[:, None, None]  # moving right at 30 px/s
    keypoints[..., 1] = 200.0
    keypoints[..., 2] = 0.8
    keypoints[3:5, 0, 7] = float("nan")  # 2 frames: filled (detections 3/15 s apart)
    keypoints[6:10, 0, 8, 2] = 0.0  # 4 frames: left alone
    keypoints[0, 1, 2, :2] = float("nan")  # the first frame: nothing to interpolate from
    keypoints[5, 1] = float("nan")  # the whole hand dropped: the trajectory stage's gap
    filled, was = fill_short_gaps(keypoints, t, 0.21, 0.5, 0.1)
    assert was[3:5, 0, 7].all() and was.sum() == 2
    expected = 100 + 30 * t[3:5].to(dtype).to(device)
    assert torch.allclose(filled[3:5, 0, 7, 0], expected, atol=1e-4) and (filled[3:5, 0, 7, 2] == 0.4).all()
    assert torch.isnan(filled[5, 1]).all() and (filled[6:10, 0, 8, 2] == 0).all()
    untouched, none = fill_short_gaps(keypoints, t, 0.0, 0.5, 0.1)
    assert not none.any() and untouched is keypoints



@pytest.mark.parametrize("distortion", [(0.0,) * 5, (0.05, -0.01, 0.001, 0.0, 0.0)], ids=["pinhole", "distorted"])
def test_keypoint_major_rays_are_pixel_rays(distortion, dtype, device):
    """The chain walk's rays (computed keypoint-major, kornia's formula without distortion) are
    kernels.camera.pixel_rays bit for bit, a missing keypoint's through pixel (0, 0)."""
    from handtraj.kernels.camera import pixel_rays
    from handtraj.kernels.itp import _keypoint_major_rays

    camera = PinholeCamera(fx=364.26, fy=365.1, cx=255.89, cy=201.82, width=512, height=424, distortion=distortion)
    generator = torch.Generator().manual_seed(0)
    uv = (torch.rand(50, 2, 21, 2, generator=generator, dtype=torch.float64) * 500).to(device=device, dtype=dtype)
    present = torch.rand(50, 2, 21, generator=generator).to(device) > 0.2
    uv[~present] = float("nan")
    major = lambda x: x.reshape(-1, 21).t().contiguous()  # noqa: E731
    rx, ry = _keypoint_major_rays(uv, present, camera, major)
    rays = pixel_rays(torch.where(present.unsqueeze(-1), uv, torch.zeros_like(uv)), camera)
    assert torch.equal(rx, major(rays[..., 0])) and torch.equal(ry, major(rays[..., 1]))
