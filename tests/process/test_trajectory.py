"""The trajectory stage (process/trajectory.py): RTS on the real frame times beats its input,
measurement noise from the lifting's evidence, the gripper columns, the thesis preset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handtraj.kernels.itp import SOURCE_CLOSEST_POINT, SOURCE_MEASURED, SOURCE_MISSING
from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.process.trajectory import joint_variance, trajectories_from_keypoints


def output_at_frames(out, t, hand):
    """Output positions of one hand interpolated (100 Hz, linear) at the frame times."""
    times = out.t.numpy()
    valid = out.valid[:, hand].numpy()
    return np.stack([np.interp(t, times[valid], out.position[valid, hand, k].numpy()) for k in range(3)], -1)


def test_rts_output_is_closer_to_the_truth_than_its_input(scene):
    rng = np.random.default_rng(0)
    truth = torch.from_numpy(scene.points)
    noisy = truth + torch.from_numpy(rng.normal(0, 0.006, truth.shape))
    valid = torch.ones(truth.shape[:-1], dtype=torch.bool)
    source = torch.full(valid.shape, SOURCE_MEASURED, dtype=torch.int8)
    stages = trajectories_from_keypoints(noisy, valid, scene.t, source=source)
    inner = slice(3, -3)
    for hand in (0, 1):
        out = output_at_frames(stages.output, scene.t, hand)[inner]
        true_p = scene.points[inner, hand, 5]
        raw = np.linalg.norm(noisy.numpy()[inner, hand, 5] - true_p, axis=-1).mean()
        assert np.linalg.norm(out - true_p, axis=-1).mean() < 0.8 * raw
    assert stages.orientation_method == ("palm", "palm")
    assert stages.raw_position_sigma[0, 0] == pytest.approx(0.006)


def test_noise_follows_the_lifting_evidence():
    cfg = load_processing_config()
    valid = torch.ones(3, 2, 21, dtype=torch.bool)
    valid[2, 1, 4] = False
    source = torch.full((3, 2, 21), SOURCE_MEASURED, dtype=torch.int8)
    source[1] = SOURCE_CLOSEST_POINT
    source[2, 1, 4] = SOURCE_MISSING
    variance = joint_variance(valid, cfg, source)
    table = cfg.filter.source_sigma_m
    assert float(variance[0, 0, 0]) == pytest.approx(table["measured"] ** 2)
    assert float(variance[1, 0, 0]) == pytest.approx(table["closest_point"] ** 2)
    assert table["closest_point"] > table["measured"]
    assert variance[2, 1, 4] == float("inf")
    given = torch.full((3, 2, 21), float("nan"), dtype=torch.float64)
    given[0, 0, 0] = 0.002
    variance = joint_variance(valid, cfg, source, given)
    assert float(variance[0, 0, 0]) == pytest.approx(0.002 ** 2) and float(variance[0, 0, 1]) == pytest.approx(table["measured"] ** 2)


def test_aperture_and_grasp_on_the_output_clock(scene):
    points = torch.from_numpy(scene.points).clone()
    F = points.shape[0]
    # thumb tip closes on the index tip and opens again: 8 cm -> 2 cm -> 8 cm
    opening = torch.from_numpy(0.05 + 0.03 * np.cos(2 * np.pi * (scene.t - scene.t[0]) / (scene.t[-1] - scene.t[0])))
    direction = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    points[:, :, 4] = points[:, :, 8] + opening[:, None, None] * direction
    valid = torch.ones(points.shape[:-1], dtype=torch.bool)
    stages = trajectories_from_keypoints(points, valid, scene.t)
    np.testing.assert_allclose(stages.raw_aperture[:, 0].numpy(), opening.numpy(), atol=1e-12)  # exact per frame
    out = stages.output
    assert out.aperture.shape == out.valid.shape and out.grasp.dtype == torch.bool
    ok = out.valid[:, 0] & torch.isfinite(out.aperture[:, 0])
    expected = np.interp(out.t.numpy(), scene.t, opening.numpy())
    assert np.abs(out.aperture[ok, 0].numpy() - expected[ok.numpy()]).max() < 0.002
    grasp = out.grasp[ok, 0].numpy()
    assert grasp.any() and not grasp[0] and not grasp[-1]  # closed in the middle only
    assert np.count_nonzero(np.diff(grasp.astype(int))) == 2  # one close, one open: no chatter


def test_thesis_preset_is_the_thesis_stage(scene):
    """--preset thesis: the triple and the causal 1 Hz Butterworth, which lags a moving hand."""
    points = torch.from_numpy(scene.points)
    valid = torch.ones(points.shape[:-1], dtype=torch.bool)
    thesis = trajectories_from_keypoints(points, valid, scene.t, load_processing_config(preset="thesis"))
    ours = trajectories_from_keypoints(points, valid, scene.t)
    assert thesis.orientation_method == ("triple", "triple")
    inner = slice(5, -5)
    error = {}
    for name, stages in (("thesis", thesis), ("ours", ours)):
        out = output_at_frames(stages.output, scene.t, 1)[inner]
        error[name] = np.linalg.norm(out - scene.points[inner, 1, 5], axis=-1).mean()
    assert error["ours"] < 0.001 < error["thesis"]


def test_one_euro_is_the_kernel_on_the_raw_frames(scene):
    """filter.method one-euro: each hand's raw positions filtered by the One Euro kernel at the
    real frame times, then resampled like the RTS output; no process-noise search."""
    from handtraj.kernels.one_euro import one_euro

    rng = np.random.default_rng(1)
    noisy = torch.from_numpy(scene.points) + torch.from_numpy(rng.normal(0, 0.004, scene.points.shape))
    valid = torch.ones(noisy.shape[:-1], dtype=torch.bool)
    cfg = load_processing_config(overrides={"filter": {"method": "one-euro"}})
    stages = trajectories_from_keypoints(noisy, valid, scene.t, cfg)
    f = cfg.filter
    expected = one_euro(noisy[:, 1, 5].T, torch.from_numpy(scene.t), f.one_euro_min_cutoff_hz, f.one_euro_beta,
                        f.one_euro_derivative_cutoff_hz).T.numpy()
    clock = stages.filtered.t.numpy()  # the uniform clock: linear between the filtered frames
    ok = stages.filtered.valid[:, 1].numpy()
    resampled = np.stack([np.interp(clock, scene.t, expected[:, k]) for k in range(3)], -1)
    np.testing.assert_allclose(stages.filtered.position[ok, 1].numpy(), resampled[ok], atol=1e-9)
    assert stages.filter_psd is None and bool(stages.output.valid.any())


def test_rts_reports_the_process_noise_it_chose(scene):
    """Offline RTS picks a PSD per hand (per hand and axis for positions) from the grid around the
    configured one, and a measurement-noise scale per hand (positions down from the lifting's
    sigma to 1 / noise_search^2 of its variance; orientations keep the palm fit's); causal
    keeps the configured PSDs and the lifting's sigma."""
    rng = np.random.default_rng(2)
    noisy = torch.from_numpy(scene.points) + torch.from_numpy(rng.normal(0, 0.006, scene.points.shape))
    valid = torch.ones(noisy.shape[:-1], dtype=torch.bool)
    cfg = load_processing_config()
    chosen = trajectories_from_keypoints(noisy, valid, scene.t, cfg).filter_psd
    f = cfg.filter
    for key, configured in (("position", f.acceleration_psd), ("orientation", f.angular_acceleration_psd)):
        values = np.asarray(chosen[key])
        assert values.shape == ((2, 3) if key == "position" else (2,))
        assert np.all((configured / f.psd_search * 0.999 <= values) & (values <= configured * f.psd_search * 1.001))
        # positions: the lifting's sigma is the upper end; orientations keep the palm fit's
        low, high = (f.noise_search ** -2, 1.0) if key == "position" else (1.0, 1.0)
        scales = np.asarray(chosen["noise_scale"][key])
        assert scales.shape == ((2, 3) if key == "position" else (2,))  # positions: per axis (line test)
        assert np.all((scales >= low * 0.999) & (scales <= high * 1.001))
    causal = trajectories_from_keypoints(noisy, valid, scene.t, load_processing_config(overrides={"filter": {"zero_phase": False}}))
    assert causal.filter_psd["position"] == [[f.acceleration_psd] * 3] * 2
    assert causal.filter_psd["noise_scale"]["position"] == [[1.0] * 3] * 2


def _assert_same_samples(pieces, whole):
    for name in ("t", "position", "quaternion", "rotation", "rpy", "valid", "interpolated", "aperture", "grasp"):
        joined = torch.cat([getattr(piece, name) for piece in pieces])
        torch.testing.assert_close(joined, getattr(whole, name), rtol=0, atol=0, equal_nan=True, msg=name)


@pytest.mark.parametrize("method", ["rts", "one-euro", "none"])
def test_output_in_pieces_is_the_whole_output_bit_for_bit(scene, method, dtype, device):
    """output_chunks (what `process` streams into the CSVs) gives exactly the samples of the
    whole-session call: pieces of 64 samples, frames missing in runs, the grasp state carried."""
    from handtraj.tensorpipe.process.trajectory import output_chunks, resample_frames, smoothed_frames

    points = torch.from_numpy(scene.points).clone()
    opening = torch.from_numpy(0.05 + 0.03 * np.cos(6 * np.pi * (scene.t - scene.t[0]) / (scene.t[-1] - scene.t[0])))
    points[:, :, 4] = points[:, :, 8] + opening[:, None, None] * torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    valid = torch.ones(points.shape[:-1], dtype=torch.bool)
    valid[10:13, 1] = False  # a short gap (interpolated) and a long one (split)
    valid[20:32, 0] = False
    cfg = load_processing_config(overrides={"filter": {"method": method, "psd_search": 1}})
    frames = smoothed_frames(points.to(device=device, dtype=dtype), valid.to(device), scene.t, cfg)
    whole = resample_frames(frames, cfg)[2]
    pieces = list(output_chunks(frames, cfg, samples=64))
    assert len(pieces) > 3 and whole.grasp.any() and not whole.grasp.all()
    _assert_same_samples(pieces, whole)


def test_output_that_does_not_stream_comes_in_one_piece(scene):
    from handtraj.tensorpipe.process.trajectory import output_chunks, resample_frames, smoothed_frames, streams_in_time

    points = torch.from_numpy(scene.points)
    valid = torch.ones(points.shape[:-1], dtype=torch.bool)
    cfg = load_processing_config(preset="thesis")  # the Butterworth filter runs over whole segments
    assert not streams_in_time(cfg)
    frames = smoothed_frames(points, valid, scene.t, cfg)
    pieces = list(output_chunks(frames, cfg, samples=64))
    assert len(pieces) == 1
    _assert_same_samples(pieces, resample_frames(frames, cfg)[2])


def test_stage_4_in_frame_blocks_is_the_whole_session_bit_for_bit(scene, dtype, device, monkeypatch):
    """The per-frame kernels of stage 4 (palm template alignment, palm fit, triple frames and their
    variances) run on blocks of frames: blocks of 7 frames give the whole-session call's bits."""
    import dataclasses

    from handtraj.kernels import palm
    from handtraj.tensorpipe.process import trajectory

    points = torch.from_numpy(scene.points).to(device=device, dtype=dtype)
    valid = torch.ones(points.shape[:-1], dtype=torch.bool, device=device)
    valid[10:13, 1] = False
    valid[20:22, 0, 5] = False
    cfg = load_processing_config(overrides={"filter": {"psd_search": 1}})
    whole = trajectory.smoothed_frames(points, valid, scene.t, cfg)
    monkeypatch.setattr(trajectory, "FRAME_BLOCK", 7)
    monkeypatch.setattr(palm, "_FRAME_BLOCK", 7)
    blocks = trajectory.smoothed_frames(points, valid, scene.t, cfg)
    for field in dataclasses.fields(whole):
        a, b = getattr(whole, field.name), getattr(blocks, field.name)
        if isinstance(a, torch.Tensor):
            torch.testing.assert_close(b, a, rtol=0, atol=0, equal_nan=True, msg=field.name)
        else:
            assert a == b, field.name


def test_rts_follows_a_fast_motion_it_would_call_noise(scene):
    """A 3.7 Hz, 20 mm flap stored at ~12 of 30 frames/s (3 samples a cycle), 8 mm of white noise
    on joints claimed at 10 mm: the most likely constant-velocity model calls the flap noise and
    smooths it away (worse than its input); its residuals then hold a line far above the noise it
    assumed, and the stage steps that axis's PSD up until they look like it: better than its input."""
    rng = np.random.default_rng(5)
    t = np.concatenate(([0.0], np.cumsum((1 + 0.6 * rng.uniform(-1, 1, 95)) / 12.0)))
    pose = torch.from_numpy(scene.points[0]).double()  # (2, 21, 3), one still pose of both hands
    flap = 0.02 * np.sin(2 * np.pi * 3.7 * t)
    truth = pose[None].repeat(t.size, 1, 1, 1)
    truth[..., 1] += torch.from_numpy(flap)[:, None, None]
    noisy = truth + torch.from_numpy(rng.normal(0, 0.008, truth.shape))
    valid = torch.ones(truth.shape[:-1], dtype=torch.bool)
    sigma = torch.full(valid.shape, 0.01, dtype=torch.float64)
    errors = {}
    for p in (0.0, 1e-3):
        cfg = load_processing_config(overrides={"filter": {"line_test_p": p}})
        stages = trajectories_from_keypoints(noisy, valid, t, cfg, 30.0, joint_sigma_m=sigma)  # 30 Hz camera
        out = np.stack([output_at_frames(stages.output, t, hand) for hand in (0, 1)], 1)
        errors[p] = np.linalg.norm(out - truth[:, :, 5].numpy(), axis=-1)[3:-3].mean()
        steps = np.asarray(stages.filter_psd["line_test_steps"]["position"])
        assert steps.shape == (2, 3) and (bool((steps[:, 1] > 0).all()) if p else not steps.any())
    raw = np.linalg.norm(noisy[:, :, 5].numpy() - truth[:, :, 5].numpy(), axis=-1)[3:-3].mean()
    assert errors[0.0] > 1.05 * raw  # the untested most likely model smooths the flap away
    assert errors[1e-3] < 0.8 * raw


def test_blocked_stage_4_is_the_whole_session_stage(scene, dtype, device, monkeypatch):
    """Stage 4 in blocks of 5 frames (masking, joint variances, poses; the palm template from the
    complete frames' palm points, the palmar side from counts) equals the whole-session form:
    the session's masked joints and variances, estimate_palm_template and palmar_sign on them."""
    from handtraj.kernels import palm
    from handtraj.kernels.itp import SOURCE_CLOSEST_POINT
    from handtraj.tensorpipe.process import trajectory

    points = torch.from_numpy(scene.points).to(device=device, dtype=dtype).clone()
    valid = torch.ones(points.shape[:-1], dtype=torch.bool, device=device)
    valid[10:13, 1] = False
    valid[20:22, 0, 5] = False
    points[30, 0, 9] = float("nan")  # valid but not finite: masked like a missing joint
    source = torch.full(valid.shape, SOURCE_MEASURED, dtype=torch.int8, device=device)
    source[::3, :, 12] = SOURCE_CLOSEST_POINT
    sigma = torch.full(valid.shape, float("nan"), dtype=torch.float64, device=device)
    sigma[::2] = 0.004
    cfg = load_processing_config(overrides={"filter": {"psd_search": 1}})
    monkeypatch.setattr(trajectory, "FRAME_BLOCK", 5)
    values, template, frames, method = trajectory._per_frame(points, valid, cfg, source, sigma)

    ok = valid & torch.isfinite(points).all(-1)
    masked = torch.where(ok.unsqueeze(-1), points, float("nan")).movedim(0, 1)
    variance = joint_variance(ok, cfg, source, sigma).movedim(0, 1).to(dtype)
    index = list(palm.PALM_KEYPOINTS)
    whole_template, whole_frames = palm.estimate_palm_template(masked[:, :, index], ok.movedim(0, 1)[:, :, index])
    torch.testing.assert_close(template, whole_template, rtol=0, atol=0, equal_nan=True)
    assert torch.equal(frames, whole_frames) and method == ("palm", "palm")
    sign = palm.palmar_sign(masked, ok.movedim(0, 1), torch.tensor(palm.PALMAR_SIGN, dtype=dtype, device=device))
    axes, _ = palm.palm_axes(template, sign)
    rotation, _, rotation_var, _ = palm.fit_palm(masked[:, :, index], variance[:, :, index],
                                                 template.unsqueeze(1), axes.unsqueeze(1))
    torch.testing.assert_close(values["rotation"], rotation, rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(values["rotation_var"], rotation_var, rtol=0, atol=0, equal_nan=True)
    k = cfg.trajectory.position_keypoint
    torch.testing.assert_close(values["position"], masked[:, :, k], rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(values["position_var"], variance[:, :, k], rtol=0, atol=0, equal_nan=True)
    # frames first in memory, as the whole-session views of the joints are (keypoints3d.npz's layout)
    assert values["position"].movedim(0, 1).is_contiguous() and values["position_var"].movedim(0, 1).is_contiguous()


def test_rts_follows_a_fast_turn_it_would_call_noise(scene):
    """A 3 Hz, 25 deg wrist flap stored at ~12 frames/s, 5 mm of white noise on joints claimed at
    10 mm (the palm fit's rotation variance an upper end of the noise, as the lifting's widened
    sigma makes it): the most likely orientation model averages the flap away, the line test on
    the orientation's residuals steps its PSD up, and the smoothed turn is nearer the truth."""
    from handtraj.kernels.kalman import rotation_difference
    from handtraj.kernels.orientation import rotation_to_quaternion
    from handtraj.kernels.palm import palm_axes
    from handtraj.tensorpipe.process.trajectory import smoothed_frames

    rng = np.random.default_rng(7)
    t = np.concatenate(([0.0], np.cumsum((1 + 0.6 * rng.uniform(-1, 1, 95)) / 12.0)))
    pose = torch.from_numpy(scene.points[0]).double()  # (2, 21, 3)
    angle = torch.from_numpy(np.radians(25.0) * np.sin(2 * np.pi * 3.0 * t))
    wrist = pose[:, :1]
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    turn = torch.stack((torch.stack((c, zero, s), -1), torch.stack((zero, one, zero), -1),
                        torch.stack((-s, zero, c), -1)), -2)  # (T, 3, 3) about the camera's y
    truth = wrist[None] + torch.einsum("tij,hkj->thki", turn, pose - wrist)
    noisy = truth + torch.from_numpy(rng.normal(0, 0.005, truth.shape))
    valid = torch.ones(truth.shape[:-1], dtype=torch.bool)
    sigma = torch.full(valid.shape, 0.01, dtype=torch.float64)
    errors, steps = {}, {}
    reference = smoothed_frames(truth, valid, t, load_processing_config(overrides={"filter": {"method": "none"}}))
    for p in (0.0, 1e-3):
        cfg = load_processing_config(overrides={"filter": {"line_test_p": p}})
        frames = smoothed_frames(noisy, valid, t, cfg, joint_sigma_m=sigma)
        error = rotation_difference(frames.quaternion_s, reference.quaternion).norm(dim=-1)  # (2, F)
        errors[p] = float(np.degrees(error[:, 3:-3].mean()))
        steps[p] = np.asarray(frames.filter_psd["line_test_steps"]["orientation"])
    raw = float(np.degrees(rotation_difference(
        smoothed_frames(noisy, valid, t, load_processing_config(overrides={"filter": {"method": "none"}}),
                        joint_sigma_m=sigma).quaternion, reference.quaternion).norm(dim=-1)[:, 3:-3].mean()))
    assert not steps[0.0].any() and bool((steps[1e-3] > 0).all()), steps
    assert errors[0.0] > raw, (errors, raw)  # the untested most likely model averages the flap away
    assert errors[1e-3] < errors[0.0] and errors[1e-3] < raw, (errors, raw)
