"""Alignment recovers a known clock offset, rotation, translation and scale."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.evaluate.align import (SimilarityTransform, estimate_time_offset, load_transform,
                                                 resample_positions, resample_rotations, umeyama)

from .resample_reference import plain_resample_positions, plain_resample_rotations
from .synthetic_truth import hand_position


@pytest.mark.parametrize("offset", [-2.345, 0.0, 1.737, 4.2])
def test_time_offset_from_speed_profiles(offset):
    t_truth = np.arange(0, 20, 1 / 60)
    p_truth = hand_position(t_truth, "right")
    t_ours = np.arange(3.0, 15.0, 1 / 15) - offset  # our clock = truth clock - offset
    R = Rotation.from_rotvec([0.2, 1.0, -0.4]).as_matrix()
    p_ours = 0.9 * hand_position(t_ours + offset, "right") @ R.T + [1, 2, 3]  # frame and scale must not matter
    estimate = estimate_time_offset([(t_ours, p_ours, t_truth, p_truth)], 60.0, max_offset_s=10.0)
    assert estimate.offset_s == pytest.approx(offset, abs=0.004)
    assert estimate.correlation > 0.9


def test_time_offset_pools_two_hands_and_survives_gaps():
    offset = 0.8
    t_truth = np.arange(0, 20, 1 / 60)
    t_ours = np.arange(2.0, 16.0, 1 / 15) - offset
    pairs = []
    for hand in ("left", "right"):
        truth = hand_position(t_truth, hand)
        truth[300:360] = np.nan
        ours = hand_position(t_ours + offset, hand)
        ours[50:60] = np.nan
        pairs.append((t_ours, ours, t_truth, truth))
    assert estimate_time_offset(pairs, 60.0, 5.0).offset_s == pytest.approx(offset, abs=0.01)


@pytest.mark.parametrize("with_scale,scale", [(False, 1.0), (True, 1.07), (True, 0.93)])
def test_umeyama_recovers_rotation_translation_scale(with_scale, scale):
    rng = np.random.default_rng(3)
    source = rng.normal(size=(200, 3))
    R = Rotation.from_rotvec([0.9, -2.1, 0.3]).as_matrix()
    t = np.array([0.3, 2.75, 1.22])
    target = scale * source @ R.T + t
    fit = umeyama(source, target, with_scale=with_scale)
    np.testing.assert_allclose(fit.rotation, R, atol=1e-10)
    np.testing.assert_allclose(fit.translation, t, atol=1e-10)
    assert fit.scale == pytest.approx(scale, abs=1e-10)
    assert np.linalg.det(fit.rotation) == pytest.approx(1.0)


def test_umeyama_with_noise_and_reflection_safety():
    rng = np.random.default_rng(4)
    source = rng.normal(size=(500, 3))
    R = Rotation.from_rotvec([0.1, 0.2, 3.0]).as_matrix()
    target = 1.1 * source @ R.T + 5 + rng.normal(scale=0.01, size=source.shape)
    fit = umeyama(source, target, with_scale=True)
    assert np.degrees(Rotation.from_matrix(fit.rotation.T @ R).magnitude()) < 0.2
    assert fit.scale == pytest.approx(1.1, abs=2e-3)
    mirrored = source * [1, 1, -1]
    assert np.linalg.det(umeyama(source, mirrored).rotation) == pytest.approx(1.0)


def test_umeyama_refuses_degenerate_input():
    with pytest.raises(ValueError, match="collinear"):
        umeyama(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]))
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))


def test_similarity_inverse_and_rotation():
    T = SimilarityTransform(Rotation.from_rotvec([0.3, 0.2, 0.1]).as_matrix(), np.array([1.0, 2, 3]), 1.2)
    p = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(T.inverse().apply(T.apply(p)), p, atol=1e-12)
    np.testing.assert_allclose(T.matrix() @ np.append(p[0], 1), np.append(T.apply(p[0]), 1), atol=1e-12)


@pytest.mark.parametrize("suffix", [".json", ".npy", ".txt", ".yaml"])
def test_load_known_transform(tmp_path, suffix):
    T = SimilarityTransform(Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix(), np.array([0.5, -1, 2]), 1.0)
    path = tmp_path / f"T{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps({"matrix": T.matrix().tolist()}))
    elif suffix == ".npy":
        np.save(path, T.matrix())
    elif suffix == ".yaml":
        path.write_text("matrix:\n" + "".join(f"  - {row.tolist()}\n" for row in T.matrix()))
    else:
        np.savetxt(path, T.matrix())
    loaded = load_transform(path)
    np.testing.assert_allclose(loaded.matrix(), T.matrix(), atol=1e-12)


def test_load_transform_rejects_non_rotation(tmp_path):
    path = tmp_path / "bad.txt"
    matrix = np.eye(4)
    matrix[0, 1] = 0.5
    np.savetxt(path, matrix)
    with pytest.raises(ValueError, match="rotation"):
        load_transform(path)


def test_resampling_keeps_gaps():
    t = np.arange(6.0)
    p = np.stack([t, 2 * t, -t], axis=1)
    p[3] = np.nan
    query = np.array([0.5, 2.5, 3.0, 3.5, 4.0, 4.25, 5.0, 5.5])
    out, ok = resample_positions(t, p, query)
    np.testing.assert_array_equal(ok, [True, False, False, False, True, True, True, False])
    np.testing.assert_allclose(out[ok][:, 0], [0.5, 4.0, 4.25, 5.0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_resampling_matches_the_plain_reference(seed):
    """Random irregular clocks with gaps and queries inside, outside and exactly on samples."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.01, 0.05, 80))
    p = rng.normal(size=(80, 3))
    p[rng.random(80) < 0.2] = np.nan
    R = Rotation.random(80, random_state=seed).as_matrix()
    R[rng.random(80) < 0.2] = np.nan
    query = np.concatenate([rng.uniform(t[0] - 0.1, t[-1] + 0.1, 300), t[::7]])
    out, ok = resample_positions(t, p, query)
    ref, ok_ref = plain_resample_positions(t, p, query)
    np.testing.assert_array_equal(ok, ok_ref)
    np.testing.assert_allclose(out[ok], ref[ok], atol=1e-12)
    out, ok = resample_rotations(t, R, query)
    ref, ok_ref = plain_resample_rotations(t, R, query)
    np.testing.assert_array_equal(ok, ok_ref)
    np.testing.assert_allclose(out[ok], ref[ok], atol=1e-9)
    assert np.isnan(out[~ok]).all()


def test_rotation_resampling_is_slerp():
    t = np.array([0.0, 1.0, 2.0])
    R = Rotation.from_rotvec([[0, 0, 0], [0, 0, 1.0], [np.nan] * 3]).as_matrix()
    out, ok = resample_rotations(t, R, np.array([0.25, 0.5, 1.5]))
    np.testing.assert_array_equal(ok, [True, True, False])
    np.testing.assert_allclose(Rotation.from_matrix(out[:2]).as_rotvec(), [[0, 0, 0.25], [0, 0, 0.5]], atol=1e-12)


def test_time_offset_with_one_hand_holding_still():
    """Thesis "1H" movements: the left hand holds the piece still; its jitter must not pull the lag."""
    rng = np.random.default_rng(7)
    offset = 1.3
    t_truth = np.arange(0, 20, 1 / 60)
    t_ours = np.arange(2.0, 16.0, 1 / 15) - offset
    still = np.array([-0.2, 1.0, 1.1])
    left_truth = still + rng.normal(scale=0.0004, size=(len(t_truth), 3))  # Vicon jitter
    left_ours = still + rng.normal(scale=0.004, size=(len(t_ours), 3))  # depth noise
    right_truth = hand_position(t_truth, "right") + rng.normal(scale=0.0004, size=(len(t_truth), 3))
    right_ours = hand_position(t_ours + offset, "right") + rng.normal(scale=0.004, size=(len(t_ours), 3))
    pairs = [(t_ours, left_ours, t_truth, left_truth), (t_ours, right_ours, t_truth, right_truth)]
    assert estimate_time_offset(pairs, 60.0, 5.0).offset_s == pytest.approx(offset, abs=0.03)


def test_robust_umeyama_ignores_gross_errors():
    """Depth read on the background throws some of our samples a metre away; the frame must not tilt."""
    from handtraj.tensorpipe.evaluate.align import robust_umeyama

    rng = np.random.default_rng(8)
    source = rng.normal(scale=0.2, size=(400, 3))
    R = Rotation.from_rotvec([0.4, -1.0, 2.0]).as_matrix()
    target = source @ R.T + [0.3, 2.7, 1.2] + rng.normal(scale=0.003, size=source.shape)
    broken = rng.random(400) < 0.12
    source_broken = source.copy()
    source_broken[broken] += rng.normal(scale=0.8, size=(broken.sum(), 3))
    plain = umeyama(source_broken, target)
    robust, inliers = robust_umeyama(source_broken, target)
    angle = lambda fit: np.degrees(Rotation.from_matrix(fit.rotation.T @ R).magnitude())  # noqa: E731
    assert angle(plain) > 2.0
    assert angle(robust) < 0.3
    assert not inliers[broken].any() and inliers[~broken].mean() > 0.97


def masked_correlation_reference(a, b):
    """Plain loop: Pearson correlation of a[n + k] and b[n] over the n where both are finite."""
    out = {}
    for k in range(-(len(b) - 1), len(a)):
        pairs = [(a[n + k], b[n]) for n in range(len(b)) if 0 <= n + k < len(a)
                 and np.isfinite(a[n + k]) and np.isfinite(b[n])]
        if len(pairs) >= 3:
            x, y = np.array(pairs).T
            out[k] = (np.corrcoef(x, y)[0, 1] if x.std() > 0 and y.std() > 0 else np.nan, len(pairs))
        else:
            out[k] = (np.nan, len(pairs))
    return out


def test_masked_correlation_matches_plain_loop():
    from handtraj.tensorpipe.evaluate.align import masked_correlation

    rng = np.random.default_rng(9)
    a, b = rng.normal(size=40), rng.normal(size=25)
    a[rng.random(40) < 0.2] = np.nan
    b[rng.random(25) < 0.2] = np.nan
    lags, rho, count = masked_correlation(a, b)
    reference = masked_correlation_reference(a, b)
    for k, r, n in zip(lags, rho, count):
        ref_r, ref_n = reference[int(k)]
        assert n == ref_n
        if np.isfinite(ref_r):
            assert r == pytest.approx(ref_r, abs=1e-9)


def _periodic_session(offset, rng, period=2.0, sway_m=0.015):
    """Both hands alternate up/down with period ``period`` (their speed profiles repeat exactly
    every period) while the whole body sways slowly and non-periodically (shared translation,
    small speed). Returns the pairs (ours rotated into a camera frame, 60 % valid in fragments,
    5 mm noise) and the truth clock's sample spacing."""
    t_truth = np.arange(0, 18, 1 / 60)
    t_ours = np.arange(2.0, 14.0, 1 / 30) - offset  # our clock = truth clock - offset

    def motion(t, hand):
        side = 1.0 if hand == "right" else -1.0
        angle = 2 * np.pi * t / period + (0.0 if hand == "right" else np.pi)
        sway = sway_m * np.stack([np.sin(2 * np.pi * t / 5.3 + 0.4), np.sin(2 * np.pi * t / 7.1 + 1.0),
                                  np.sin(2 * np.pi * t / 6.1 + 2.0)], axis=1)
        base = np.array([0.2 * side, 1.0, 1.1])
        return base + sway + np.stack([0 * t, 0.08 * np.sin(angle), 0.04 * np.cos(angle)], axis=1)

    R = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
    pairs = []
    for hand in ("left", "right"):
        ours = (motion(t_ours + offset, hand) - [0.3, 2.7, 1.2]) @ R + rng.normal(scale=0.005, size=(len(t_ours), 3))
        fragments = (np.arange(len(t_ours)) // 12) % 5 >= 2  # 60 % valid, in 0.4 s pieces
        ours[~fragments] = np.nan
        pairs.append((t_ours, ours, t_truth, motion(t_truth, hand)))
    return pairs


def test_registration_resolves_periodic_ambiguity_of_speed_correlation():
    """A near-periodic movement gives the speed correlation near-equal peaks a period apart;
    the positions of both hands under one rigid transform pick the right one, within a sample."""
    from handtraj.tensorpipe.evaluate.align import estimate_time_offset_by_registration

    offset = 1.234
    pairs = _periodic_session(offset, np.random.default_rng(11))
    speed = estimate_time_offset(pairs, 60.0, max_offset_s=6.0)
    peaks = speed.candidates(4)
    scores = [float(np.interp(p, speed.lags_s, np.nan_to_num(speed.scores, nan=-1))) for p in peaks]
    true_peak = int(np.argmin(np.abs(np.array(peaks) - offset)))
    assert abs(peaks[true_peak] - offset) < 0.05  # the right lag is one of the speed peaks ...
    assert abs(speed.offset_s - offset) > 0.5  # ... but not the best one
    assert scores[0] - scores[true_peak] < 0.05  # they are nearly equally good: speed alone cannot tell
    found = estimate_time_offset_by_registration(pairs, 60.0, max_offset_s=6.0)
    assert found.offset_s == pytest.approx(offset, abs=1 / 60)
    (best, _), (second, _) = found.candidates(2)
    assert best == pytest.approx(offset, abs=1 / 60) and abs(second - best) > 0.9
    assert found.margin() > 0.3  # the sway a period later cannot be explained by the same transform
    low, high = found.interval(0.02)
    assert low <= offset <= high and high - low < 0.2


def test_registration_offset_without_sway_is_reported_ambiguous():
    """Exactly periodic, nothing else moving: no estimator can tell the periods apart (half a
    period later both hands' positions are a 180 degree turn of these); the margin between the
    best two candidates says so."""
    from handtraj.tensorpipe.evaluate.align import estimate_time_offset_by_registration

    pairs = _periodic_session(1.234, np.random.default_rng(12), sway_m=0.0)
    found = estimate_time_offset_by_registration(pairs, 60.0, max_offset_s=6.0)
    assert found.margin() < 0.05


def test_batched_rigid_residuals_match_umeyama_per_candidate():
    from handtraj.tensorpipe.evaluate.align import batched_rigid_residuals, trimmed_rigid_residual

    rng = np.random.default_rng(13)
    source = rng.normal(size=(50, 3))
    targets = np.stack([source @ Rotation.random(random_state=k).as_matrix().T + rng.normal(size=3)
                        + rng.normal(scale=0.05, size=(50, 3)) for k in range(4)])
    weight = (rng.random((4, 50)) > 0.3).astype(float)
    residual = batched_rigid_residuals(source, targets, weight)
    for c in range(4):
        used = weight[c] > 0
        fit = umeyama(source[used], targets[c, used])
        # every pair's distance under the fit of the weighted ones: the trimming chooses among all
        np.testing.assert_allclose(residual[c], np.linalg.norm(fit.apply(source) - targets[c], axis=1), atol=1e-9)
    # trimmed: gross outliers among the pairs do not enter the score; too few pairs -> NaN
    broken = targets.copy()
    broken[:, :5] += 1.0
    paired = np.ones((4, 50), bool)
    paired[3, 10:] = False
    rms, spread = trimmed_rigid_residual(source, broken, paired, keep=40)
    assert np.all(rms[:3] < 0.1) and np.isnan(rms[3]) and np.all(spread[:3] > 1.0)


def _turning_pull_session(offset, rng, lever_m=(0.0, 0.012, 0.02), noise_m=0.001):
    """A slow traction (each hand pulls 5 cm outwards every 3.5 s, the body sways) while the wrist
    turns out of phase with the pull. Our trajectory tracks the joint (camera frame, ``noise_m``);
    the truth is a marker fixed to the back of the hand ``lever_m`` (hand frame) from that joint,
    with the hand's orientation. Returns the pairs with the truth rotations."""
    t_truth = np.arange(0, 18, 1 / 60)
    t_ours = np.arange(2.0, 14.0, 1 / 15) - offset

    def motion(t, hand):
        side = 1.0 if hand == "right" else -1.0
        pull = 0.05 * side * (1 - np.cos(2 * np.pi * t / 3.5)) / 2
        sway = 0.01 * np.stack([np.sin(2 * np.pi * t / 5.3), np.sin(2 * np.pi * t / 7.1 + 1),
                                np.sin(2 * np.pi * t / 6.1 + 2)], axis=1)
        position = np.array([0.2 * side, 1.0, 1.1]) + sway + np.stack([pull, 0 * t, 0 * t], axis=1)
        turn = np.stack([0.35 * np.sin(2 * np.pi * t / 3.5 + 1.0), 0.2 * np.sin(2 * np.pi * t / 4.4), 0 * t + 0.3 * side], 1)
        return position, Rotation.from_rotvec(turn).as_matrix()

    camera = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
    pairs = []
    for hand in ("left", "right"):
        joint, rotation = motion(t_truth, hand)
        marker = joint + rotation @ np.asarray(lever_m)
        ours = (motion(t_ours + offset, hand)[0] - [0.3, 2.7, 1.2]) @ camera
        pairs.append((t_ours, ours + rng.normal(scale=noise_m, size=ours.shape), t_truth, marker, rotation))
    return pairs


def test_registration_models_the_marker_lever():
    """A Vicon marker sits on the back of the hand, ~2 cm from the joint centre our trajectory
    tracks (thesis Figure 57). Every turn of the hand moves it relative to our point; a plain rigid
    fit explains part of that by shifting the clock (here ~80 ms). With the truth's orientation the
    lever (constant in the hand frame) is estimated jointly with the rigid transform."""
    from handtraj.tensorpipe.evaluate.align import estimate_time_offset_by_registration

    offset = 1.234
    pairs = _turning_pull_session(offset, np.random.default_rng(21))
    plain = estimate_time_offset_by_registration(pairs, 60.0, max_offset_s=6.0, lever=False)
    without_rotations = estimate_time_offset_by_registration([p[:4] for p in pairs], 60.0, max_offset_s=6.0)
    found = estimate_time_offset_by_registration(pairs, 60.0, max_offset_s=6.0)
    assert abs(plain.offset_s - offset) > 0.05  # the bias without the lever
    assert without_rotations.offset_s == pytest.approx(plain.offset_s, abs=1e-9)  # no orientation: no lever
    assert found.offset_s == pytest.approx(offset, abs=0.01)
    assert found.score < 0.5 * plain.score  # the lever explains what the rigid fit could not


def test_registration_is_exact_without_noise_below_the_candidate_spacing():
    """Noise-free marker with a lever: the refined offset lands within a millisecond of an offset
    that is no multiple of the 1/60 s candidate spacing."""
    from handtraj.tensorpipe.evaluate.align import estimate_time_offset_by_registration

    offset = 0.6071
    pairs = _turning_pull_session(offset, np.random.default_rng(0), noise_m=0.0)
    found = estimate_time_offset_by_registration(pairs, 60.0, max_offset_s=3.0)
    assert found.offset_s == pytest.approx(offset, abs=0.001)
    assert found.score < 1e-3


def _lever_reference_rms(source, target, frames, groups, count):
    """Plain least squares (scipy) of ``target ~ R source + t + Q d_group`` over rotation vector,
    translation and levers: the RMS residual at the optimum."""
    from scipy.optimize import least_squares

    def residual(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        d = x[6:].reshape(count, 3)
        return (source @ R.T + x[3:6] + np.einsum("nij,nj->ni", frames, d[groups]) - target).ravel()

    start = np.zeros(6 + 3 * count)
    start[:3] = Rotation.from_matrix(umeyama(source, target).rotation).as_rotvec()
    solution = least_squares(residual, start, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    return float(np.sqrt(np.mean(solution.fun.reshape(-1, 3) ** 2) * 3))


@pytest.mark.parametrize("second_group_has_lever", [True, False])
def test_lever_fit_matches_plain_least_squares(second_group_has_lever):
    from handtraj.tensorpipe.evaluate.align import batched_rigid_residuals

    rng = np.random.default_rng(17)
    n = 120
    source = rng.normal(scale=0.1, size=(n, 3))
    groups = np.repeat([0, 1], n // 2)
    frames = Rotation.from_rotvec(rng.normal(scale=0.6, size=(n, 3))).as_matrix()
    if not second_group_has_lever:
        frames[groups == 1] = 0.0  # a point without orientation: no lever
    levers = np.array([[0.01, -0.02, 0.015], [-0.02, 0.0, 0.01]])
    R = Rotation.from_rotvec([0.4, -1.0, 2.0]).as_matrix()
    target = source @ R.T + [0.3, 2.7, 1.2] + np.einsum("nij,nj->ni", frames, levers[groups])
    target += rng.normal(scale=0.002, size=target.shape)
    weight = np.ones((1, n))
    # a wide prior: the ridge is negligible and the fit is the plain least-squares optimum
    residual = batched_rigid_residuals(source, target[None], weight, frames[None], groups, lever_prior_m=10.0,
                                       iterations=30)
    rms = float(np.sqrt(np.mean(residual ** 2)))
    assert rms == pytest.approx(_lever_reference_rms(source, target, frames, groups, 2), rel=1e-3)
    assert rms < 0.004  # the levers are found: the noise, 2 mm per axis (without them: centimetres)
    plain = batched_rigid_residuals(source, target[None], weight)
    assert np.sqrt(np.mean(plain ** 2)) > 0.01


def test_batched_similarity_matches_umeyama_with_scale():
    from handtraj.tensorpipe.evaluate.align import batched_rigid_residuals

    rng = np.random.default_rng(19)
    source = rng.normal(size=(60, 3))
    target = 1.08 * source @ Rotation.from_rotvec([0.2, 0.5, -0.3]).as_matrix().T + 2.0
    target = target + rng.normal(scale=0.01, size=target.shape)
    fit = umeyama(source, target, with_scale=True)
    residual = batched_rigid_residuals(source, target[None], np.ones((1, 60)), with_scale=True)[0]
    np.testing.assert_allclose(residual, np.linalg.norm(fit.apply(source) - target, axis=1), atol=1e-9)


def test_rotation_nlerp_matches_slerp_between_dense_samples():
    from handtraj.tensorpipe.evaluate.align import continuous_quaternions, resample_rotations_nlerp

    t = np.arange(0, 5, 1 / 60)
    R = Rotation.from_rotvec(np.stack([np.sin(t), 0.5 * np.cos(2 * t), 3.0 + 0 * t], axis=1)).as_matrix()
    R[100:105] = np.nan  # a gap stays a gap
    query = np.random.default_rng(2).uniform(0, 4.9, 500)
    fast, ok_fast = resample_rotations_nlerp(t, continuous_quaternions(R), query)
    slow, ok_slow = resample_rotations(t, R, query)
    np.testing.assert_array_equal(ok_fast, ok_slow)
    angle = Rotation.from_matrix(np.swapaxes(fast[ok_fast], 1, 2) @ slow[ok_slow]).magnitude()
    assert np.degrees(angle).max() < 1e-3


def test_registration_keeps_samples_where_the_truth_orientation_is_missing():
    """A segment missing for 20 % of the capture: those samples pair without their lever (none
    is dropped, so the overlap rule still holds), the rest carry it, and the offset is found
    within a few milliseconds (the lever-free fit is ~80 ms off on this movement)."""
    from handtraj.tensorpipe.evaluate.align import estimate_time_offset_by_registration

    offset = 1.234
    pairs = _turning_pull_session(offset, np.random.default_rng(21))
    gappy = []
    for t_ours, ours, t_truth, marker, rotation in pairs:
        rotation = rotation.copy()
        rotation[(np.arange(len(t_truth)) // 30) % 10 < 2] = np.nan  # 1 s gaps, 20 % of the time
        gappy.append((t_ours, ours, t_truth, marker, rotation))
    found = estimate_time_offset_by_registration(gappy, 60.0, max_offset_s=6.0)
    assert found.offset_s == pytest.approx(offset, abs=0.01)
    assert found.pairs.max() == sum(np.isfinite(p[1]).all(axis=1).sum() for p in pairs)  # nothing dropped
