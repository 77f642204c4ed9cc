"""The trajectory stage of ``tensorpipe process``: 3D keypoints over time to 6-DoF hand trajectories.

Stages 4-8 of :mod:`.pipeline`, :func:`trajectories_from_keypoints` is the tensor API; it is
:func:`smoothed_frames` (stages 4-5, per session frame) then :func:`resample_frames` (stages 6-8).
:func:`output_chunks` gives the output clock in pieces of any range, bit for bit the samples of
the whole call, because every output sample depends only on frames near it (not so for the
Butterworth filter and cubic upsampling, which then come in one piece):

4. **Per frame** (camera frame): position = ``trajectory.position`` (keypoint
   ``position_keypoint``, or the fitted palm's centre); orientation = the person's palm template
   fitted by weighted Kabsch (``trajectory.orientation_method: palm``, kernels/palm.py) or the
   thesis triple; thumb-index aperture (kernels/gripper.py). Each gets a measurement variance
   from the lifting's evidence: the per-joint ``joint_sigma_m`` when the lifting gives one, else a
   sigma per joint ``source`` (``filter.source_sigma_m``).
5. **Filter** (``filter.method``):
   ``rts`` (default) runs on the *raw frames at their real timestamps*, before any resampling: the
   per-frame variances belong to those samples, a frame missing is a missing measurement (not an
   interpolated one that the filter would trust), and irregular spacing is part of the model.
   Positions and aperture by a constant-velocity (or -acceleration) Kalman filter and RTS
   smoother, orientations by its error-state form on SO(3) (kernels/kalman.py); offline, each
   hand's process noise (per axis for positions) and measurement-noise scale are the most likely
   pair of a log grid around the configured PSD (``filter.psd_search``) and of the lifting's
   sigma (``filter.noise_search``: positions from the lifting's joint sigma down, kept unless a
   likelihood-ratio test rejects it; orientations keep the palm fit's), under a Huber likelihood;
   then where a hand's smoother residuals hold a line above the noise assumed
   (``filter.line_test_p``, :func:`~handtraj.kernels.kalman.residual_line_false_alarm`), its
   position axes (and aperture) step towards following their input (:func:`_until_residuals_pass`),
   and its orientation's PSD up the grid (:func:`_rotation_until_residuals_pass`).
   The forward filter alone with ``filter.zero_phase: false`` (online use; configured PSDs, the
   lifting's sigma). ``one-euro``: the causal One Euro filter (kernels/one_euro.py) on the same raw frames, positions per coordinate, orientations on SO(3).
   ``butterworth`` filters on the uniform clock (after stage 6), zero-phase or the thesis' lfilter.
6. **Resample** onto a uniform clock from the real timestamps; gaps up to ``resample.max_gap_s``
   are interpolated, longer ones split the trajectory.
7. **Upsample** to ``upsample.rate_hz``: positions linear or cubic, rotations by slerp; the grasp
   state (hysteresis, ``gripper``) on that clock.
8. **Frame**: ``output.camera_to_target`` applied to positions and orientations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch import Tensor

from handtraj.tensorpipe.process.filters import lowpass_masked, smooth_quaternions
from handtraj.tensorpipe.process.spool import frame_rows
from handtraj.kernels.gripper import aperture as hand_aperture
from handtraj.kernels.gripper import grasp_state
from handtraj.kernels.hand_model import NUM_KEYPOINTS
from handtraj.kernels.itp import SOURCE_NAMES
from handtraj.kernels.kalman import (most_likely_pair, noise_grid, psd_grid, residual_line_false_alarm, rotation_difference,
                                     rotation_log_likelihood, rotation_smoother, select_noise, smooth_channels)
from handtraj.kernels.one_euro import one_euro, one_euro_rotation
from handtraj.kernels.palm import (PALM_KEYPOINTS, PALMAR_SIGN, fit_palm, palm_axes, palm_usable, palmar_counts,
                                   palmar_offsets, palmar_sign_from_counts, rotation_variance, template_from_frames)
from handtraj.kernels.orientation import (
    frames_from_keypoints,
    quaternion_multiply,
    quaternion_sign_continuity,
    quaternion_to_rotation,
    rotation_outliers,
    rotation_to_quaternion,
    rotation_to_rpy,
)
from handtraj.kernels.resample import bracket, clock_length, resample_positions, resample_rotations, uniform_clock
from handtraj.tensorpipe.config import ConfigError, ProcessingConfig, load_processing_config


def _resolve_config(config: ProcessingConfig | str | Path | None = None) -> ProcessingConfig:
    """A :class:`ProcessingConfig` from an object, a YAML file (over the defaults) or the defaults."""
    if isinstance(config, ProcessingConfig):
        return config
    return load_processing_config(config)



#: the hand frames' axes in words (README, metadata.json["frame"]["hand_axes"])
HAND_FRAME_AXES = {
    "palm": {
        "origin": "the position point (trajectory.position)",
        "z": "distal: wrist (0) towards the middle-finger MCP (9)",
        "y": "palmar: normal of the palm plane (0, 5, 17) out of the palm, orthogonal to z",
        "x": "y x z: across the palm, towards the little finger (right hand) / the thumb (left hand)",
        "fit": "per-person template of keypoints 0, 1, 5, 9, 13, 17 fitted by weighted Kabsch",
    },
    "triple": {
        "origin": "the position point (trajectory.position)",
        "z": "v(o, b): keypoint o towards keypoint b of trajectory.orientation_keypoints",
        "x": "v(o, c) x v(o, b): normal of the plane through the three keypoints",
        "y": "z x x (thesis eq. 4.1-4.5); with (0, 9, 12) and the middle finger flexed: palmar",
    },
}


@dataclass
class Trajectories:
    """Both hands' 6-DoF trajectories on one clock (time first, then hands ``(left, right)``).

    Attributes:
        t: ``(N,)`` float64 seconds (session clock).
        position: ``(N, 2, 3)`` metres in ``frame``. quaternion: ``(N, 2, 4)`` unit, w first,
            sign-continuous over time. rotation: ``(N, 2, 3, 3)`` hand axes ``[x y z]`` in ``frame``.
        rpy: ``(N, 2, 3)`` radians (roll, pitch, yaw), thesis eq. 3.6. NaN everywhere invalid.
        valid: ``(N, 2)`` bool. interpolated: ``(N, 2)`` bool, valid samples that bridge a short gap.
        frame: name of the frame of reference (``camera`` = OpenCV camera frame).
        rate_hz: the clock's rate.
        aperture: ``(N, 2)`` thumb-tip to index-tip distance, metres; NaN where unknown or not ``valid``.
        grasp: ``(N, 2)`` bool grasp state (hysteresis, ``gripper``); meaningful where ``aperture`` is finite.
    """

    t: Tensor
    position: Tensor
    quaternion: Tensor
    rotation: Tensor
    rpy: Tensor
    valid: Tensor
    interpolated: Tensor
    frame: str
    rate_hz: float
    aperture: Tensor | None = None
    grasp: Tensor | None = None


@dataclass
class TrajectoryStages:
    """Everything :func:`trajectories_from_keypoints` computed on the way (for metadata and studies).

    ``raw_*`` are per input frame (camera frame); ``uniform`` is the trajectory on the uniform
    clock before filtering, ``filtered`` after; ``output`` is the upsampled, transformed result.
    """

    raw_position: Tensor  # (F, 2, 3)
    raw_rotation: Tensor  # (F, 2, 3, 3)
    raw_valid: Tensor  # (F, 2)
    orientation_outliers: Tensor  # (F, 2) frames dropped as orientation outliers (not in raw_valid)
    uniform: Trajectories
    filtered: Trajectories
    output: Trajectories
    raw_aperture: Tensor | None = None  # (F, 2) metres, NaN
    raw_position_sigma: Tensor | None = None  # (F, 2) metres, measurement sigma per axis
    raw_rotation_sigma: Tensor | None = None  # (F, 2) radians, measurement sigma per axis
    palm_template: Tensor | None = None  # (2, 6, 3) metres, centred (NaN: not estimated)
    palm_template_frames: Tensor | None = None  # (2,) frames the template was built from (palm.palm_usable)
    orientation_method: tuple[str, str] = ("triple", "triple")  # per hand, as used (palm falls back to triple)
    #: rts: the process-noise PSDs used {position (2, 3), orientation (2,), aperture (2,)} and
    #: noise_scale {position, orientation, aperture} (2,) each: the lifting's variance times it
    filter_psd: dict | None = None


@dataclass
class FrameTrajectories:
    """Stages 4-5 per session frame (:func:`smoothed_frames`), hands first: the raw poses, the
    filtered ones (``*_s``) and what the later stages and the metadata need. ``F`` frames.

    Attributes:
        t: ``(F,)`` float64 seconds. position: ``(2, F, 3)`` metres, camera frame.
        quaternion: ``(2, F, 4)`` raw, sign-continuous. valid: ``(2, F)`` position and orientation
            both defined (no orientation outlier). aperture: ``(2, F)`` metres; aperture_ok ``(2, F)``.
        position_s, quaternion_s, aperture_s: filtered on the raw frames (``rts``, ``one-euro``;
            the raw ones otherwise), quaternions sign-continuous.
        rotation: ``(2, F, 3, 3)`` raw hand frames. outliers: ``(2, F)`` orientation outliers.
        position_var, rotation_var: ``(2, F)`` measurement variances (m^2, rad^2).
        rate_hz: the uniform clock's rate. filter_method: ``filter.active`` in effect.
    """

    t: Tensor
    position: Tensor
    quaternion: Tensor
    valid: Tensor
    aperture: Tensor
    aperture_ok: Tensor
    position_s: Tensor
    quaternion_s: Tensor
    aperture_s: Tensor
    rotation: Tensor
    outliers: Tensor
    position_var: Tensor
    rotation_var: Tensor
    rate_hz: float
    filter_method: str
    palm_template: Tensor | None = None
    palm_template_frames: Tensor | None = None
    orientation_method: tuple[str, str] = ("triple", "triple")
    filter_psd: dict | None = None


def hand_frame_metadata(stages: TrajectoryStages, config: ProcessingConfig) -> dict:
    """What metadata.json["frame"]["hand_frame"] says about the hand axes of every export."""
    methods = dict(zip(("left", "right"), stages.orientation_method))
    names = {m: ("palm" if m == "palm" else f"triple {list(config.trajectory.orientation_keypoints)}") for m in methods.values()}
    return {
        "name": {hand: names[m] for hand, m in methods.items()},
        "axes": {m: HAND_FRAME_AXES[m] for m in sorted(set(methods.values()))},
        "position": ("palm_centre" if config.trajectory.position == "palm_centre"
                     else f"keypoint {config.trajectory.position_keypoint}"),
        "palm_template_frames": {hand: int(n) for hand, n in zip(("left", "right"), stages.palm_template_frames.tolist())},
        "rotation": "R = [x y z], hand axes as columns in the output frame; quaternion w first",
    }


def check_rates(config: ProcessingConfig, resample_rate_hz: float) -> None:
    """Refuse a filter that cannot run at the resampling rate, naming the keys.

    Raises:
        ConfigError: ``filter.cutoff_hz`` at or above Nyquist of the resampling clock (Butterworth).
    """
    if config.filter.active == "butterworth" and config.filter.cutoff_hz >= resample_rate_hz / 2:
        raise ConfigError(
            f"filter.cutoff_hz {config.filter.cutoff_hz:g} Hz is at or above the Nyquist frequency "
            f"{resample_rate_hz / 2:g} Hz of the {resample_rate_hz:g} Hz resampling clock "
            "(resample.rate_hz, or the session's nominal rate); lower the cut-off or raise the rate"
        )


# ---------------------------------------------------------------------------- trajectories
def _transform(config: ProcessingConfig, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor] | None:
    if config.output.camera_to_target is None:
        return None
    matrix = torch.tensor(config.output.camera_to_target, dtype=torch.float64)
    rotation, translation = matrix[:3, :3], matrix[:3, 3]
    return rotation.to(dtype), translation.to(dtype), rotation_to_quaternion(rotation).to(dtype)


def _finish(
    t: Tensor, position: Tensor, quaternion: Tensor, valid: Tensor, interpolated: Tensor, frame: str, rate: float,
    aperture: Tensor | None = None, grasp: Tensor | None = None,
) -> Trajectories:
    """Assemble a :class:`Trajectories` from ``(2, N, *)`` hand-first tensors."""
    nan = float("nan")
    position = torch.where(valid.unsqueeze(-1), position, nan)
    quaternion = torch.where(valid.unsqueeze(-1), quaternion, nan)
    rotation = quaternion_to_rotation(quaternion)
    rpy = rotation_to_rpy(rotation)
    if aperture is not None:
        aperture = torch.where(valid, aperture, nan).movedim(0, 1)
        grasp = None if grasp is None else grasp.movedim(0, 1)
    return Trajectories(
        t=t, position=position.movedim(0, 1), quaternion=quaternion.movedim(0, 1), rotation=rotation.movedim(0, 1),
        rpy=rpy.movedim(0, 1), valid=valid.movedim(0, 1), interpolated=interpolated.movedim(0, 1),
        frame=frame, rate_hz=float(rate), aperture=aperture, grasp=grasp,
    )


def joint_variance(
    valid: Tensor, config: ProcessingConfig, source: Tensor | None = None, joint_sigma_m: Tensor | None = None
) -> Tensor:
    """Measurement variance of every 3D joint, from the lifting's evidence.

    Args:
        valid: ``(F, 2, 21)`` bool.
        config: ``filter.source_sigma_m`` gives the sigma per lifting source.
        source: ``(F, 2, 21)`` ``kernels.itp`` SOURCE_* codes; None = every valid joint ``measured``.
        joint_sigma_m: ``(F, 2, 21)`` metres, the lifting's own per-joint sigma (a fit residual);
            used where finite and positive, the source table elsewhere.

    Returns:
        ``(F, 2, 21)`` m^2, inf where the joint is not valid.
    """
    table = config.filter.source_sigma_m
    fallback = max(table.values()) if table else 0.02
    if source is None:
        sigma = torch.full(valid.shape, table.get("measured", fallback), dtype=torch.float64, device=valid.device)
    else:
        lookup = torch.full((max(SOURCE_NAMES) + 1,), fallback, dtype=torch.float64)
        for code, name in SOURCE_NAMES.items():
            lookup[code] = table.get(name, fallback)
        index = source.long().clamp_(0, max(SOURCE_NAMES))
        sigma = lookup.to(valid.device)[index]
        del index
    if joint_sigma_m is not None:
        if joint_sigma_m.shape != valid.shape:
            raise ValueError(f"joint_sigma_m must have shape {tuple(valid.shape)}, got {tuple(joint_sigma_m.shape)}")
        given = joint_sigma_m.to(device=valid.device, dtype=torch.float64)
        sigma = torch.where(torch.isfinite(given) & (given > 0), given, sigma)
        del given
    return torch.where(valid, sigma ** 2, float("inf"))


def _psd(config: ProcessingConfig) -> tuple[int, float, float]:
    f = config.filter
    if f.model == "ca":
        return 3, f.jerk_psd, f.angular_jerk_psd
    return 2, f.acceleration_psd, f.angular_acceleration_psd


#: frames per block of stage 4: the lifted joints are read, masked and turned into per-frame
#: poses this many frames at a time (every temporary over the 21 joints scales with the block)
FRAME_BLOCK = 4096


def _joint_blocks(points: Tensor, valid: Tensor, cfg: ProcessingConfig, source: Tensor | None,
                  joint_sigma_m: Tensor | None, start: int, stop: int) -> tuple[Tensor, Tensor, Tensor]:
    """Frames ``[start, stop)`` of the lifted joints as stage 4 uses them, hands first: points
    ``(2, B, 21, 3)`` NaN where not valid, valid ``(2, B, 21)`` (and finite), their measurement
    variances ``(2, B, 21)`` in the points' dtype (:func:`joint_variance`). Frame by frame, so
    each block is those rows of the whole session's arrays, bit for bit. The inputs are tensors
    or the lifting's files (``spool.DiskRows``, ``run_process`` with ``keep_arrays=False``): only
    the block's rows are read (:func:`spool.frame_rows`)."""
    p, v = frame_rows(points, start, stop), frame_rows(valid, start, stop)
    v = v & torch.isfinite(p).all(-1)
    p = torch.where(v.unsqueeze(-1), p, float("nan"))
    variance = joint_variance(v, cfg, None if source is None else frame_rows(source, start, stop),
                              None if joint_sigma_m is None else frame_rows(joint_sigma_m, start, stop))
    return p.movedim(0, 1), v.movedim(0, 1), variance.movedim(0, 1).to(p.dtype)


def _session_palm(points: Tensor, valid: Tensor, cfg: ProcessingConfig) -> tuple[Tensor, Tensor, Tensor]:
    """Stage 4's first pass, the session-wide estimates: the person's palm template and which
    side of it is palmar (kernels/palm.py), read a block of frames at a time.

    The palmar side comes from counts of the finger joints' offsets (:func:`palmar_counts`, the
    exact decision of :func:`palmar_sign`'s median); the template needs every usable frame's palm
    points (a median over them), so only those are kept: the six palm points (NaN where missing)
    of the frames with enough of them (:func:`palm_usable`), ``(2, C, 6, 3)`` for ``C`` such
    frames, not the session's 21 joints.

    Returns:
        ``template (2, 6, 3)`` (NaN: not estimated), ``frames (2,)`` int64, ``sign (2,)``.
    """
    F, dtype, device = points.shape[0], points.dtype, points.device
    palm_idx = list(PALM_KEYPOINTS)
    counts = torch.zeros(2, 3, dtype=torch.int64, device=device)
    usable_blocks = []
    for start in range(0, F, FRAME_BLOCK):
        P, V, _ = _joint_blocks(points, valid, cfg, None, None, start, start + FRAME_BLOCK)
        counts += palmar_counts(palmar_offsets(P, V))
        usable_blocks.append(palm_usable(P[:, :, palm_idx], V[:, :, palm_idx]))
    usable = torch.cat(usable_blocks, 1)  # (2, F) bool
    del usable_blocks
    n = usable.sum(-1)
    rows = max(int(n.max()), 1)
    kept = torch.full((2, rows, len(palm_idx), 3), float("nan"), dtype=dtype, device=device)
    filled = torch.zeros(2, rows, dtype=torch.bool, device=device)
    at = [0, 0]
    for start in range(0, F, FRAME_BLOCK):
        done = usable[:, start:start + FRAME_BLOCK]
        if not bool(done.any()):
            continue
        P, V, _ = _joint_blocks(points, valid, cfg, None, None, start, start + FRAME_BLOCK)
        palm = torch.where(V[:, :, palm_idx].unsqueeze(-1), P[:, :, palm_idx], float("nan"))
        for h in range(2):
            c = int(done[h].sum())
            kept[h, at[h]:at[h] + c] = palm[h][done[h]]
            filled[h, at[h]:at[h] + c] = True
            at[h] += c
    template, frames = template_from_frames(kept, filled)
    sign = palmar_sign_from_counts(counts, torch.tensor(PALMAR_SIGN, dtype=dtype, device=device), dtype)
    return template, frames, sign


def _per_frame(points: Tensor, valid: Tensor, cfg: ProcessingConfig, source: Tensor | None = None,
               joint_sigma_m: Tensor | None = None):
    """Stage 4: position, orientation, aperture and their variances per frame, hands first.

    Two passes over the lifted joints ``(F, 2, 21, ...)``, :data:`FRAME_BLOCK` frames at a time
    (:func:`_joint_blocks`): the session-wide palm estimates (:func:`_session_palm`), then the
    per-frame poses, so no array over the session's 21 joints is made beside the inputs.

    Returns a dict of ``(2, F, ...)`` tensors (position, position_var, rotation, rotation_var,
    rotation_ok, aperture, aperture_var), the palm template, its frame count and the method used per hand.
    """
    traj = cfg.trajectory
    F, dtype, device = points.shape[0], points.dtype, points.device
    palm_idx = list(PALM_KEYPOINTS)
    template, frames, sign = _session_palm(points, valid, cfg)
    axes, axes_ok = palm_axes(template, sign)
    have_palm = axes_ok & torch.isfinite(template).all(-1).all(-1)  # (2,)
    want_palm = traj.orientation_method == "palm" or traj.position == "palm_centre"
    use_palm = have_palm if want_palm else torch.zeros_like(have_palm)
    method = tuple("palm" if (traj.orientation_method == "palm" and bool(use_palm[h])) else "triple" for h in range(2))
    palm_rows = torch.tensor([m == "palm" for m in method], device=device)[:, None]
    tri = list(traj.orientation_keypoints)
    template_b, axes_b = torch.nan_to_num(template).unsqueeze(1), torch.nan_to_num(axes).unsqueeze(1)

    def empty(*tail, kind=dtype, frames_major=False):
        if frames_major:  # the memory order of a (2, F) view of the (F, 2, 21) joints (written so to the npz)
            return torch.empty((F, 2, *tail), dtype=kind, device=device).movedim(0, 1)
        return torch.empty((2, F, *tail), dtype=kind, device=device)

    keypoint = traj.position != "palm_centre"
    values = dict(position=empty(3, frames_major=keypoint), position_var=empty(frames_major=keypoint),
                  rotation=empty(3, 3), rotation_var=empty(),
                  rotation_ok=empty(kind=torch.bool), aperture=empty(), aperture_var=empty())
    for start in range(0, F, FRAME_BLOCK):
        P, V, var = _joint_blocks(points, valid, cfg, source, joint_sigma_m, start, start + FRAME_BLOCK)
        fit_rotation, centre, fit_var, fit_ok = fit_palm(P[:, :, palm_idx], var[:, :, palm_idx], template_b, axes_b)
        fit_ok = fit_ok & have_palm.unsqueeze(-1)
        triple_rotation, triple_ok = frames_from_keypoints(P, traj.orientation_keypoints)
        p_tri = P[:, :, tri]
        tri_var = rotation_variance(p_tri - p_tri.mean(-2, keepdim=True), var[:, :, tri])
        rotation = torch.where(palm_rows[..., None, None], fit_rotation, triple_rotation)
        rotation_ok = torch.where(palm_rows, fit_ok, triple_ok)
        rotation_var = torch.where(palm_rows, fit_var, tri_var)
        if traj.position == "palm_centre":
            palm_var = var[:, :, [palm_idx[r] for r in (0, 2, 3, 4, 5)]]
            centre_var = 1.0 / torch.where(torch.isfinite(palm_var), 1.0 / palm_var, 0.0).sum(-1)
            use = use_palm[:, None] & fit_ok
            position = torch.where(use[..., None], centre, float("nan"))
            position_var = torch.where(use, centre_var, float("inf"))
        else:
            k = traj.position_keypoint
            position = torch.where(V[:, :, k, None], P[:, :, k], float("nan"))
            position_var = var[:, :, k]
        ap, ap_ok = hand_aperture(P, V)
        ap_var = torch.where(ap_ok, var[:, :, 4] + var[:, :, 8], float("inf"))
        block = dict(position=position, position_var=position_var, rotation=rotation, rotation_var=rotation_var,
                     rotation_ok=rotation_ok & torch.isfinite(rotation_var), aperture=ap, aperture_var=ap_var)
        for name, value in block.items():
            values[name][:, start:start + FRAME_BLOCK] = value
    return values, template, frames, method


#: false-alarm probability at which a channel already stepped is done: its residuals' largest
#: ordinate at most the median largest ordinate of the assumed noise alone
LINE_TEST_EXIT_P = 0.5


def _until_residuals_pass(smooth, residual, variance, t: Tensor, psd: Tensor, scale: Tensor, grid: Tensor,
                          scales: Tensor, p: float, clip: float, pool_dims: tuple[int, ...] = ()):
    """Smooth; where the residuals of a channel group (``pool_dims``: e.g. the three axes of one
    hand) hold a line above the noise assumed (:func:`residual_line_false_alarm` below ``p``),
    step each channel of the group towards following its input, one grid step per round (its PSD
    up ``grid``; at the top, its noise scale down ``scales``), until its own residuals look like
    that noise alone (false alarm at least :data:`LINE_TEST_EXIT_P`: their largest ordinate no
    larger than the median largest ordinate of the noise; "not significant" would leave a found
    line mostly in place) or it has no step left. A group whose residuals pass is left as chosen.

    Args:
        smooth: ``(psd (*B,), scale (*B,)) -> smoothed``; residual: ``smoothed -> (*B, T)``
            residual; variance: ``scale -> (*B, T)`` the variance the residual is tested against;
            t: ``(T,)`` seconds.
        psd, scale: ``(*B,)`` the most likely pair (float64, CPU); grid: ``(G,)`` PSDs; scales:
            ``(S,)`` noise scales, ascending, ending at 1.
        pool_dims: dimensions of ``*B`` tested together for the first verdict.

    Returns:
        ``(smoothed, psd, scale, steps)`` with the channels' final PSD, scale and the number of
        steps each took (0: as chosen).
    """
    psd_index = torch.argmin((psd.log()[..., None] - grid.log()).abs(), -1)
    scale_index = torch.argmin((scale.log()[..., None] - scales.log()).abs(), -1)
    steps = torch.zeros_like(psd_index)
    smoothed = smooth(psd, scale)
    r, v = residual(smoothed), variance(scale)
    found = residual_line_false_alarm(r, v, t, clip=clip, pool_dims=pool_dims) < p
    while True:
        stepping = found & (residual_line_false_alarm(r, v, t, clip=clip) < LINE_TEST_EXIT_P)
        up = stepping & (psd_index < grid.numel() - 1)
        down = stepping & ~up & (scale_index > 0)
        if not bool((up | down).any()):
            return smoothed, psd, scale, steps
        psd_index, scale_index = psd_index + up.long(), scale_index - down.long()
        steps = steps + (up | down).long()
        psd = torch.where(up, grid[psd_index], psd)
        scale = torch.where(down, scales[scale_index], scale)
        smoothed = smooth(psd, scale)
        r, v = residual(smoothed), variance(scale)


def _rotation_until_residuals_pass(smooth, measured: Tensor, variance: Tensor, t: Tensor, psd: Tensor, grid: Tensor,
                                   p: float, clip: float):
    """:func:`_until_residuals_pass` for the rotations: per hand, the measured rotations' offsets
    from the smoothed ones (body-frame rotation vectors, the three axes tested together) against
    the palm fit's variance; where they hold a line above it, the hand's PSD goes up ``grid`` to
    the first value whose residuals look like that noise alone (found by bisection: each try is a
    whole smoother pass, and following more never adds a line), or the grid's top. No noise-scale
    steps: the variance is the palm fit's, shared by the axes.

    Args:
        smooth: ``psd (H,) -> (H, T, 4)`` quaternions; measured: ``(H, T, 4)``; variance: ``(H, T)``
            per-axis variance (inf: not measured); t: ``(T,)``; psd: ``(H,)``; grid: ``(G,)``.

    Returns:
        ``(smoothed, psd, steps)``: steps = grid steps each hand's PSD went up (0: as chosen).
    """
    chosen = torch.argmin((psd.log()[..., None] - grid.log()).abs(), -1)
    measured_ok = torch.isfinite(variance)

    def false_alarm(q_s: Tensor) -> Tensor:
        r = rotation_difference(q_s, torch.where(measured_ok[..., None], measured, q_s))  # (H, T, 3)
        r = torch.where(measured_ok[..., None], r, float("nan")).movedim(-1, 1)  # (H, 3, T)
        return residual_line_false_alarm(r, variance[:, None, :].expand_as(r), t, clip=clip, pool_dims=(1,))[:, 0]

    smoothed = smooth(psd)
    found = false_alarm(smoothed) < p
    if not bool(found.any()):
        return smoothed, psd, torch.zeros_like(chosen)
    # bisection on the grid index, per hand: lo fails the exit test, hi passes it (or is the top);
    # the smoothing at each hand's hi is kept, so the answer needs no pass of its own
    top = grid.numel() - 1
    lo = chosen.clone()
    hi = torch.where(found, torch.full_like(chosen, top), chosen)
    at_hi, have = smoothed.clone(), ~found  # hands without a line keep the first smoothing
    while bool(((hi - lo) > 1).any()):
        narrowing = (hi - lo) > 1
        mid = torch.where(narrowing, (lo + hi) // 2, hi)
        trial = smooth(grid[mid])
        passes = false_alarm(trial) >= LINE_TEST_EXIT_P
        to_hi = narrowing & passes
        hi = torch.where(to_hi, mid, hi)
        lo = torch.where(narrowing & ~passes, mid, lo)
        at_hi = torch.where(to_hi[:, None, None], trial, at_hi)
        have = have | to_hi
    psd = torch.where(found, grid[hi], psd)
    if not bool(have.all()):  # a hand whose answer is the grid's top, never tried
        at_hi = torch.where(have[:, None, None], at_hi, smooth(psd))
    return at_hi, psd, hi - chosen


def smoothed_frames(
    points: Tensor,
    valid: Tensor,
    timestamps: Tensor | np.ndarray,
    config: ProcessingConfig | str | Path | None = None,
    resample_rate_hz: float | None = None,
    source: Tensor | None = None,
    joint_sigma_m: Tensor | None = None,
    allocate=None,
) -> FrameTrajectories:
    """Stages 4-5 of :func:`trajectories_from_keypoints`: per raw frame, before any resampling.

    Arguments, shapes and errors as :func:`trajectories_from_keypoints` (``points``, ``valid``,
    ``source`` and ``joint_sigma_m`` may also be ``spool.DiskRows``, read a block of frames at a
    time by stage 4); ``allocate``: where the RTS smoothers keep their forward passes' per-frame
    states for the backward pass (``kernels.kalman.smooth_channels``'s ``allocate``; e.g.
    ``spool.WorkSpool.reusing_allocator()``: files, reused by the re-runs of the line test; None:
    in memory); the result holds every
    session frame's pose (raw and filtered), the input of :func:`resample_frames` and
    :func:`output_chunks`.

    Returns:
        :class:`FrameTrajectories`.
    """
    cfg = _resolve_config(config)
    if points.dim() != 4 or points.shape[1:] != (2, NUM_KEYPOINTS, 3) or valid.shape != points.shape[:-1]:
        raise ValueError(f"points must be (F, 2, 21, 3) with valid (F, 2, 21), got {tuple(points.shape)} / {tuple(valid.shape)}")
    if source is not None and source.shape != valid.shape:
        raise ValueError(f"source must have shape {tuple(valid.shape)}, got {tuple(source.shape)}")
    if isinstance(timestamps, Tensor):
        timestamps = timestamps.detach().cpu().numpy()
    t_src = torch.from_numpy(np.array(timestamps, dtype=np.float64).reshape(-1))
    F = points.shape[0]
    if t_src.shape != (F,):
        raise ValueError(f"timestamps must have shape ({F},), got {tuple(t_src.shape)}")
    if F == 0:
        raise ValueError("no frames to build trajectories from")
    if not bool(torch.isfinite(t_src).all()) or (F > 1 and not bool((t_src[1:] > t_src[:-1]).all())):
        raise ValueError("timestamps must be finite and strictly increasing")
    rate = cfg.resample.rate_hz or resample_rate_hz
    if rate is None:
        rate = 1.0 / float(torch.median(torch.diff(t_src))) if F > 1 else 15.0
    check_rates(cfg, rate)
    dtype, device = points.dtype, points.device
    if joint_sigma_m is not None and joint_sigma_m.shape != valid.shape:
        raise ValueError(f"joint_sigma_m must have shape {tuple(valid.shape)}, got {tuple(joint_sigma_m.shape)}")

    # stage 4: position, orientation and aperture per frame (camera frame), hands first (2, F, ...),
    # the joints read (masked, their variances built) a block of frames at a time
    per_frame, template, template_frames, method = _per_frame(points, valid, cfg, source, joint_sigma_m)
    # the joints are not needed past stage 4: freed here when the caller handed them over
    # (run_process with keep_arrays=False), before the filters' per-frame state is built
    del points, valid, source, joint_sigma_m
    raw_rotation_h, rotation_valid_h = per_frame["rotation"], per_frame["rotation_ok"]
    outliers_h = torch.zeros_like(rotation_valid_h)
    if cfg.trajectory.orientation_outlier_window_s > 0:
        # a flipped frame (one wrong keypoint turns the frame by 150-180 deg) would be filtered into a swing
        outliers_h = rotation_outliers(
            raw_rotation_h, rotation_valid_h, t_src.to(dtype=dtype, device=device),
            window_s=cfg.trajectory.orientation_outlier_window_s,
            max_rate_rad_s=math.radians(cfg.trajectory.max_turn_rate_deg_s),
            noise_rad=math.radians(cfg.trajectory.orientation_noise_deg),
        )
    position_h = per_frame["position"]
    position_ok = torch.isfinite(position_h).all(-1) & torch.isfinite(per_frame["position_var"])
    hand_valid = position_ok & rotation_valid_h & ~outliers_h  # (2, F)
    # sign-continuous before anything interpolates or filters them (q and -q are one rotation)
    raw_quaternion_h = quaternion_sign_continuity(rotation_to_quaternion(raw_rotation_h), hand_valid, dim=-2)
    aperture_h, aperture_ok = per_frame["aperture"], torch.isfinite(per_frame["aperture"])

    # stage 5 (rts): smoothing on the raw frames at their real times, before resampling
    method_in_effect = cfg.filter.active
    causal = not cfg.filter.zero_phase
    order, psd_position, psd_rotation = _psd(cfg)
    position_s, quaternion_s, aperture_s = position_h, raw_quaternion_h, aperture_h
    psd_used = None
    if method_in_effect == "rts" and F > 1:
        t_cpu = t_src
        z = position_h.detach().cpu().double().movedim(-1, 1)  # (2, 3, F)
        pos_var = torch.where(position_ok, per_frame["position_var"], float("inf")).detach().cpu().double()
        pos_var = pos_var.unsqueeze(1).expand_as(z)
        rot_var = torch.where(hand_valid, per_frame["rotation_var"], float("inf")).detach().cpu().double()
        q_meas = torch.where(hand_valid.unsqueeze(-1), raw_quaternion_h, float("nan")).detach().cpu().double()
        ap_var = torch.where(aperture_ok, per_frame["aperture_var"], float("inf")).detach().cpu().double()
        gate = cfg.filter.outlier_gate
        # one degree of freedom: the 3-dof gate's tail probability at 1 dof (p = 0.001 -> 10.8 of 16.3)
        ap_gate = None if gate is None else gate * 10.83 / 16.27
        psd_position_h = torch.full((2, 3), psd_position, dtype=torch.float64)
        psd_rotation_h = torch.full((2,), psd_rotation, dtype=torch.float64)
        psd_aperture_h = psd_position_h[:, 0]
        ones = torch.ones(2, dtype=torch.float64)
        scale_position_h, scale_rotation_h, scale_aperture_h = ones, ones, ones
        ap_z = aperture_h.detach().cpu().double()
        if not causal and cfg.filter.psd_search * cfg.filter.noise_search > 1:
            # offline: each hand's motion strength (per axis: a hand shaking sideways hardly moves
            # up and down) and the white part of its measurement noise from its own session, the
            # most likely pair under a Huber likelihood (outliers beyond the gate neither choose
            # the model nor vanish from it), the lifting's sigma kept unless a likelihood-ratio
            # test at the gate's p = 0.001 rejects it (a 100-frame session can favour "all motion"
            # by chance). The lifting's joint sigma is the upper end of the
            # position noise: errors its motion prior carries from frame to frame are motion to
            # any smoother, and a larger white noise cannot be told from fast motion sampled a few
            # times per cycle. The causal form keeps the configured PSDs and the lifting's sigma
            # (an online filter cannot look ahead)
            grid = psd_grid(psd_position, cfg.filter.psd_search)
            scales = noise_grid(cfg.filter.noise_search)
            psd_position_h, scale_position_h = select_noise(z, pos_var, t_cpu, grid, scales, order, noise_pool_dims=(1,),
                                                            gate=gate, gate_dim=1, robust=ap_gate, keep_given=ap_gate)
            scale_position_h = scale_position_h[:, 0]
            psd_aperture_h, scale_aperture_h = select_noise(ap_z, ap_var, t_cpu, grid, scales, order, gate=ap_gate,
                                                            robust=ap_gate, keep_given=ap_gate)
            # rotations: the palm fit's sigma as given, the PSD alone, under the same Huber
            # likelihood (a noise scale searched with it, down from the sigma, made the slow scenes'
            # and the Leap recordings' orientation worse while it helped the fast ones: the line
            # test below does the latter without the former)
            rgrid = psd_grid(psd_rotation, cfg.filter.psd_search)
            G = rgrid.numel()
            # the forward pass's likelihood of each candidate, no per-frame state kept
            trial = rotation_log_likelihood(q_meas, rot_var, t_cpu, rgrid[:, None].expand(G, 2), order, robust=gate)
            psd_rotation_h, scale_rotation_h = most_likely_pair(trial[:, None], rgrid, ones[:1])
        scale_position_h = scale_position_h[:, None].expand(2, 3).clone()  # per axis from here on
        smooth_position = lambda psd, scale: smooth_channels(  # noqa: E731
            z, pos_var * scale[..., None], t_cpu, psd, order, causal, gate=gate, gate_dim=1,
            allocate=allocate)[0]
        # no gate on rotations: flipped frames are already dropped (rotation_outliers), and the
        # palm fit's rotation variance treats the palm joints' errors as independent (they err
        # together), so a gate on it would reject real turns
        smooth_rotation = lambda psd, scale: rotation_smoother(  # noqa: E731
            q_meas, rot_var * scale[:, None], t_cpu, psd, order, causal, allocate=allocate).quaternion
        smooth_aperture = lambda psd, scale: smooth_channels(  # noqa: E731
            ap_z, ap_var * scale[:, None], t_cpu, psd, order, causal, gate=ap_gate, allocate=allocate)[0]
        steps = {"position": torch.zeros(2, 3, dtype=torch.int64), "aperture": torch.zeros(2, dtype=torch.int64),
                 "orientation": torch.zeros(2, dtype=torch.int64)}
        if not causal and cfg.filter.line_test_p > 0 and cfg.filter.psd_search * cfg.filter.noise_search > 1:
            # positions and aperture: what the smoother removes must look like the noise it
            # assumed. Where a hand's residuals (its three axes together) hold a line far above
            # that noise (kernels.kalman.residual_line_false_alarm below filter.line_test_p; e.g.
            # a 3-4 Hz flap sampled ~3 times per cycle, which no integrator chain predicts, so the
            # likelihood calls it noise), each of its axes steps towards following its input (PSD
            # up the grid, then the noise scale down to a hundredth of the variance) until its
            # residuals look like that noise alone; at the grid's end it follows the input
            follow = noise_grid(max(cfg.filter.noise_search, 10.0))
            clip = math.sqrt(10.83)  # the gate's p = 0.001 at 1 dof: outliers are the gate's, not lines
            p_line = cfg.filter.line_test_p
            smoothed, psd_position_h, scale_position_h, steps["position"] = _until_residuals_pass(
                smooth_position, lambda x: z - x, lambda scale: pos_var * scale[..., None], t_cpu, psd_position_h,
                scale_position_h, psd_grid(psd_position, cfg.filter.psd_search), follow, p_line, clip, pool_dims=(1,))
            ap_s, psd_aperture_h, scale_aperture_h, steps["aperture"] = _until_residuals_pass(
                smooth_aperture, lambda a: ap_z - a, lambda scale: ap_var * scale[:, None], t_cpu, psd_aperture_h,
                scale_aperture_h, psd_grid(psd_position, cfg.filter.psd_search), follow, p_line, clip)
        else:
            smoothed = smooth_position(psd_position_h, scale_position_h)
            ap_s = smooth_aperture(psd_aperture_h, scale_aperture_h)
        # rotations: the same test, per hand on the three axes of the measured rotations' offsets
        # from the smoothed ones, stepping the PSD only (the variance is the palm fit's). Its null
        # needs the assumed variance to be an upper end of the white noise: the lifting's joint
        # sigma widens with its reprojection residual, which makes the palm fit's rotation variance
        # conservative on lifted joints (z rot 0.36-0.47, docs/benchmarks.md); a 1.5 Hz torsion and
        # a 3 Hz flap were otherwise smoothed to 19 deg where the frames alone are 11 and 10 deg off
        if not causal and cfg.filter.line_test_p > 0 and cfg.filter.psd_search * cfg.filter.noise_search > 1:
            quaternion_s, psd_rotation_h, steps["orientation"] = _rotation_until_residuals_pass(
                lambda psd: smooth_rotation(psd, scale_rotation_h), q_meas, rot_var * scale_rotation_h[:, None], t_cpu,
                psd_rotation_h, psd_grid(psd_rotation, cfg.filter.psd_search), cfg.filter.line_test_p,
                math.sqrt(10.83))
        else:
            quaternion_s = smooth_rotation(psd_rotation_h, scale_rotation_h)
        psd_used = {"position": psd_position_h.tolist(), "orientation": psd_rotation_h.tolist(),
                    "aperture": psd_aperture_h.tolist(),
                    "noise_scale": {"position": scale_position_h.tolist(), "orientation": scale_rotation_h.tolist(),
                                    "aperture": scale_aperture_h.tolist()},
                    "line_test_steps": {k: v.tolist() for k, v in steps.items()}}
        position_s = smoothed.movedim(1, -1).to(dtype=dtype, device=device)
        quaternion_s = quaternion_s.to(dtype=dtype, device=device)
        aperture_s = ap_s.to(dtype=dtype, device=device)
    elif method_in_effect == "one-euro" and F > 1:
        f = cfg.filter
        common = dict(min_cutoff_hz=f.one_euro_min_cutoff_hz, derivative_cutoff_hz=f.one_euro_derivative_cutoff_hz,
                      max_gap_s=cfg.resample.max_gap_s)
        t_dev = t_src.to(device)
        z = torch.where(position_ok.unsqueeze(-1), position_h, float("nan")).movedim(-1, 1)  # (2, 3, F)
        position_s = one_euro(z, t_dev, beta=f.one_euro_beta, **common).movedim(1, -1)
        q_meas = torch.where(hand_valid.unsqueeze(-1), raw_quaternion_h, float("nan"))
        quaternion_s = one_euro_rotation(q_meas, t_dev, beta=f.one_euro_angular_beta, **common)
        aperture_s = one_euro(aperture_h, t_dev, beta=f.one_euro_beta, **common)

    if method_in_effect in ("rts", "one-euro"):
        quaternion_s = quaternion_sign_continuity(quaternion_s, hand_valid, dim=-2)
    return FrameTrajectories(
        t=t_src, position=position_h, quaternion=raw_quaternion_h, valid=hand_valid, aperture=aperture_h,
        aperture_ok=aperture_ok, position_s=position_s, quaternion_s=quaternion_s, aperture_s=aperture_s,
        rotation=raw_rotation_h, outliers=outliers_h, position_var=per_frame["position_var"],
        rotation_var=per_frame["rotation_var"], rate_hz=float(rate), filter_method=method_in_effect,
        palm_template=template, palm_template_frames=template_frames, orientation_method=method, filter_psd=psd_used,
    )


def trajectories_from_keypoints(
    points: Tensor,
    valid: Tensor,
    timestamps: Tensor | np.ndarray,
    config: ProcessingConfig | str | Path | None = None,
    resample_rate_hz: float | None = None,
    source: Tensor | None = None,
    joint_sigma_m: Tensor | None = None,
) -> TrajectoryStages:
    """3D keypoints over time to both hands' 6-DoF trajectories and gripper aperture (stages 4-8).

    Args:
        points: ``(F, 2, 21, 3)`` metres, camera frame, NaN where invalid.
        valid: ``(F, 2, 21)`` bool.
        timestamps: ``(F,)`` seconds, strictly increasing (real frame times, not an assumed rate).
        config: settings (object, YAML path or None for the defaults).
        resample_rate_hz: the uniform clock's rate when ``config.resample.rate_hz`` is None
            (``run_process`` passes the session's nominal rate); default: the median frame rate.
        source: ``(F, 2, 21)`` the lifting's ``kernels.itp`` SOURCE_* codes (measurement noise).
        joint_sigma_m: ``(F, 2, 21)`` the lifting's per-joint sigma in metres, when it has one.

    Returns:
        :class:`TrajectoryStages`; ``.output`` is the final :class:`Trajectories` (``(N, 2, ...)``).

    Raises:
        ValueError: bad shapes or unordered timestamps. ConfigError: cut-off above Nyquist.
    """
    cfg = _resolve_config(config)
    frames = smoothed_frames(points, valid, timestamps, cfg, resample_rate_hz, source, joint_sigma_m)
    return frame_stages(frames, *resample_frames(frames, cfg))


def frame_stages(frames: FrameTrajectories, uniform: Trajectories | None, filtered: Trajectories | None,
                 output: Trajectories | None) -> TrajectoryStages:
    """:class:`TrajectoryStages` of ``frames`` (raw arrays ``(F, 2, ...)``, frames first) and the clocks' trajectories."""
    nan = float("nan")
    hand_valid = frames.valid
    return TrajectoryStages(
        raw_position=torch.where(hand_valid.unsqueeze(-1), frames.position, nan).movedim(0, 1),
        raw_rotation=torch.where(hand_valid[..., None, None], frames.rotation, nan).movedim(0, 1),
        raw_valid=hand_valid.movedim(0, 1), orientation_outliers=frames.outliers.movedim(0, 1),
        uniform=uniform, filtered=filtered, output=output,
        raw_aperture=frames.aperture.movedim(0, 1),
        raw_position_sigma=frames.position_var.sqrt().movedim(0, 1),
        raw_rotation_sigma=frames.rotation_var.sqrt().movedim(0, 1),
        palm_template=frames.palm_template, palm_template_frames=frames.palm_template_frames,
        orientation_method=frames.orientation_method, filter_psd=frames.filter_psd,
    )


def clocks(frames: FrameTrajectories, config: ProcessingConfig) -> tuple[Tensor, Tensor]:
    """The uniform clock ``(U,)`` (``frames.rate_hz``) and the output clock ``(N,)``
    (``upsample.rate_hz``), float64 seconds, both from the first frame's time."""
    clock = uniform_clock(float(frames.t[0]), float(frames.t[-1]), frames.rate_hz)
    return clock, uniform_clock(float(clock[0]), float(clock[-1]), config.upsample.rate_hz)


def _output_clock(frames: FrameTrajectories, config: ProcessingConfig, clock: Tensor,
                  samples: tuple[int, int] | None = None) -> Tensor | int:
    """The output clock of :func:`clocks` from the uniform ``clock``: its samples ``[lo, hi)``
    (the same values; only the range made), or with ``samples`` None its length."""
    if samples is None:
        return clock_length(float(clock[0]), float(clock[-1]), config.upsample.rate_hz)
    return uniform_clock(float(clock[0]), float(clock[-1]), config.upsample.rate_hz, samples)


def streams_in_time(config: ProcessingConfig) -> bool:
    """True when every output sample depends only on frames near it (the default): linear or
    slerp interpolation after the raw-frame filters. The Butterworth filter and cubic upsampling
    run over whole segments, so :func:`output_chunks` gives their output in one piece."""
    return config.filter.active != "butterworth" and config.upsample.position_method == "linear"


def resample_frames(frames: FrameTrajectories, config: ProcessingConfig, out_range: tuple[int, int] | None = None,
                    grasp_before: Tensor | None = None) -> tuple[Trajectories, Trajectories, Trajectories]:
    """Stages 6-8: ``frames`` onto the uniform clock, filtered there (Butterworth), upsampled to
    the output clock and moved into the target frame.

    Args:
        frames: :func:`smoothed_frames`'s result.
        config: the settings it was made with.
        out_range: ``[start, stop)`` output-clock samples to compute (None = all). Only the frames
            and uniform samples these need are read; with :func:`streams_in_time` the samples equal
            those of the whole call bit for bit.
        grasp_before: ``(2,)`` bool grasp state after the output sample before ``start`` (the
            hysteresis carried from one range to the next); None = open.

    Returns:
        ``(uniform, filtered, output)`` :class:`Trajectories`; with ``out_range`` the uniform and
        filtered ones cover just the uniform samples used.
    """
    cfg = config
    rate, gap = frames.rate_hz, cfg.resample.max_gap_s
    step_gap = 1.0 / rate + 1e-6
    t_src = frames.t
    if out_range is None:
        clock, out_clock = clocks(frames, cfg)
        f_lo, f_hi, u_lo, u_hi = 0, t_src.numel(), 0, clock.numel()
    else:
        if not streams_in_time(cfg):
            raise ValueError("out_range needs a configuration whose output streams in time (streams_in_time)")
        # the uniform clock whole (frames' rate), the output clock only over the range asked for
        clock = uniform_clock(float(frames.t[0]), float(frames.t[-1]), frames.rate_hz)
        out_clock = _output_clock(frames, cfg, clock, out_range)
        # neighbours of every sample, with a second's margin (any margin >= the kernels' 1e-9 s does)
        u_lo = max(0, int(torch.searchsorted(clock, out_clock[0] - step_gap - 1.0)) - 1)
        u_hi = min(clock.numel(), int(torch.searchsorted(clock, out_clock[-1] + step_gap + 1.0)) + 1)
        f_lo = max(0, int(torch.searchsorted(t_src, clock[u_lo] - gap - 1.0)) - 1)
        f_hi = min(t_src.numel(), int(torch.searchsorted(t_src, clock[u_hi - 1] + gap + 1.0)) + 1)
    frame_part = slice(f_lo, f_hi)
    t_src, clock = t_src[frame_part], clock[u_lo:u_hi]
    position_h, hand_valid = frames.position[:, frame_part], frames.valid[:, frame_part]
    raw_quaternion_h, aperture_h = frames.quaternion[:, frame_part], frames.aperture[:, frame_part]
    aperture_ok = frames.aperture_ok[:, frame_part]
    position_s, quaternion_s = frames.position_s[:, frame_part], frames.quaternion_s[:, frame_part]
    aperture_s = frames.aperture_s[:, frame_part]
    method_in_effect = frames.filter_method
    dtype, device = position_h.dtype, position_h.device

    # stage 6: uniform clock from the real timestamps
    position_u, valid_u, interp_u = resample_positions(t_src, position_h, hand_valid, clock, gap, "linear")
    quaternion_u, _, _ = resample_rotations(t_src, raw_quaternion_h, hand_valid, clock, gap)
    aperture_u, ap_valid_u, _ = resample_positions(t_src, aperture_h.unsqueeze(-1), aperture_ok, clock, gap, "linear")
    uniform = _finish(clock, position_u, quaternion_u, valid_u, interp_u, "camera", rate, aperture_u[..., 0])

    if method_in_effect in ("rts", "one-euro"):
        position_f, _, _ = resample_positions(t_src, position_s, hand_valid, clock, gap, "linear")
        quaternion_f, _, _ = resample_rotations(t_src, quaternion_s, hand_valid, clock, gap)
        aperture_f, _, _ = resample_positions(t_src, aperture_s.unsqueeze(-1), aperture_ok, clock, gap, "linear")
    elif method_in_effect == "butterworth":
        f = cfg.filter
        position_f = lowpass_masked(position_u, valid_u, rate, f.cutoff_hz, f.order, f.zero_phase)
        quaternion_f = smooth_quaternions(quaternion_u, valid_u, rate, f.cutoff_hz, f.order, f.zero_phase)
        aperture_f = lowpass_masked(aperture_u, ap_valid_u, rate, f.cutoff_hz, f.order, f.zero_phase)
    else:
        position_f, quaternion_f, aperture_f = position_u, quaternion_u, aperture_u
    aperture_f = torch.where(ap_valid_u.unsqueeze(-1), aperture_f, float("nan"))
    filtered = _finish(clock, position_f, quaternion_f, valid_u, interp_u, "camera", rate, aperture_f[..., 0])

    # stage 7: upsample for the robot; only neighbouring samples of the uniform clock are joined
    out_rate = cfg.upsample.rate_hz
    position_o, valid_o, _ = resample_positions(clock, position_f, valid_u, out_clock, step_gap, cfg.upsample.position_method)
    quaternion_o, _, _ = resample_rotations(clock, quaternion_f, valid_u, out_clock, step_gap)
    b = bracket(clock, valid_u, out_clock, step_gap)
    interp_o = valid_o & (torch.gather(interp_u, -1, b.before) | torch.gather(interp_u, -1, b.after))
    aperture_o, ap_valid_o, _ = resample_positions(clock, aperture_f, ap_valid_u, out_clock, step_gap, "linear")
    aperture_o = aperture_o[..., 0]
    if grasp_before is None:
        grasp_o = grasp_state(aperture_o, ap_valid_o, cfg.gripper.close_m, cfg.gripper.open_m)
    else:
        # the state carried in as one decisive sample before the range (closed: 0 m; open: none)
        carried = torch.where(grasp_before, 0.0, float("nan")).to(aperture_o)[:, None]
        grasp_o = grasp_state(torch.cat((carried, aperture_o), -1), torch.cat((grasp_before[:, None], ap_valid_o), -1),
                              cfg.gripper.close_m, cfg.gripper.open_m)[:, 1:]

    # stage 8: camera -> target frame
    frame = "camera"
    transform = _transform(cfg, dtype)
    if transform is not None:
        rotation_t, translation_t, quaternion_t = (x.to(device) for x in transform)
        position_o = position_o @ rotation_t.T + translation_t
        quaternion_o = quaternion_multiply(quaternion_t, quaternion_o)
        frame = cfg.output.frame_name
    output = _finish(out_clock, position_o, quaternion_o, valid_o, interp_o, frame, out_rate, aperture_o, grasp_o)
    return uniform, filtered, output


#: output samples per piece of :func:`output_chunks` (a multiple of 64, so the pieces split the
#: kernels' vectorised loops where the whole call does: the samples stay bit for bit the same)
OUTPUT_CHUNK_SAMPLES = 1 << 15


def output_chunks(frames: FrameTrajectories, config: ProcessingConfig,
                  samples: int | None = None) -> Iterator[Trajectories]:
    """The output trajectories (stage 8's ``output`` of :func:`resample_frames`) in pieces of
    ``samples`` output-clock samples, in time order: the same samples as one whole call, in
    memory proportional to the piece. With a configuration that does not stream in time
    (:func:`streams_in_time`) the one piece is the whole output.

    Yields:
        :class:`Trajectories` ``(n, 2, ...)``, consecutive ranges of the output clock.
    """
    samples = samples or OUTPUT_CHUNK_SAMPLES
    if samples % 64:
        raise ValueError(f"samples must be a multiple of 64, got {samples}")
    if not streams_in_time(config):
        yield resample_frames(frames, config)[2]
        return
    total = _output_clock(frames, config, uniform_clock(float(frames.t[0]), float(frames.t[-1]), frames.rate_hz))
    grasp = torch.zeros(2, dtype=torch.bool, device=frames.position.device)
    for start in range(0, total, samples):
        piece = resample_frames(frames, config, (start, min(start + samples, total)), grasp)[2]
        grasp = piece.grasp[-1]
        yield piece
