"""The hand-model fit (kernels/handfit.py) on exact synthetic hands with a known optimum."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from handtraj.kernels.camera import PinholeCamera, pixel_rays, project
from handtraj.kernels.handfit import (
    ANGLE_JOINTS,
    EDGES,
    EVIDENCE_MEASURED,
    EVIDENCE_OCCLUDED,
    EVIDENCE_UNMEASURED,
    NUM_EDGES,
    FitWeights,
    acceleration_energy,
    angle_energy,
    depth_energy,
    edge_energy,
    edge_lengths_from_bones,
    fit_hands,
    joint_angles,
    length_prior_energy,
    palm_flatness_energy,
    reprojection_energy,
    table_palm_spans,
)
from handtraj.kernels.handfit import (
    PER_FRAME_FIELDS,
    _energy,
    _far_wrist_depth,
    _frame_energy,
    _motion_acceleration,
    _points,
    _Problem,
    _summarise,
    _Summary,
)
from handtraj.kernels.hand_model import NUM_KEYPOINTS, PARENT
from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.hand import angle_limits_tensor, bone_lengths_tensor

from .itp_reference import rotation_matrix, synthetic_hand

CAMERA = PinholeCamera.thesis_kinect_v2()
CONFIG = load_processing_config()
TABLE = bone_lengths_tensor(CONFIG.hand).numpy()
FLEXION = [[20, 25, 15], [30, 35, 20], [25, 30, 15], [20, 30, 20], [15, 25, 10]]
#: exact inputs: the fit is told the noise and the skin-offset model's error are tiny
EXACT = FitWeights(pixel_sigma_px=0.3, depth_sigma_m=0.003, offset_sigma_m=0.0005, bone_sigma_m=0.001, iterations=150)


def edges_of(bones: np.ndarray) -> torch.Tensor:
    lengths = torch.as_tensor(bones, dtype=torch.float64)
    return edge_lengths_from_bones(lengths, table_palm_spans(lengths))


def moving_hand(bones: np.ndarray, frames: int, seed: int = 0, tilt: float = 0.2, distance: float = 0.9) -> np.ndarray:
    """``(F, 21, 3)`` one hand drifting and turning slowly in front of the camera (15 frames/s),
    its palm tilted by ``tilt`` rad about the camera's x axis, the wrist ``distance`` m away."""
    rng = np.random.default_rng(seed)
    base = rotation_matrix([0, 0, 1], 0.3) @ rotation_matrix([1, 0, 0], tilt)
    out = []
    for f in range(frames):
        turn = rotation_matrix([0, 1, 0], 0.15 * math.sin(f / 6)) @ base
        wrist = np.array([0.05 * math.sin(f / 9), 0.03 * math.cos(f / 7), distance + 0.03 * math.sin(f / 11)])
        out.append(synthetic_hand(rng, bones, FLEXION, wrist=wrist, palm_rotation=turn))
    return np.stack(out)


def pointing_hand(bones: np.ndarray, frames: int, seed: int = 0) -> np.ndarray:
    """``(F, 21, 3)`` :func:`moving_hand` with its fingers pointing at the camera: the wrist ~7 cm
    behind the knuckles, the finger tips ~10 cm in front of them (a hand held out to the camera)."""
    return moving_hand(bones, frames, seed, tilt=-1.0, distance=1.0)


def observations(points: np.ndarray, dtype=torch.float64, device="cpu"):
    """Exact 2D and joint-centre depth of ``(F, 21, 3)`` joints as ``(F, 1, 21, ...)`` inputs."""
    p = torch.as_tensor(points, dtype=dtype, device=device).unsqueeze(1)
    uv = project(p, CAMERA)
    return uv, torch.ones(p.shape[:-1], dtype=dtype, device=device), p[..., 2].clone()


def run_fit(uv, confidence, depth, frames, weights=EXACT, lengths=None, prior=None):
    t = torch.arange(frames, dtype=torch.float64, device=uv.device) / 15.0
    prior = edges_of(TABLE) if prior is None else prior
    limits = angle_limits_tensor(CONFIG.hand, 5.0)
    # the synthetic hands of itp_reference are right hands
    return fit_hands(uv, confidence, depth, t, CAMERA, prior.to(uv), limits.to(uv), weights,
                     lengths=None if lengths is None else lengths.to(uv), handedness=torch.ones(1))


# ---------------------------------------------------------------------------- energy terms
def test_edges_are_the_bones_then_the_palm_spans():
    assert len(EDGES) == NUM_EDGES == 24
    assert EDGES[:20] == tuple((PARENT[j], j) for j in range(1, 21))
    assert all(PARENT[PARENT[j]] >= 0 for j in ANGLE_JOINTS) and 5 not in ANGLE_JOINTS


def test_table_palm_spans_are_the_knuckle_spacing():
    spans = table_palm_spans(torch.as_tensor(TABLE))
    # index-middle about 21 mm, middle-ring 18 mm, ring-little 16 mm apart across the hand
    assert torch.allclose(spans[:3], torch.tensor([0.021, 0.018, 0.016], dtype=spans.dtype), atol=0.006)


def test_gradients_of_every_energy_term():
    torch.manual_seed(0)
    d = dict(dtype=torch.float64)
    points = (torch.randn(3, 21, 3, **d) * 0.03 + torch.tensor([0, 0, 0.9], **d)).requires_grad_()
    rays = torch.randn(3, 21, 2, **d).requires_grad_()
    observed = torch.randn(3, 21, 2, **d)
    weight = torch.rand(3, 21, **d)
    z = (0.9 + 0.02 * torch.randn(3, 21, **d)).requires_grad_()
    measured = 0.9 + 0.02 * torch.randn(3, 21, **d)
    has = torch.rand(3, 21) > 0.3
    lengths = (0.03 + 0.01 * torch.rand(3, NUM_EDGES, **d)).requires_grad_()
    log_lengths = torch.log(0.03 + 0.01 * torch.rand(2, NUM_EDGES, **d)).requires_grad_()
    log_scale = (0.1 * torch.randn(2, **d)).requires_grad_()
    log_prior = torch.log(torch.full((NUM_EDGES,), 0.035, **d))
    limits = angle_limits_tensor(CONFIG.hand, 0.0)
    t = torch.tensor([0.0, 0.07, 0.13], **d)
    active = torch.ones(3, 1, dtype=torch.bool)
    checks = [
        (lambda r: reprojection_energy(r, observed, weight, 2.0), (rays,)),
        (lambda zz: depth_energy(zz, measured, has, 0.01, 3.0, 5.0), (z,)),
        (lambda p, l: edge_energy(p, l, 0.004), (points, lengths)),
        (lambda ll, ls: length_prior_energy(ll, log_prior, ls, 0.15, 0.15), (log_lengths, log_scale)),
        (lambda p: angle_energy(p, limits, 0.05), (points,)),
        (lambda p: acceleration_energy(p.unsqueeze(1), t, active, 5.0), (points,)),
        (lambda p: palm_flatness_energy(p, 0.006), (points,)),
    ]
    for function, inputs in checks:
        assert torch.autograd.gradcheck(function, inputs, eps=1e-7, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_motion_prior_scale_is_the_detections_acceleration_less_their_noise(dtype):
    """A hand oscillating at 4 Hz (RMS acceleration known) seen with white 2D noise of known sigma:
    the scale comes out at the motion's RMS acceleration, and a still hand keeps the configured floor."""
    rng = np.random.default_rng(3)
    frames, rate, depth, focal = 150, 15.0, 1.2, float(CAMERA.fx)
    t = np.arange(frames) / rate
    amplitude_m = np.array([0.04, 0.0])  # hand 0 oscillates, hand 1 holds still
    x_m = amplitude_m[None, :, None] * np.sin(2 * np.pi * 4.0 * t)[:, None, None] + 0.01 * rng.random((1, 2, 21))
    sigma_px = 4.0  # the noise's share is then large: left in, the still hand would read ~12 m/s^2
    u = np.stack([x_m / depth * focal, np.zeros_like(x_m)], -1) + rng.normal(0, sigma_px, (frames, 2, 21, 2))
    points = np.concatenate([np.zeros((frames, 2, 21, 2)), np.full((frames, 2, 21, 1), depth)], -1)
    d = dict(dtype=dtype)
    problem = _Problem(torch.tensor(u, **d), torch.ones(frames, 2, 21, **d), torch.zeros(frames, 2, 21, **d),
                       torch.zeros(frames, 2, 21, dtype=torch.bool), torch.tensor(t, dtype=torch.float64),
                       torch.ones(frames, 2, dtype=torch.bool), torch.tensor([focal, focal], **d), depth / focal,
                       torch.zeros(21, 2, **d), torch.zeros(NUM_EDGES, **d), None)
    scale = _motion_acceleration(problem, torch.tensor(points, **d), torch.tensor([sigma_px, sigma_px]), 5.0)
    # the sampled motion's own second differences (15 Hz samples of a 4 Hz sine), in 3D as the
    # estimator takes it (the depth axis moving like one image axis)
    sampled = (x_m[2:, 0] - 2 * x_m[1:-1, 0] + x_m[:-2, 0]) * rate ** 2
    expected = math.sqrt(1.5 * np.mean(np.sort(sampled.ravel() ** 2)[: int(0.9 * sampled.size)]))
    assert expected > 10.0  # well above the floor
    assert scale.dtype == dtype
    assert abs(float(scale[0]) - expected) < 0.15 * expected
    assert float(scale[1]) == pytest.approx(5.0)


def test_depth_energy_is_one_sided_for_occluders():
    z = torch.tensor([1.0, 1.0, 1.0, 1.0], dtype=torch.float64)
    measured = torch.tensor([1.0, 0.95, 1.05, 0.5], dtype=torch.float64)  # own surface, occluder 5 cm in front, 5 cm behind, far in front
    energy = depth_energy(z, measured.double(), torch.ones(4, dtype=torch.bool), 0.01, 3.0, 5.0)
    assert abs(float(energy[0])) < 1e-12
    # an occluder in front costs at most its bounded plateau; a surface behind the joint
    # (the joint would stand in front of what the camera saw) costs more at the same distance
    assert energy[1] < energy[2]
    assert torch.isclose(energy[1], energy[3], atol=1e-3)


def test_joint_angles_are_eq_4_7():
    bones = TABLE.copy()
    points = torch.as_tensor(synthetic_hand(np.random.default_rng(1), bones, FLEXION))
    theta = joint_angles(points)
    expected = []
    for j in ANGLE_JOINTS:
        finger, position = (j - 1) // 4, (j - 1) % 4
        expected.append(math.radians(FLEXION[finger][position - 1]))
    assert torch.allclose(theta, torch.tensor(expected, dtype=theta.dtype), atol=1e-6)


# ---------------------------------------------------------------------------- fits with a known optimum
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_all_joints_visible_gives_the_measured_points(dtype, device):
    truth = moving_hand(TABLE, 12)
    uv, confidence, depth = observations(truth, dtype, device)
    result = run_fit(uv, confidence, depth, 12, lengths=edges_of(TABLE).expand(1, -1))
    error = (result.points[:, 0] - torch.as_tensor(truth, dtype=dtype, device=device)).norm(dim=-1)
    assert bool(result.valid.all()) and bool((result.evidence == EVIDENCE_MEASURED).all())
    assert float(error.max()) < 1e-3
    assert result.points.dtype == dtype and result.points.device.type == torch.device(device).type


def test_a_hidden_finger_is_recovered_from_its_bones():
    truth = moving_hand(TABLE, 15, seed=2)
    uv, confidence, depth = observations(truth)
    # the index finger under the leather: its measured surface is an occluder 7 cm in front
    depth[:, 0, 6:9] -= 0.07
    result = run_fit(uv, confidence, depth, 15, lengths=edges_of(TABLE).expand(1, -1))
    error = (result.points[:, 0] - torch.as_tensor(truth)).norm(dim=-1)
    assert bool((result.evidence[:, 0, 6:9] == EVIDENCE_OCCLUDED).all())
    assert float(error[:, 6:9].max()) < 2e-3


def test_a_finger_without_depth_is_placed_by_the_model():
    truth = moving_hand(TABLE, 15, seed=3)
    uv, confidence, depth = observations(truth)
    depth[:, 0, 10:13] = float("nan")
    result = run_fit(uv, confidence, depth, 15, lengths=edges_of(TABLE).expand(1, -1))
    assert bool((result.evidence[:, 0, 10:13] == EVIDENCE_UNMEASURED).all())
    error = (result.points[:, 0] - torch.as_tensor(truth)).norm(dim=-1)
    assert float(error[:, 10:13].max()) < 2e-3


def test_a_wrong_bone_prior_is_corrected_from_the_frames():
    rng = np.random.default_rng(4)
    person = TABLE.copy()
    person[1:] *= 1.1 * np.exp(rng.normal(0, 0.12, 20))  # a larger hand, bone by bone off the table
    truth = moving_hand(person, 40, seed=5)
    uv, confidence, depth = observations(truth)
    result = run_fit(uv, confidence, depth, 40)
    fitted = result.lengths[0, :20].numpy()
    ratio = fitted / person[1:]
    table_ratio = TABLE[1:] / person[1:]
    assert np.abs(ratio - 1).max() < 0.05
    assert np.abs(table_ratio - 1).max() > 0.15  # the prior alone was far off


def test_missing_hand_frames_are_not_fitted():
    truth = moving_hand(TABLE, 6)
    uv, confidence, depth = observations(truth)
    uv[2] = float("nan")
    confidence[2] = 0
    result = run_fit(uv, confidence, depth, 6, lengths=edges_of(TABLE).expand(1, -1))
    assert not bool(result.fitted[2].any()) and not bool(result.valid[2].any())
    assert bool(torch.isnan(result.points[2]).all()) and bool(result.valid[[0, 1, 3, 4, 5]].all())


def test_long_sessions_are_solved_in_chunks_that_meet():
    truth = moving_hand(TABLE, 70, seed=6)
    uv, confidence, depth = observations(truth)
    weights = FitWeights(pixel_sigma_px=0.3, depth_sigma_m=0.003, bone_sigma_m=0.001, iterations=150,
                         chunk_frames=32, chunk_overlap=8)
    result = run_fit(uv, confidence, depth, 70, weights=weights)
    error = (result.points[:, 0] - torch.as_tensor(truth)).norm(dim=-1)
    assert float(error.max()) < 3e-3


def test_the_result_is_summarised_in_blocks_with_the_numbers_of_one_call(dtype):
    """fit_hands assembles its outputs chunk_frames frames at a time, converted to the inputs'
    dtype on the way: the same numbers as one whole-session _summarise."""
    g = torch.Generator().manual_seed(3)
    F, H = 23, 2
    rays = torch.randn(F, H, 21, 2, generator=g) * 50
    depth = 1 + torch.rand(F, H, 21, generator=g)
    observed = torch.rand(F, H, 21, generator=g) > 0.2
    has_depth = observed & (torch.rand(F, H, 21, generator=g) > 0.3)
    measured = torch.where(has_depth, depth * 0.01 + torch.randn(F, H, 21, generator=g) * 0.01, 0.0)
    active = torch.rand(F, H, generator=g) > 0.1
    focal = torch.tensor([CAMERA.fx, CAMERA.fy])

    def problem(rows):
        return _Problem(rays[rows] + torch.randn(2, generator=torch.Generator().manual_seed(0)), torch.ones(F, H, 21)[rows],
                        measured[rows], has_depth[rows], torch.arange(F, dtype=torch.float64)[rows], active[rows], focal,
                        torch.tensor(0.01), torch.zeros(21, 2), torch.zeros(26), None)

    weights = FitWeights(chunk_frames=5)
    lengths = torch.rand(H, 26, generator=g)
    session = problem(slice(None))
    whole = _summarise(_points(rays, depth, session), rays, session, observed, lengths, weights)
    blocks = _Summary(rays, depth, problem, observed, lengths, weights, dtype).up_to(F)
    for name in whole._fields:
        if name in ("motion_sigma_m_s2", "handedness", "occluder_k", "far_wrist", "energy"):  # set by fit_hands, not by _summarise
            continue
        expected = getattr(whole, name)
        got = getattr(blocks, name)
        expected = expected.to(dtype) if expected.is_floating_point() else expected
        assert got.dtype == expected.dtype, name
        torch.testing.assert_close(got, expected, rtol=0, atol=0, equal_nan=True, msg=name)


def test_bad_shapes_are_refused():
    uv = torch.zeros(4, 21, 2)
    with pytest.raises(ValueError, match=r"\(F, H, 21, 2\)"):
        fit_hands(uv, torch.ones(4, 21), torch.ones(4, 21), torch.arange(4.0), CAMERA, edges_of(TABLE),
                  angle_limits_tensor(CONFIG.hand))


def test_online_fit_follows_the_offline_fit_and_freezes_the_lengths():
    from handtraj.kernels.handfit import OnlineHandFit

    truth = moving_hand(TABLE, 20, seed=7)
    uv, confidence, depth = observations(truth)
    online = OnlineHandFit(CAMERA, edges_of(TABLE), angle_limits_tensor(CONFIG.hand, 5.0),
                           FitWeights(pixel_sigma_px=0.3, depth_sigma_m=0.003, bone_sigma_m=0.001, iterations=30),
                           handedness=torch.ones(1), window=4, calibration_frames=12)
    errors = []
    for f in range(20):
        frame = online.step(uv[f], confidence[f], depth[f], f / 15.0)
        assert frame.points.shape == (1, 1, 21, 3)
        errors.append(float((frame.points[0, 0] - torch.as_tensor(truth[f])).norm(dim=-1).max()))
        assert online.calibrated == (f >= 11)
    assert max(errors) < 3e-3


def test_calibration_sample_is_runs_of_consecutive_frames_over_the_session():
    from handtraj.kernels.handfit import _calibration_frames

    active = torch.ones(5000, 2, dtype=torch.bool)
    active[1000:1100] = False  # no hand there: no run is placed across it here
    rows = _calibration_frames(active, 1024, run=128)
    assert rows.numel() == 1024 and bool(active[rows].any(-1).all())
    runs = rows.view(8, 128)
    assert bool((runs.diff(dim=-1) == 1).all())  # each run consecutive frames
    assert int(runs[0, 0]) == 0 and int(runs[-1, -1]) == 4999  # from the session's start to its end
    short = torch.ones(700, 1, dtype=torch.bool)
    assert torch.equal(_calibration_frames(short, 1024), torch.arange(700))


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_online_fit_calibrates_in_the_background_to_the_same_lengths(mode):
    """background="thread" / "process": the length fit runs on a worker thread, or in a worker
    process, while the steps go on with the table lengths; once it is done the lengths are those
    of the synchronous calibration."""
    from handtraj.kernels.handfit import OnlineHandFit

    truth = moving_hand(TABLE * 1.1, 16, seed=5)
    uv, confidence, depth = observations(truth)
    weights = FitWeights(pixel_sigma_px=0.3, depth_sigma_m=0.003, bone_sigma_m=0.001, iterations=10)
    fits = [OnlineHandFit(CAMERA, edges_of(TABLE), angle_limits_tensor(CONFIG.hand, 5.0), weights,
                          handedness=torch.ones(1), window=4, calibration_frames=8, background=background,
                          wrist_check_frames=0)
            for background in (False, mode)]
    try:
        for f in range(9):
            for online in fits:
                online.step(uv[f], confidence[f], depth[f], f / 15.0)
        sync, background = fits
        assert sync.calibrated and background._pending is not None
        background._pending[1].result()  # wait for the worker
        background.step(uv[9], confidence[9], depth[9], 9 / 15.0)
        assert background.calibrated and background._pending is None
        torch.testing.assert_close(background.lengths, sync.lengths)
        torch.testing.assert_close(background.occluder_k, sync.occluder_k)
        torch.testing.assert_close(background.motion_sigma, sync.motion_sigma)
    finally:
        fits[1].close()


def test_compiled_online_fit_matches_the_plain_one():
    """OnlineHandFit(compile=True): full windows solved with the torch.compile'd energy reach the
    same joints as the plain energy on exact data (and the energies agree to float rounding)."""
    from handtraj.kernels.handfit import (OnlineHandFit, _energy, _Problem, compiled_energy, compiled_energy_and_gradient,
                                         energy_and_gradient)

    truth = moving_hand(TABLE, 14, seed=3)
    uv, confidence, depth = observations(truth)
    weights = FitWeights(pixel_sigma_px=0.3, depth_sigma_m=0.003, bone_sigma_m=0.001, iterations=20)
    fits = {}
    for compile in (False, True):
        online = OnlineHandFit(CAMERA, edges_of(TABLE), angle_limits_tensor(CONFIG.hand, 5.0), weights,
                               handedness=torch.ones(1), window=4, calibration_frames=6, compile=compile)
        assert online.warm_up(hands=1) == compile
        fits[compile] = torch.cat([online.step(uv[f], confidence[f], depth[f], f / 15.0).points for f in range(14)])
    for compile, points in fits.items():
        assert float((points[:, 0] - torch.as_tensor(truth)).norm(dim=-1).max()) < 3e-3, compile
    # the compiled energy itself, value and gradient, on one problem
    d = dict(dtype=torch.float32)
    rays = (torch.randn(4, 1, 21, 2, **d) * 50).requires_grad_()
    units = (300 + torch.randn(4, 1, 21, **d)).requires_grad_()
    problem = _Problem(rays.detach() + 1, torch.ones(4, 1, 21, **d), torch.full((4, 1, 21), 0.9, **d),
                       torch.ones(4, 1, 21, dtype=torch.bool), torch.arange(4, dtype=torch.float64) / 15,
                       torch.ones(4, 1, dtype=torch.bool), torch.tensor([365.0, 365.0], **d), torch.tensor(0.003, **d),
                       angle_limits_tensor(CONFIG.hand, 5.0).float(), torch.log(edges_of(TABLE).float()), torch.ones(1, **d))
    lengths, scale = problem.log_prior.expand(1, -1), torch.zeros(1, **d)
    values = []
    for energy in (_energy, compiled_energy()):
        value = energy(rays, units, lengths, scale, problem, weights, weights.depth_sigma_m, False)
        values.append((value.detach(), *torch.autograd.grad(value, (rays, units))))
    # the energy and gradient in one call (torch.func), plain and compiled: the online fit's final solves
    for fused in (energy_and_gradient, compiled_energy_and_gradient()):
        (ray_gradient, unit_gradient), value = fused(rays.detach(), units.detach(), lengths, scale, problem, weights,
                                                     weights.depth_sigma_m)
        values.append((value, ray_gradient, unit_gradient))
    for other in values[1:]:
        for plain, compiled in zip(values[0], other):
            assert torch.allclose(plain, compiled, rtol=1e-4, atol=1e-3 * float(plain.abs().max()))


@pytest.mark.parametrize("compile", [False, True])
def test_batched_solver_online_fit_reaches_the_exact_joints(compile):
    """FitWeights(solver="batched"): each hand (and start) its own L-BFGS problem, plain or with the
    iteration compiled, reaches the exact joints as the default solver does."""
    from handtraj.kernels.handfit import OnlineHandFit

    truth = moving_hand(TABLE, 14, seed=3)
    uv, confidence, depth = observations(truth)
    weights = FitWeights(pixel_sigma_px=0.3, depth_sigma_m=0.003, bone_sigma_m=0.001, iterations=20, solver="batched")
    online = OnlineHandFit(CAMERA, edges_of(TABLE), angle_limits_tensor(CONFIG.hand, 5.0), weights,
                           handedness=torch.ones(1), window=4, calibration_frames=6, compile=compile)
    assert online.warm_up(hands=1) == compile
    points = torch.cat([online.step(uv[f], confidence[f], depth[f], f / 15.0).points for f in range(14)])
    assert float((points[:, 0] - torch.as_tensor(truth)).norm(dim=-1).max()) < 3e-3


def test_hand_energies_are_the_energy_split_by_hand():
    """:func:`hand_energies` sums to :func:`_energy` at fixed lengths, each hand's gradient is its
    own energy's, and the flattened evaluation (torch.func, autograd, compiled) gives the same numbers."""
    from handtraj.kernels.handfit import (_energy, _flatten_per_hand, _Problem, compiled_hand_energies_and_gradient,
                                         flat_hand_energies_and_gradient, flat_hand_energies_by_autograd, hand_energies)

    d = dict(dtype=torch.float32)
    F, H = 4, 2
    generator = torch.Generator().manual_seed(4)
    rays = (torch.randn(F, H, 21, 2, generator=generator, **d) * 50).requires_grad_()
    units = (300 + torch.randn(F, H, 21, generator=generator, **d)).requires_grad_()
    problem = _Problem(rays.detach() + 1, torch.ones(F, H, 21, **d), torch.full((F, H, 21), 0.9, **d),
                       torch.ones(F, H, 21, dtype=torch.bool), torch.arange(F, dtype=torch.float64) / 15,
                       torch.ones(F, H, dtype=torch.bool), torch.tensor([365.0, 365.0], **d), torch.tensor(0.003, **d),
                       angle_limits_tensor(CONFIG.hand, 5.0).float(), torch.log(edges_of(TABLE).float()),
                       torch.tensor([1.0, -1.0], **d))
    weights = FitWeights()
    lengths = problem.log_prior.expand(H, -1)
    per_hand = hand_energies(rays, units, lengths, problem, weights, weights.depth_sigma_m)
    assert per_hand.shape == (H,)
    total = _energy(rays, units, lengths, torch.zeros(H, **d), problem, weights, weights.depth_sigma_m, False)
    torch.testing.assert_close(per_hand.sum(), total, rtol=1e-5, atol=0)
    ray_gradient, unit_gradient = torch.autograd.grad(per_hand[0], (rays, units))
    assert float(ray_gradient[:, 1].abs().max()) == 0 and float(unit_gradient[:, 1].abs().max()) == 0  # hand 0's own
    full = torch.autograd.grad(total, (rays, units))
    x = _flatten_per_hand(rays.detach(), units.detach()).double()
    for evaluate in (flat_hand_energies_and_gradient, flat_hand_energies_by_autograd, compiled_hand_energies_and_gradient()):
        energy, gradient = evaluate(x, lengths, problem, weights, weights.depth_sigma_m)
        assert energy.dtype == gradient.dtype == torch.float64 and gradient.shape == x.shape
        torch.testing.assert_close(energy.float(), per_hand.detach(), rtol=1e-5, atol=0)
        expected = _flatten_per_hand(*full).double()
        torch.testing.assert_close(gradient, expected, rtol=1e-4, atol=1e-4 * float(expected.abs().max()))


def test_kernel_defaults_are_the_configured_defaults():
    from handtraj.tensorpipe.process.lifting import fit_weights

    from handtraj.kernels.handfit import SOLVERS
    from handtraj.tensorpipe.config import FIT_SOLVERS

    configured = fit_weights(CONFIG)
    for name, value in vars(FitWeights()).items():
        expected = pytest.approx(value) if isinstance(value, float) else value
        assert getattr(configured, name) == expected, name
    assert SOLVERS == FIT_SOLVERS
    with pytest.raises(ValueError, match="solver"):
        FitWeights(solver="adam")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_weighted_median_matches_a_plain_reference(dtype):
    from handtraj.kernels.handfit import _weighted_median

    rng = np.random.default_rng(11)
    values = rng.normal(size=(5, 9))
    weights = rng.uniform(0, 2, size=(5, 9))
    weights[1, :4] = 0  # zero weights take no part
    got = _weighted_median(torch.as_tensor(values, dtype=dtype), torch.as_tensor(weights, dtype=dtype))
    for row, (v, w) in enumerate(zip(values, weights)):
        order = np.argsort(v)
        cumulative = np.cumsum(w[order])
        expected = v[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])]
        assert float(got[row]) == pytest.approx(expected, abs=1e-6)


def test_the_person_scale_is_weighed_against_its_prior_by_what_the_edges_say():
    """Many consistent edges set the scale; a few uncertain ones move it part of the way; none
    leave the prior (0, its variance)."""
    from handtraj.kernels.handfit import _scale_posterior

    ratio = torch.full((3, 6), math.log(0.85), dtype=torch.float64)
    weight = torch.tensor([[1e4] * 6, [5.0] * 6, [0.0] * 6], dtype=torch.float64)
    scale, variance = _scale_posterior(ratio, weight, 0.15)
    assert math.exp(float(scale[0])) == pytest.approx(0.85, abs=0.005)
    assert 0.85 < math.exp(float(scale[1])) < 1.0
    assert float(scale[2]) == 0.0 and float(variance[2]) == pytest.approx(0.15 ** 2)
    assert float(variance[0]) < float(variance[1]) < float(variance[2])
    # robust: one edge far off (a palm joint on its own finger) does not carry the scale away
    ratio[0, 0] = math.log(0.4)
    assert math.exp(float(_scale_posterior(ratio, weight, 0.15)[0][0])) == pytest.approx(0.85, abs=0.005)


def test_a_smaller_person_is_measured_within_five_percent_per_long_bone():
    person = TABLE * 0.85
    truth = moving_hand(person, 40, seed=8)
    uv, confidence, depth = observations(truth)
    rng = np.random.default_rng(3)
    uv = uv + torch.as_tensor(rng.normal(0, 1.0, uv.shape))
    depth = depth + torch.as_tensor(rng.normal(0, 0.005, depth.shape))
    result = run_fit(uv, confidence, depth, 40, weights=FitWeights())
    ratio = result.lengths[0, :20].numpy() / person[1:]
    long_bones = person[1:] >= 0.04
    assert np.abs(ratio[long_bones] - 1).max() < 0.05, ratio


def test_given_lengths_still_read_the_motion_scale_and_the_palm_side():
    """Frozen lengths (a measured hand, the online fit) skip the length fit, not the calibration
    of the motion prior and of the palm side: both come out as without them."""
    truth = moving_hand(TABLE, 30, seed=9)
    uv, confidence, depth = observations(truth)
    t = torch.arange(30, dtype=torch.float64) / 15.0
    limits = angle_limits_tensor(CONFIG.hand, 5.0)
    free = fit_hands(uv, confidence, depth, t, CAMERA, edges_of(TABLE), limits, EXACT, handedness=-torch.ones(1))
    given = fit_hands(uv, confidence, depth, t, CAMERA, edges_of(TABLE), limits, EXACT,
                      lengths=free.lengths, handedness=-torch.ones(1))
    assert float(free.handedness[0]) == 1.0 and float(given.handedness[0]) == 1.0  # a right hand, mislabelled
    torch.testing.assert_close(given.motion_sigma_m_s2, free.motion_sigma_m_s2, rtol=0.05, atol=0.0)
    reused = fit_hands(uv, confidence, depth, t, CAMERA, edges_of(TABLE), limits, EXACT, lengths=free.lengths,
                       handedness=free.handedness, motion_sigma=torch.tensor([3.0]))
    assert float(reused.motion_sigma_m_s2[0]) == 3.0


def test_online_fit_adopts_the_calibrated_motion_scale_and_returns_whole_lengths():
    from handtraj.kernels.handfit import OnlineHandFit

    truth = np.stack([moving_hand(TABLE, 14, seed=10), moving_hand(TABLE, 14, seed=12)], axis=1)  # two hands
    p = torch.as_tensor(truth)
    uv, confidence, depth = project(p, CAMERA), torch.ones(p.shape[:-1], dtype=torch.float64), p[..., 2].clone()
    online = OnlineHandFit(CAMERA, edges_of(TABLE), angle_limits_tensor(CONFIG.hand, 5.0),
                           FitWeights(pixel_sigma_px=0.3, depth_sigma_m=0.003, bone_sigma_m=0.001, iterations=10),
                           handedness=torch.ones(2), window=4, calibration_frames=10)
    for f in range(14):
        frame = online.step(uv[f], confidence[f], depth[f], f / 15.0)
        # a window of 2 frames has as many rows as hands: the per-hand fields stay whole
        assert frame.points.shape == (1, 2, 21, 3) and frame.lengths.shape == (2, NUM_EDGES)
    assert online.calibrated and online.motion_sigma.shape == (2,)
    assert float(frame.motion_sigma_m_s2[0]) == pytest.approx(float(online.motion_sigma[0]))


def test_a_repeated_or_out_of_order_timestamp_costs_nothing():
    """A repeated time (a frame stored twice) divided by zero in the motion prior and made the
    whole fit NaN; such triples have no motion term now."""
    truth = moving_hand(TABLE, 12, seed=13)
    uv, confidence, depth = observations(truth)
    t = torch.arange(12, dtype=torch.float64) / 15.0
    t[6] = t[5]  # repeated
    t[9], t[10] = t[10].clone(), t[9].clone()  # out of order
    limits = angle_limits_tensor(CONFIG.hand, 5.0)
    result = fit_hands(uv, confidence, depth, t, CAMERA, edges_of(TABLE), limits, EXACT,
                       lengths=edges_of(TABLE).expand(1, -1), handedness=torch.ones(1))
    assert bool(result.valid.all()) and bool(torch.isfinite(result.points).all())
    error = (result.points[:, 0] - torch.as_tensor(truth)).norm(dim=-1)
    assert float(error.max()) < 3e-3
    times = t.to(torch.float32)
    points = torch.as_tensor(truth, dtype=torch.float32).unsqueeze(1).requires_grad_(True)
    energy = acceleration_energy(points, times, torch.ones(12, 1, dtype=torch.bool), 5.0)
    assert bool((energy[4:6] == 0).all()) and bool((energy[8:10] == 0).all())  # the triples holding them
    energy.sum().backward()
    assert bool(torch.isfinite(points.grad).all())


def test_a_frame_whose_depth_reads_the_wall_does_not_move_the_hand_there():
    """Every depth of one hand-frame 2 m behind it (a depth frame out of step): the fit starts
    that frame from its neighbours' depth and places it by its 2D, bones and motion."""
    truth = moving_hand(TABLE, 15, seed=14)
    uv, confidence, depth = observations(truth)
    depth[7] = 3.0
    depth[7, 0, :3] = float("nan")  # and a few joints without depth, so the wall is the majority
    result = run_fit(uv, confidence, depth, 15, lengths=edges_of(TABLE).expand(1, -1))
    error = (result.points[7, 0] - torch.as_tensor(truth[7])).norm(dim=-1)
    assert float(error.max()) < 0.05  # placed by the model (no depth of its own), not 2 m off
    assert bool((result.evidence[7, 0, 3:] == 4).all())  # EVIDENCE_BACKGROUND: the wall behind


def test_a_detection_no_hand_could_reach_is_taken_as_missing():
    truth = moving_hand(TABLE, 10, seed=15)
    uv, confidence, depth = observations(truth)
    uv[4, 0, 8] = torch.tensor([1e6, -1e6], dtype=uv.dtype)  # a corrupt file's keypoint
    result = run_fit(uv, confidence, depth, 10, lengths=edges_of(TABLE).expand(1, -1))
    assert not bool(result.valid[4, 0, 8]) and bool(result.valid[4, 0, :8].all())
    error = (result.points[:, 0] - torch.as_tensor(truth)).norm(dim=-1)
    assert float(torch.nan_to_num(error, nan=0.0).max()) < 3e-3


def test_online_fit_with_a_lag_returns_every_frame_once_in_order():
    """lag=2: nothing for the first two steps, then the frame two steps back (solved with the
    frames after it as well); flush gives the last two; together every frame once, in order."""
    from handtraj.kernels.handfit import OnlineHandFit

    truth = moving_hand(TABLE, 12, seed=16)
    uv, confidence, depth = observations(truth)
    online = OnlineHandFit(CAMERA, edges_of(TABLE), angle_limits_tensor(CONFIG.hand, 5.0),
                           FitWeights(pixel_sigma_px=0.3, depth_sigma_m=0.003, bone_sigma_m=0.001, iterations=20),
                           handedness=torch.ones(1), window=5, calibration_frames=6, lag=2)
    frames = []
    for f in range(12):
        result = online.step(uv[f], confidence[f], depth[f], f / 15.0)
        assert (result is None) == (f < 2)
        if result is not None:
            frames.append(result)
    frames += online.flush()
    assert len(frames) == 12
    for f, result in enumerate(frames):
        assert result.points.shape == (1, 1, 21, 3)
        assert float((result.points[0, 0] - torch.as_tensor(truth[f])).norm(dim=-1).max()) < 3e-3
    with pytest.raises(ValueError, match="lag"):
        OnlineHandFit(CAMERA, edges_of(TABLE), angle_limits_tensor(CONFIG.hand, 5.0), window=4, lag=4)


def test_refining_the_lengths_drops_a_wrist_hidden_behind_a_surface():
    # a wrist behind a surface 5 cm in front in half the frames: the first fit (lengths free) sits
    # it on that surface in some of them and counts it as its own, so its metacarpals' moments
    # come out long; the refinement's fit at frozen lengths pushes it behind and leaves those
    # samples out
    rng = np.random.default_rng(0)
    person = TABLE.copy()
    person[1:] *= np.exp(rng.normal(0, 0.1, 20))
    truth = moving_hand(person, 40, seed=10)
    uv, confidence, depth = observations(truth)
    uv = uv + torch.as_tensor(rng.normal(0, 1.0, uv.shape))
    depth = depth + torch.as_tensor(rng.normal(0, 0.004, depth.shape))
    depth[:20, 0, 0] -= 0.05
    metacarpals, wrist = [], []
    for rounds in (0, 1):
        result = run_fit(uv, confidence, depth, 40, weights=FitWeights(length_iterations=rounds))
        ratio = result.lengths[0, [4, 8, 12, 16]].numpy() / person[[5, 9, 13, 17]]
        metacarpals.append(float(np.abs(ratio - 1).mean()))
        wrist.append(float((result.points[:, 0, 0] - torch.as_tensor(truth[:, 0])).norm(dim=-1).mean()))
    assert metacarpals[1] < metacarpals[0] - 0.01, metacarpals
    assert wrist[1] < 0.9 * wrist[0], wrist


def test_each_bone_is_measured_not_just_the_hand_scale():
    # a person whose bones differ from the table by 12 % each (sd), seen 4 s at 1 px / 3 mm: the
    # fitted bones are much nearer their own lengths than the table at the best single scale (the
    # offset error of an end lies along its ray, so a bone across the line of sight is measured;
    # counted as if along it, every bone stayed the table's times one scale: 0.82-0.91x here)
    ratios = []
    for seed in (0, 1, 2):
        rng = np.random.default_rng(seed)
        person = TABLE.copy()
        person[1:] *= 1.05 * np.exp(rng.normal(0, 0.12, 20))
        truth = moving_hand(person, 60, seed=20 + seed)
        uv, confidence, depth = observations(truth)
        uv = uv + torch.as_tensor(rng.normal(0, 1.0, uv.shape))
        depth = depth + torch.as_tensor(rng.normal(0, 0.003, depth.shape))
        result = run_fit(uv, confidence, depth, 60, weights=FitWeights())
        fitted = np.abs(result.lengths[0, :20].numpy() / person[1:] - 1).mean()
        table = TABLE[1:] / person[1:]
        scaled_table = np.abs(table * np.exp(-np.median(np.log(table))) - 1).mean()
        ratios.append(fitted / scaled_table)
    assert np.mean(ratios) < 0.75, ratios


def test_a_sink_and_inputs_read_in_blocks_give_the_numbers_of_the_returned_fit(dtype, device, tmp_path):
    """fit_hands reading its inputs a block of frames at a time (files of the work spool), keeping
    its float32 working arrays in files (``allocate``) and writing its per-frame results into a
    sink chunk by chunk (each block once no later chunk blends it; chunks without a hand skipped)
    gives, bit for bit, the fit it returns from tensors."""
    from handtraj.tensorpipe.process.spool import DiskRows, WorkSpool

    F = 100
    truth = moving_hand(TABLE, F, seed=9)
    uv, confidence, depth = observations(truth, dtype, device)
    uv[36:80], confidence[36:80] = float("nan"), 0.0  # frames 36-79: no hand (whole chunks skipped)
    depth[5, 0, 8] = depth[5, 0, 8] - 0.05  # an occluder in front of one joint
    uv[12, 0, 16, 0] = uv[12, 0, 16, 0] + 600  # a stray detection, no hand reaches it
    start = depth.clone()
    start[::7] = float("nan")
    weights = replace(EXACT, iterations=20, chunk_frames=24, chunk_overlap=6)
    t = torch.arange(F, dtype=torch.float64, device=device) / 15.0
    limits = angle_limits_tensor(CONFIG.hand, 5.0).to(uv)
    common = dict(handedness=torch.ones(1))
    plain = fit_hands(uv, confidence, depth, t, CAMERA, edges_of(TABLE).to(uv), limits, weights, init_depth=start,
                      **common)
    work = WorkSpool(tmp_path / "work")
    files = [work.array(name, tuple(x.shape), x.dtype, device=device) for name, x in
             (("uv", uv), ("confidence", confidence), ("depth", depth), ("start", start))]
    for file, x in zip(files, (uv, confidence, depth, start)):
        file[0:F] = x
    sink = {name: work.array(name, tuple(getattr(plain, name).shape), getattr(plain, name).dtype, device=device)
            for name in PER_FRAME_FIELDS}
    got = fit_hands(*files[:3], t, CAMERA, edges_of(TABLE).to(uv), limits, weights, init_depth=files[3], out=sink,
                    allocate=work.allocator(device), **common)
    assert not bool(plain.valid[12, 0, 16])  # (the stray detection was taken out)
    for name in plain._fields:
        value = getattr(got, name)
        if name in PER_FRAME_FIELDS:
            assert value is sink[name] and isinstance(value, DiskRows)
            value = value[:]
        if getattr(plain, name) is None:  # far_wrist: no calibration ran
            assert value is None, name
            continue
        expected = getattr(plain, name).cpu()
        assert value.dtype == expected.dtype, name
        torch.testing.assert_close(value.cpu(), expected, rtol=0, atol=0, equal_nan=True, msg=name)
    with pytest.raises(ValueError, match="missing"):
        fit_hands(uv, confidence, depth, t, CAMERA, edges_of(TABLE).to(uv), limits, weights, out={"points": sink["points"]})


def test_a_joint_hidden_in_most_frames_gets_a_likelier_occluder():
    # the depth mixture's switch point per joint from how often a fit finds it behind its measured
    # surface: the log odds against the default's rate, shrunk by pseudo-frames, never raised
    from handtraj.kernels.handfit import OCCLUSION_PSEUDO_FRAMES, OCCLUSION_RATE, _occlusion_prior

    F, H = 40, 1
    w = FitWeights()
    z_unit = torch.tensor(0.01)
    measured = torch.full((F, H, 21), 0.9, dtype=torch.float64)
    depth = measured.clone()
    depth[:30, 0, 0] += 0.05  # the wrist 5 cm behind its surface in 30 of 40 frames: hidden
    depth[:4, 0, 9] += 0.05  # the middle MCP in 4 of 40 frames
    problem = _Problem(torch.zeros(F, H, 21, 2, dtype=torch.float64), torch.ones(F, H, 21, dtype=torch.float64),
                       measured, torch.ones(F, H, 21, dtype=torch.bool), torch.arange(F, dtype=torch.float64),
                       torch.ones(F, H, dtype=torch.bool), torch.tensor([500.0, 500.0], dtype=torch.float64), z_unit,
                       torch.zeros(21, 2), torch.zeros(26), None)
    k = _occlusion_prior(torch.zeros(F, H, 21, 2, dtype=torch.float64), depth / z_unit, problem, w)
    rate = (30 + OCCLUSION_RATE * OCCLUSION_PSEUDO_FRAMES) / (F + OCCLUSION_PSEUDO_FRAMES)
    odds = rate / (1 - rate) / (OCCLUSION_RATE / (1 - OCCLUSION_RATE))
    assert float(k[0, 0]) == pytest.approx(math.sqrt(w.occluder_sigmas ** 2 - 2 * math.log(odds)))
    assert float(k[0, 0]) < 1.0
    assert float(k[0, 9]) == pytest.approx(w.occluder_sigmas)  # hidden less often than the default assumes: kept
    assert torch.all(k <= w.occluder_sigmas)


def test_the_online_fit_adopts_the_calibrated_occluder_switch_points():
    from handtraj.kernels.handfit import OnlineHandFit

    truth = moving_hand(TABLE, 24, seed=4)
    uv, confidence, depth = observations(truth)
    depth[:, 0, 0] -= 0.06  # the wrist always behind a surface 6 cm in front
    limits = angle_limits_tensor(CONFIG.hand, 5.0)
    online = OnlineHandFit(CAMERA, edges_of(TABLE), limits, replace(EXACT, iterations=20), handedness=torch.ones(1),
                           window=4, calibration_frames=12)
    for f in range(24):
        online.step(uv[f], confidence[f], depth[f], f / 15.0)
    assert online.calibrated and online.occluder_k is not None
    assert float(online.occluder_k[0, 0]) < EXACT.occluder_sigmas


# ---------------------------------------------------------------------------- the far wrist start
def test_far_wrist_depth_is_the_wrist_behind_its_knuckles(dtype, device):
    truth = pointing_hand(TABLE, 5)
    assert (truth[:, 0, 2] > truth[:, [5, 9, 13, 17], 2].max(-1) + 0.03).all()  # the wrist behind
    uv, _, depth = observations(truth, dtype, device)
    rays = pixel_rays(uv, CAMERA).to(dtype)
    focal = torch.tensor([CAMERA.fx, CAMERA.fy], dtype=dtype, device=device)
    observed_px = rays[..., :2] / rays[..., 2:] * focal
    z_unit = torch.tensor(0.002, dtype=dtype, device=device)
    start = depth.clone()
    start[..., [0, 1]] -= 0.08  # started on the fingers' surface, in front
    observed = torch.ones(depth.shape, dtype=torch.bool, device=device)
    prior = edges_of(TABLE).to(dtype=dtype, device=device)
    result = _far_wrist_depth(observed_px, observed, start / z_unit, focal, z_unit, prior) * z_unit
    tolerance = 1e-4 if dtype == torch.float32 else 1e-9
    assert torch.allclose(result[..., 0], depth[..., 0], atol=tolerance)  # exact bones: the true wrist
    assert torch.allclose(result[..., 1], depth[..., 0], atol=tolerance)  # the CMC starts beside it
    assert torch.allclose(result[..., 2:], start[..., 2:], atol=tolerance)  # the rest as started
    # a hand-frame without its wrist in 2D keeps its start
    observed[1, 0, 0] = False
    result = _far_wrist_depth(observed_px, observed, start / z_unit, focal, z_unit, prior) * z_unit
    assert torch.allclose(result[1], start[1], atol=tolerance)


def test_frame_energy_is_the_energy_split_over_hand_frames():
    truth = np.stack((moving_hand(TABLE, 6, seed=1), pointing_hand(TABLE, 6, seed=2)), axis=1)  # (F, 2, 21, 3)
    rng = np.random.default_rng(3)
    points = torch.as_tensor(truth + rng.normal(0, 0.005, truth.shape))
    uv = project(torch.as_tensor(truth), CAMERA) + torch.as_tensor(rng.normal(0, 1.0, truth.shape[:-1] + (2,)))
    focal = torch.tensor([CAMERA.fx, CAMERA.fy], dtype=torch.float64)
    centre = torch.tensor([CAMERA.cx, CAMERA.cy], dtype=torch.float64)
    z_unit = torch.tensor(0.002, dtype=torch.float64)
    active = torch.ones(6, 2, dtype=torch.bool)
    active[0, 1] = False
    problem = _Problem(uv - centre, torch.ones(6, 2, 21, dtype=torch.float64), torch.as_tensor(truth[..., 2]),
                       torch.rand(6, 2, 21, generator=torch.Generator().manual_seed(0)) > 0.2,
                       torch.arange(6, dtype=torch.float64) / 30, active, focal, z_unit,
                       angle_limits_tensor(CONFIG.hand, 5.0), torch.log(edges_of(TABLE)), torch.ones(2))
    rays_px = points[..., :2] / points[..., 2:] * focal
    depth_units = points[..., 2] / z_unit
    log_lengths = torch.log(edges_of(TABLE)).expand(2, -1)
    weights = FitWeights()
    per_frame = _frame_energy(rays_px, depth_units, log_lengths, problem, weights)
    assert per_frame.shape == (6, 2)
    total = _energy(rays_px, depth_units, log_lengths, torch.zeros(2, dtype=torch.float64), problem, weights,
                    weights.depth_sigma_m, False)
    assert float(per_frame.sum()) == pytest.approx(float(total), rel=1e-12)


def hidden_wrist_observations(truth: np.ndarray):
    """:func:`observations` of a :func:`pointing_hand` with 1 px and 4 mm of noise, the wrist's and
    CMC's measured depth the surface of the fingers in front of them (1 cm behind the middle tip)."""
    uv, confidence, depth = observations(truth)
    rng = np.random.default_rng(1)
    uv = uv + torch.as_tensor(rng.normal(0, 1.0, uv.shape))
    depth = depth + torch.as_tensor(rng.normal(0, 0.004, depth.shape))
    depth[:, 0, [0, 1]] = torch.as_tensor(truth[:, [12], 2] + 0.01)
    return uv, confidence, depth


def test_a_wrist_hidden_behind_its_fingers_is_placed_behind_its_knuckles():
    # a hand held out to the camera: at the wrist's and CMC's pixels the camera sees the fingers,
    # 10 cm in front of them. Started there, the fit keeps the palm's mirror (the wrist in front
    # of the knuckles, the metacarpals' other root), which fits the 2D, the bones and that depth;
    # the second start behind the knuckles has the lower energy and is kept
    truth = pointing_hand(TABLE, 30)
    uv, confidence, depth = hidden_wrist_observations(truth)
    wrist_error = {}
    # (one session, and the same in chunks: each chunk's first solve starts from the far wrist too)
    for far, chunk in ((False, 1024), (True, 1024), (True, 12)):
        weights = FitWeights(far_wrist_start=far, chunk_frames=chunk, chunk_overlap=4)
        result = run_fit(uv, confidence, depth, 30, weights=weights)
        wrist_error[far, chunk] = float((result.points[:, 0, 0] - torch.as_tensor(truth[:, 0])).norm(dim=-1).mean())
        assert result.far_wrist.tolist() == [far]  # which start the calibration kept
        if far:
            assert (result.evidence[:, 0, [0, 1]] == EVIDENCE_OCCLUDED).float().mean() > 0.9
    assert wrist_error[True, 1024] < 0.006 and wrist_error[True, 12] < 0.006, wrist_error
    assert wrist_error[False, 1024] > 0.05, wrist_error  # the start matters: without it, the mirror


def test_a_failed_line_search_restarts_the_solver_with_the_iterations_left(monkeypatch):
    # L-BFGS stops when its strong-Wolfe line search finds no step (t = 0: a kink along the search
    # direction), with the budget unspent; the solve goes on from there with a fresh optimiser.
    # Here the first optimiser is made to fail after 3 iterations.
    made, used = [], []

    class FailsFirst(torch.optim.LBFGS):
        def __init__(self, params, **settings):
            made.append(settings["max_iter"])
            self.fails = len(made) == 1
            if self.fails:
                settings["max_iter"] = 3
            super().__init__(params, **settings)

        def step(self, closure):
            loss = super().step(closure)
            if self.fails:
                self.state[self._params[0]]["t"] = 0.0
                used.append(self.state[self._params[0]]["n_iter"])
            return loss

    truth = moving_hand(TABLE, 12)
    uv, confidence, depth = observations(truth)
    monkeypatch.setattr(torch.optim, "LBFGS", FailsFirst)
    result = run_fit(uv, confidence, depth, 12, weights=replace(EXACT, far_wrist_start=False, length_iterations=0))
    assert made[:2] == [EXACT.iterations // 2, EXACT.iterations // 2 - used[0]]  # the first solve: the rest of its budget
    error = (result.points[:, 0] - torch.as_tensor(truth)).norm(dim=-1)
    assert float(error.max()) < 0.002


def test_the_online_fit_takes_the_calibrations_wrist_behind_the_knuckles_and_keeps_it():
    # a hand held out to the camera, the wrist hidden behind its fingers: before the calibration
    # the online fit sits the wrist on them (the palm's mirror, ~10 cm off); the calibration keeps
    # the far start, the next solve starts the wrist there and the later ones keep it, hidden
    from handtraj.kernels.handfit import OnlineHandFit

    truth = pointing_hand(TABLE, 40)
    uv, confidence, depth = hidden_wrist_observations(truth)
    online = OnlineHandFit(CAMERA, edges_of(TABLE), angle_limits_tensor(CONFIG.hand, 5.0), FitWeights(iterations=10),
                           handedness=torch.ones(1), calibration_frames=15)
    error = []
    for f in range(40):
        result = online.step(uv[f], confidence[f], depth[f], f / 15.0)
        error.append(float((result.points[0, 0, 0] - torch.as_tensor(truth[f, 0])).norm()))
        if f == 14:
            assert online.calibrated and online.far_wrist.tolist() == [True]
            assert online.revision.tolist() == [2]  # the wrist start and the lengths changed
    error = np.array(error)
    assert error[:10].mean() > 0.05  # the mirror, before the calibration
    assert error[16:].max() < 0.012, error[16:]


def test_the_online_fit_chooses_the_wrist_start_before_the_calibration():
    # the same hand with a long calibration window: the early wrist check after 10 frames moves
    # the wrist behind the knuckles while the lengths still wait for the calibration; a frame
    # without the wrist's detection does not lose it (the next one starts from where it was)
    from handtraj.kernels.handfit import OnlineHandFit

    truth = pointing_hand(TABLE, 40)
    uv, confidence, depth = hidden_wrist_observations(truth)
    dropped = [14, 20, 21, 30]
    uv[dropped, 0, 0], confidence[dropped, 0, 0] = float("nan"), 0.0
    online = OnlineHandFit(CAMERA, edges_of(TABLE), angle_limits_tensor(CONFIG.hand, 5.0), FitWeights(iterations=10),
                           handedness=torch.ones(1), calibration_frames=60, wrist_check_frames=10)
    error = []
    for f in range(40):
        result = online.step(uv[f], confidence[f], depth[f], f / 15.0)
        error.append(float((result.points[0, 0, 0] - torch.as_tensor(truth[f, 0])).norm()))
    assert not online.calibrated and online.far_wrist.tolist() == [True] and online.revision.tolist() == [1]
    error = np.array(error)
    assert error[:9].mean() > 0.05  # the mirror, before the check
    kept = [f for f in range(11, 40) if f not in dropped]
    assert error[kept].max() < 0.015, error[kept]


def test_the_online_fit_brings_back_a_wrist_a_solve_left_behind_its_surface(dtype, device):
    # the warm start keeps a hidden wrist where the last solve left it; where a solve once pushed
    # a wrist in view 6 cm behind its surface (and found it hidden there), the start from its
    # measured depth, solved beside it, has the lower energy and is kept
    from handtraj.kernels.handfit import OnlineHandFit

    truth = moving_hand(TABLE, 12)
    uv, confidence, depth = observations(truth, dtype, device)
    rng = np.random.default_rng(2)
    uv = uv + torch.as_tensor(rng.normal(0, 1.0, uv.shape), dtype=dtype, device=device)
    depth = depth + torch.as_tensor(rng.normal(0, 0.004, depth.shape), dtype=dtype, device=device)
    online = OnlineHandFit(CAMERA, edges_of(TABLE).to(device), angle_limits_tensor(CONFIG.hand, 5.0).to(device),
                           FitWeights(iterations=10), handedness=torch.ones(1, device=device), calibration_frames=100)
    for f in range(10):
        online.step(uv[f], confidence[f], depth[f], f / 15.0)
    for i, frame in enumerate(online._recent):
        solved, hidden = frame[4].clone(), frame[5].clone()
        solved[0, [0, 1]] += 0.06
        hidden[0, [0, 1]] = True
        online._recent[i] = frame[:4] + (solved, hidden)
    result = online.step(uv[10], confidence[10], depth[10], 10 / 15.0)
    assert result.points.dtype == dtype
    wrist_error = float((result.points[0, 0, 0].cpu().double() - torch.as_tensor(truth[10, 0])).norm())
    assert wrist_error < 0.01, wrist_error
    assert result.evidence[0, 0, 0] == EVIDENCE_MEASURED


def test_the_fit_reports_its_energy_per_hand_frame(dtype, device):
    # the energy the online fit's two starts compare by: per hand-frame, 0 where not fitted, and
    # lower where the detections agree with each other than where one of them is 5 cm off
    truth = moving_hand(TABLE, 8)
    uv, confidence, depth = observations(truth, dtype, device)
    depth[5, 0, 8] += 0.05
    uv[3, 0] = float("nan")  # a frame without the hand
    result = run_fit(uv, confidence, depth, 8)
    assert result.energy.shape == (8, 1) and result.energy.dtype == dtype and result.energy.device.type == device.type
    assert float(result.energy[3, 0]) == 0.0 and not bool(result.fitted[3, 0])
    assert float(result.energy[5, 0]) > float(result.energy[[0, 1, 6, 7], 0].max())
