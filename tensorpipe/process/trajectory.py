"""The trajectory stage of ``tensorpipe process``: 3D keypoints over time to 6-DoF hand trajectories.

Stages 4-8 of :mod:`.pipeline` (position and orientation per frame, uniform clock, filter,
upsampling, output frame). :func:`trajectories_from_keypoints` is the tensor API.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from handtraj.kernels.filters import lowpass_masked, smooth_quaternions
from handtraj.kernels.hand_model import NUM_KEYPOINTS
from handtraj.kernels.orientation import (
    frames_from_keypoints,
    quaternion_multiply,
    quaternion_sign_continuity,
    quaternion_to_rotation,
    rotation_outliers,
    rotation_to_quaternion,
    rotation_to_rpy,
)
from handtraj.kernels.resample import bracket, resample_positions, resample_rotations, uniform_clock
from handtraj.tensorpipe.config import ConfigError, ProcessingConfig, load_processing_config


def _resolve_config(config: ProcessingConfig | str | Path | None = None) -> ProcessingConfig:
    """A :class:`ProcessingConfig` from an object, a YAML file (over the defaults) or the defaults."""
    if isinstance(config, ProcessingConfig):
        return config
    return load_processing_config(config)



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


def check_rates(config: ProcessingConfig, resample_rate_hz: float) -> None:
    """Refuse a filter that cannot run at the resampling rate, naming the keys.

    Raises:
        ConfigError: ``filter.cutoff_hz`` at or above Nyquist of the resampling clock.
    """
    if config.filter.enabled and config.filter.cutoff_hz >= resample_rate_hz / 2:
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
    t: Tensor, position: Tensor, quaternion: Tensor, valid: Tensor, interpolated: Tensor, frame: str, rate: float
) -> Trajectories:
    """Assemble a :class:`Trajectories` from ``(2, N, *)`` hand-first tensors."""
    nan = float("nan")
    position = torch.where(valid.unsqueeze(-1), position, nan)
    quaternion = torch.where(valid.unsqueeze(-1), quaternion, nan)
    rotation = quaternion_to_rotation(quaternion)
    rpy = rotation_to_rpy(rotation)
    return Trajectories(
        t=t, position=position.movedim(0, 1), quaternion=quaternion.movedim(0, 1), rotation=rotation.movedim(0, 1),
        rpy=rpy.movedim(0, 1), valid=valid.movedim(0, 1), interpolated=interpolated.movedim(0, 1),
        frame=frame, rate_hz=float(rate),
    )


def trajectories_from_keypoints(
    points: Tensor,
    valid: Tensor,
    timestamps: Tensor | np.ndarray,
    config: ProcessingConfig | str | Path | None = None,
    resample_rate_hz: float | None = None,
) -> TrajectoryStages:
    """3D keypoints over time to both hands' 6-DoF trajectories (stages 4-8).

    Args:
        points: ``(F, 2, 21, 3)`` metres, camera frame, NaN where invalid.
        valid: ``(F, 2, 21)`` bool.
        timestamps: ``(F,)`` seconds, strictly increasing (real frame times, not an assumed rate).
        config: settings (object, YAML path or None for the defaults).
        resample_rate_hz: the uniform clock's rate when ``config.resample.rate_hz`` is None
            (``run_process`` passes the session's nominal rate); default: the median frame rate.

    Returns:
        :class:`TrajectoryStages`; ``.output`` is the final :class:`Trajectories` (``(N, 2, ...)``).

    Raises:
        ValueError: bad shapes or unordered timestamps. ConfigError: cut-off above Nyquist.
    """
    cfg = _resolve_config(config)
    if points.dim() != 4 or points.shape[1:] != (2, NUM_KEYPOINTS, 3) or valid.shape != points.shape[:-1]:
        raise ValueError(f"points must be (F, 2, 21, 3) with valid (F, 2, 21), got {tuple(points.shape)} / {tuple(valid.shape)}")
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
    points = torch.where(valid.unsqueeze(-1), points, float("nan"))

    # stage 4: position and orientation per frame (camera frame)
    k = cfg.trajectory.position_keypoint
    raw_position = points[:, :, k]
    raw_rotation, rotation_valid = frames_from_keypoints(points, cfg.trajectory.orientation_keypoints)
    outliers = torch.zeros_like(rotation_valid)
    if cfg.trajectory.orientation_outlier_window_s > 0:
        # a flipped frame (one wrong keypoint turns the frame by 150-180 deg) would be filtered into a swing
        outliers = rotation_outliers(
            raw_rotation.movedim(0, 1), rotation_valid.movedim(0, 1), t_src.to(dtype=dtype, device=device),
            window_s=cfg.trajectory.orientation_outlier_window_s,
            max_rate_rad_s=math.radians(cfg.trajectory.max_turn_rate_deg_s),
            noise_rad=math.radians(cfg.trajectory.orientation_noise_deg),
        ).movedim(0, 1)
    raw_valid = valid[:, :, k] & rotation_valid & ~outliers & torch.isfinite(raw_position).all(-1)
    # sign-continuous before anything interpolates or filters them (q and -q are one rotation)
    raw_quaternion = quaternion_sign_continuity(rotation_to_quaternion(raw_rotation), raw_valid, dim=0)

    # stage 5: uniform clock from the real timestamps (hands first: (2, F, C))
    clock = uniform_clock(float(t_src[0]), float(t_src[-1]), rate)
    hand_valid = raw_valid.movedim(0, 1)
    gap = cfg.resample.max_gap_s
    position_u, valid_u, interp_u = resample_positions(t_src, raw_position.movedim(0, 1), hand_valid, clock, gap, "linear")
    quaternion_u, _, _ = resample_rotations(t_src, raw_quaternion.movedim(0, 1), hand_valid, clock, gap)
    uniform = _finish(clock, position_u, quaternion_u, valid_u, interp_u, "camera", rate)

    # stage 6: low-pass per segment; rotations on the rotation group
    if cfg.filter.enabled:
        f = cfg.filter
        position_f = lowpass_masked(position_u, valid_u, rate, f.cutoff_hz, f.order, f.zero_phase)
        quaternion_f = smooth_quaternions(quaternion_u, valid_u, rate, f.cutoff_hz, f.order, f.zero_phase)
    else:
        position_f, quaternion_f = position_u, quaternion_u
    filtered = _finish(clock, position_f, quaternion_f, valid_u, interp_u, "camera", rate)

    # stage 7: upsample for the robot; only neighbouring samples of the uniform clock are joined
    out_rate = cfg.upsample.rate_hz
    out_clock = uniform_clock(float(clock[0]), float(clock[-1]), out_rate)
    step_gap = 1.0 / rate + 1e-6
    position_o, valid_o, _ = resample_positions(clock, position_f, valid_u, out_clock, step_gap, cfg.upsample.position_method)
    quaternion_o, _, _ = resample_rotations(clock, quaternion_f, valid_u, out_clock, step_gap)
    b = bracket(clock, valid_u, out_clock, step_gap)
    interp_o = valid_o & (torch.gather(interp_u, -1, b.before) | torch.gather(interp_u, -1, b.after))

    # stage 8: camera -> target frame
    frame = "camera"
    transform = _transform(cfg, dtype)
    if transform is not None:
        rotation_t, translation_t, quaternion_t = (x.to(device) for x in transform)
        position_o = position_o @ rotation_t.T + translation_t
        quaternion_o = quaternion_multiply(quaternion_t, quaternion_o)
        frame = cfg.output.frame_name
    output = _finish(out_clock, position_o, quaternion_o, valid_o, interp_o, frame, out_rate)
    return TrajectoryStages(raw_position, raw_rotation, raw_valid, outliers, uniform, filtered, output)
