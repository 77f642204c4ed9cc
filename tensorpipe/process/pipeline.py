"""``tensorpipe process``: a session and its 2D keypoints to filtered, resampled 6-DoF hand trajectories.

Stages (thesis 4.3, with the fixes SPEC.md asks for):

1. **Depth at keypoints**, a chunk of ``batch_frames`` frames at a time, reading only the depth
   windows around the keypoints (memory maps; a one-hour recording runs in bounded memory). Short
   2D gaps of single keypoints (``itp.gap_fill_max_s``) are interpolated in time first
   (:func:`tensorpipe.hand.fill_short_gaps`, marked ``gap_filled`` in keypoints3d.npz).
2. **Bone lengths** of this person (``itp.bone_length_model``): ``scaled_prior`` (default) = the
   configured hand times one factor, the median ratio of measured to model bones over the long
   bones (>= 40 mm: palm, proximal phalanges, thumb metacarpal; :func:`kernels.itp.estimate_hand_scale`);
   ``per_bone`` = every bone's robust median of the naive deprojection; off with
   ``itp.estimate_bone_lengths``.
3. **Lifting** to 3D: ``itp`` (exact ITP, with the pipeline's evidence: palm-checked wrist,
   surface bound, bridged chains, and a second pass that resolves root ambiguities by temporal
   continuity), ``itp-sweep`` (the thesis' 5 mm sweep) or ``naive``.
4. **Position** = keypoint ``trajectory.position_keypoint``; **orientation** = the frame of the
   triple ``trajectory.orientation_keypoints`` (eq. 4.1-4.5). A sample is valid when both exist.
5. **Resample** onto a uniform clock built from the real timestamps (``resample.rate_hz``, or the
   session's nominal rate); gaps up to ``resample.max_gap_s`` are interpolated, longer ones split.
6. **Filter**: Butterworth low-pass per segment, zero-phase by default; rotations as
   sign-continuous quaternions, renormalised (never angle by angle).
7. **Upsample** to ``upsample.rate_hz``: positions linear or cubic, rotations by slerp.
8. **Frame**: ``output.camera_to_target`` (4x4) applied to positions and orientations.

Python API for tensors (no files): :func:`lift_keypoints` (``[F, 2, 21, 3]`` keypoints + depth maps
-> 3D keypoints) and :func:`trajectories_from_keypoints` (3D keypoints + timestamps ->
:class:`Trajectories`). :func:`run_process` is the whole command.
"""

from __future__ import annotations

import logging
import math
import platform
import time
import warnings
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from handtraj.kernels.camera import PinholeCamera
from handtraj.kernels.depth import extract_windows
from handtraj.kernels.filters import lowpass_masked, smooth_quaternions
from handtraj.kernels.hand_model import FINGER_CHAINS, FINGER_NAMES, HAND_NAMES, KEYPOINT_NAMES, NUM_KEYPOINTS, PARENT
from handtraj.kernels.itp import SOURCE_NAMES, estimate_bone_lengths, estimate_hand_scale
from handtraj.kernels.orientation import (
    frames_from_keypoints,
    quaternion_multiply,
    quaternion_sign_continuity,
    quaternion_to_rotation,
    rotation_to_quaternion,
    rotation_outliers,
    rotation_to_rpy,
)
from handtraj.kernels.resample import bracket, resample_positions, resample_rotations, segments, uniform_clock
from handtraj.tensorpipe import __version__
from handtraj.tensorpipe.config import ConfigError, ProcessingConfig, load_processing_config, to_mapping
from handtraj.tensorpipe.hand import bone_lengths_tensor, fill_short_gaps, keypoint_depths, lift_from_config, neighbour_depths

from . import outputs

log = logging.getLogger(__name__)

#: plausible person / model hand size (adult hand length 0.16-0.22 m against the model's 0.19 m, with margin)
HAND_SCALE_RANGE = (0.8, 1.25)
#: ``--lifting`` choice -> ``itp.mode``
LIFTING_MODES = {"itp": "exact", "itp-sweep": "sweep", "naive": "naive"}


class ProcessError(ValueError):
    """Input that cannot be processed at all; the message says what and what to do."""


class ProcessWarning(UserWarning):
    """Input that degrades the output (hands never seen, no valid depth, ...); processing goes on."""


# ---------------------------------------------------------------------------- results
@dataclass
class LiftedKeypoints:
    """3D keypoints of both hands over frames.

    Attributes:
        points: ``(F, 2, 21, 3)`` metres, camera frame (OpenCV), NaN where invalid.
        valid: ``(F, 2, 21)`` bool.
        source: ``(F, 2, 21)`` int8, ``kernels.itp`` SOURCE_* codes.
        measured_depth: ``(F, 2, 21)`` joint-centre depth measured at each keypoint, metres, NaN.
        bone_lengths: ``(21,)`` metres used (entry ``j`` = bone ``PARENT[j] -> j``, entry 0 NaN).
        bone_length_samples: ``(21,)`` int64 frames that measured each bone (0 when not estimated).
        bone_lengths_estimated: ``(21,)`` bool, True where the bone's measurement was used (as its
            own length with ``per_bone``, as a vote for the hand scale with ``scaled_prior``).
        bone_length_scale: the person's hand size relative to the configured model
            (``scaled_prior``), None when not estimated.
    """

    points: Tensor
    valid: Tensor
    source: Tensor
    measured_depth: Tensor
    bone_lengths: Tensor
    bone_length_samples: Tensor
    bone_lengths_estimated: Tensor
    bone_length_scale: float | None = None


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


@dataclass
class ProcessResult:
    """What :func:`run_process` produced.

    Attributes:
        out_dir: the output folder (None when nothing was written).
        trajectories: the output :class:`Trajectories`.
        stages: intermediate trajectories (:class:`TrajectoryStages`).
        keypoints: :class:`LiftedKeypoints` per session frame in time order.
        timestamps: ``(F,)`` float64 seconds of those frames; positions: ``(F,)`` session positions.
        metadata: the content of metadata.json.
        warnings: degradations met on the way, in words.
    """

    out_dir: Path | None
    trajectories: Trajectories
    stages: TrajectoryStages
    keypoints: LiftedKeypoints
    timestamps: np.ndarray
    positions: np.ndarray
    metadata: dict[str, Any]
    warnings: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------- helpers
class _Notes:
    """Collects degradations: logged, kept for metadata, raised as :class:`ProcessWarning`."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def warn(self, message: str) -> None:
        self.messages.append(message)
        log.info("%s", message)  # the CLI prints them once, in its summary
        warnings.warn(message, ProcessWarning, stacklevel=3)


def resolve_config(
    config: ProcessingConfig | str | Path | None = None, lifting: str | None = None, preset: str | None = None
) -> ProcessingConfig:
    """A :class:`ProcessingConfig` from an object, a YAML file or the defaults, with ``lifting`` laid over.

    Raises:
        ConfigError: unknown keys, impossible values, unknown preset or lifting name.
    """
    if lifting is not None and lifting not in LIFTING_MODES:
        raise ConfigError(f"lifting must be one of {sorted(LIFTING_MODES)}, got {lifting!r}")
    overrides = {"itp": {"mode": LIFTING_MODES[lifting]}} if lifting is not None else None
    if isinstance(config, ProcessingConfig):
        if preset is not None:
            raise ConfigError("give either a ProcessingConfig object or a preset, not both")
        if overrides:
            config = replace(config, itp=replace(config.itp, mode=LIFTING_MODES[lifting]))
        return config
    return load_processing_config(config, preset=preset, overrides=overrides)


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


def _check_keypoints2d(keypoints: Tensor) -> None:
    if keypoints.dim() != 4 or keypoints.shape[1:] != (2, NUM_KEYPOINTS, 3):
        raise ValueError(f"keypoints must have shape (F, 2, 21, 3) (x, y, confidence), got {tuple(keypoints.shape)}")


# ---------------------------------------------------------------------------- lifting
def _estimate_person(
    uv: Tensor, measured: Tensor, confidence: Tensor, camera: PinholeCamera, config: ProcessingConfig
) -> tuple[Tensor, Tensor, Tensor, float | None]:
    """Bone lengths of this person from the measured (naive) joints: ``lengths (21,)``, ``counts
    (21,)`` samples of the bones that were used, ``used (21,)`` and the hand scale (None unless
    ``itp.bone_length_model`` is ``scaled_prior`` and estimation is on)."""
    configured = bone_lengths_tensor(config.hand, torch.float64, uv.device)
    if not config.itp.estimate_bone_lengths:
        return configured, torch.zeros(NUM_KEYPOINTS, dtype=torch.int64), torch.zeros(NUM_KEYPOINTS, dtype=torch.bool), None
    step = config.batch_frames
    naive = [lift_from_config(uv[i:i + step], measured[i:i + step], confidence[i:i + step], camera, config, mode="naive")
             for i in range(0, uv.shape[0], step)]
    points = torch.cat([n.points for n in naive]).double() if naive else uv.new_zeros((0, 2, NUM_KEYPOINTS, 3)).double()
    measured_valid = torch.cat([n.valid for n in naive]) if naive else torch.zeros((0, 2, NUM_KEYPOINTS), dtype=torch.bool)
    if config.itp.bone_length_model == "per_bone":
        estimated, counts = estimate_bone_lengths(points, measured_valid, prior=configured)
        use = torch.isfinite(estimated)
        return torch.where(use, estimated, configured), counts.cpu(), use.cpu(), None
    # one factor of the anthropometric prior, voted on by the long bones (kernels.itp.estimate_hand_scale:
    # per-bone estimates from surface depths are biased bone by bone, their median ratio is not,
    # and short bones are biased up by the joints' noise). A joint whose measured depth differs
    # from the wrist's by more than the largest hand's chain between them cannot be that joint
    # (an occluder in front, the background behind): its bones do not vote.
    reach = torch.zeros(NUM_KEYPOINTS, dtype=torch.float64, device=uv.device)
    for joint in range(1, NUM_KEYPOINTS):  # parents come first in keypoint order
        reach[joint] = reach[PARENT[joint]] + configured[joint]
    largest = HAND_SCALE_RANGE[1] * reach.to(points.dtype)
    wrist_z = points[..., :1, 2]
    measured_valid = measured_valid & measured_valid[..., :1] & ((points[..., 2] - wrist_z).abs() <= largest)
    estimated, counts = estimate_bone_lengths(points, measured_valid, prior=configured)
    scale, used = estimate_hand_scale(estimated, counts, configured, scale_range=HAND_SCALE_RANGE)
    counts = torch.where(used, counts, torch.zeros_like(counts))
    return configured * scale, counts.cpu(), used.cpu(), float(scale)


def lift_measured(
    uv: Tensor,
    measured_depth: Tensor,
    confidence: Tensor,
    camera: PinholeCamera,
    config: ProcessingConfig,
    bone_lengths: Tensor | None = None,
    batch_frames: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> LiftedKeypoints:
    """Lift 2D keypoints whose joint depths are already measured (stages 2 and 3).

    Args:
        uv: ``(F, 2, 21, 2)`` pixels (column, row), NaN where missing.
        measured_depth: ``(F, 2, 21)`` joint-centre depth in metres, NaN where not measured.
        confidence: ``(F, 2, 21)`` detector confidence.
        camera: the registered frame's intrinsics.
        config: the processing settings (``itp.mode`` selects the lifting).
        bone_lengths: ``(21,)`` metres to use as they are; None = estimate (or the configured ones
            when ``itp.estimate_bone_lengths`` is off).
        batch_frames: frames lifted at a time (default ``config.batch_frames``).
        progress: called with the number of frames done after every chunk.

    Returns:
        :class:`LiftedKeypoints` on ``uv``'s device and dtype.
    """
    if bone_lengths is None:
        lengths, counts, estimated, scale = _estimate_person(uv, measured_depth, confidence, camera, config)
    else:
        lengths = torch.as_tensor(bone_lengths, dtype=torch.float64, device=uv.device)
        if lengths.shape != (NUM_KEYPOINTS,):
            raise ValueError(f"bone_lengths must have shape (21,), got {tuple(lengths.shape)}")
        bad = torch.isfinite(lengths[1:]) & (lengths[1:] <= 0)
        if bool(bad.any()):
            raise ValueError(f"bone lengths must be positive metres, got {lengths.tolist()}")
        counts = torch.zeros(NUM_KEYPOINTS, dtype=torch.int64)
        estimated = torch.zeros(NUM_KEYPOINTS, dtype=torch.bool)
        scale = None
    step = int(batch_frames or config.batch_frames)
    window = config.itp.temporal_window_frames
    temporal = config.itp.mode == "exact" and window > 0 and uv.shape[0] > 1

    # the wrist's measured depth in the neighbouring frames: a steady wrist is not an outlier
    wrist = measured_depth[..., :1]
    wrist_prior = neighbour_depths(wrist, torch.isfinite(wrist), max(window, 2))[..., 0] if uv.shape[0] > 1 else None

    def lift_all(expected: Tensor | None, report: Callable[[int], None] | None):
        pieces = []
        for start in range(0, uv.shape[0], step):
            stop = start + step
            pieces.append(lift_from_config(
                uv[start:stop], measured_depth[start:stop], confidence[start:stop], camera, config,
                bone_lengths=lengths.to(uv.dtype), expected_depth=None if expected is None else expected[start:stop],
                wrist_prior_depth=None if wrist_prior is None else wrist_prior[start:stop],
            ))
            if report is not None:
                report(pieces[-1].points.shape[0])
        if not pieces:
            return (uv.new_zeros((0, 2, NUM_KEYPOINTS, 3)), torch.zeros((0, 2, NUM_KEYPOINTS), dtype=torch.bool, device=uv.device),
                    torch.zeros((0, 2, NUM_KEYPOINTS), dtype=torch.int8, device=uv.device))
        return tuple(torch.cat([getattr(p, name) for p in pieces]) for name in ("points", "valid", "source"))

    points, valid, source = lift_all(None, None if temporal else progress)
    if temporal:
        # second pass: where no measured depth decides between two admissible roots, the root
        # nearer the joint's depth in the neighbouring frames' first-pass solutions wins
        expected = neighbour_depths(points[..., 2], valid, window)
        points, valid, source = lift_all(expected, progress)
    return LiftedKeypoints(points, valid, source, measured_depth, lengths.cpu(), counts, estimated, scale)


def lift_keypoints(
    keypoints: Tensor,
    depth: Tensor,
    camera: PinholeCamera,
    config: ProcessingConfig | str | Path | None = None,
    lifting: str | None = None,
    bone_lengths: Tensor | None = None,
) -> LiftedKeypoints:
    """2D hand keypoints + depth maps to 3D keypoints (the Python API for learning users).

    Args:
        keypoints: ``(F, 2, 21, 3)`` x (column), y (row) in pixels of the depth image and detector
            confidence; hands ``(left, right)``; NaN (confidence 0) where missing.
        depth: ``(F, H, W)`` depth in metres (z), 0 or NaN where invalid, aligned with the pixels.
        camera: intrinsics of the depth image.
        config: settings (object, YAML path or None for the defaults).
        lifting: ``itp`` (default of the config), ``itp-sweep`` or ``naive``.
        bone_lengths: ``(21,)`` metres; None = estimate from these frames.

    Returns:
        :class:`LiftedKeypoints` (``points (F, 2, 21, 3)`` metres, camera frame) on the inputs' device.
    """
    _check_keypoints2d(keypoints)
    if depth.dim() != 3 or depth.shape[0] != keypoints.shape[0]:
        raise ValueError(f"depth must have shape (F={keypoints.shape[0]}, H, W), got {tuple(depth.shape)}")
    cfg = resolve_config(config, lifting)
    F = keypoints.shape[0]
    uv = keypoints[..., :2]
    depth = torch.nan_to_num(depth.to(keypoints.device), nan=0.0)
    windows = extract_windows(depth, uv.reshape(F, 2 * NUM_KEYPOINTS, 2), cfg.depth.window_px)
    windows = windows.reshape(F, 2, NUM_KEYPOINTS, cfg.depth.window_px, cfg.depth.window_px)
    measured, _ = keypoint_depths(windows.to(keypoints.dtype), uv, camera, cfg.depth)
    return lift_measured(uv, measured, keypoints[..., 2], camera, cfg, bone_lengths)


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
    cfg = resolve_config(config)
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


# ---------------------------------------------------------------------------- whole command
def _session_order(timestamps: np.ndarray, notes: _Notes, session_path: Path) -> np.ndarray:
    """Session positions in time order, without non-finite or duplicate timestamps."""
    positions = np.arange(len(timestamps))
    finite = np.isfinite(timestamps)
    if not finite.all():
        bad = positions[~finite]
        notes.warn(f"{session_path}: {bad.size} frame(s) have no usable timestamp (first at position {bad[0]}); they are skipped")
        positions = positions[finite]
    stamps = timestamps[positions]
    if stamps.size > 1 and not (np.diff(stamps) > 0).all():
        backwards = int((np.diff(stamps) < 0).sum())
        order = np.argsort(stamps, kind="stable")
        positions, stamps = positions[order], stamps[order]
        keep = np.concatenate(([True], np.diff(stamps) > 0))
        duplicates = int((~keep).sum())
        if backwards:
            notes.warn(f"{session_path}: frames out of time order ({backwards} backward step(s) in frames.csv); sorted by timestamp")
        if duplicates:
            notes.warn(f"{session_path}: {duplicates} frame(s) repeat an earlier timestamp; the first of each is kept")
        positions = positions[keep]
    return positions


def _default_keypoints(session_dir: Path, manifest: dict, notes: _Notes) -> Path:
    """The session's newest keypoint store; else the OpenPose folder its manifest names (``simulate``)."""
    from handtraj.tensorpipe.keypoints.store import list_stores

    if list_stores(session_dir):
        return session_dir
    named = (manifest.get("extra") or {}).get("openpose_json")
    if isinstance(named, str) and (session_dir / named).is_dir():
        notes.warn(f"{session_dir} has no keypoint store; using the OpenPose files in {session_dir / named}")
        return session_dir / named
    return session_dir  # load_keypoints says what to run


def _gather_keypoints(keypoint_set, session_len: int, order: np.ndarray, source: str) -> Tensor:
    """Keypoints ``(F, 2, 21, 3)`` for the session positions ``order``; frames without a row are missing."""
    rows = np.asarray(keypoint_set.positions, dtype=np.int64)
    if rows.size == 0:
        raise ProcessError(f"{source}: the keypoint set has no frames; run `tensorpipe detect` on the session first")
    outside = rows[(rows < 0) | (rows >= session_len)]
    if outside.size:
        raise ProcessError(
            f"{source}: keypoints name session position(s) {outside[:5].tolist()} but the session has {session_len} "
            "frames; are these the keypoints of another session?"
        )
    full = torch.full((session_len, 2, NUM_KEYPOINTS, 3), float("nan"), dtype=torch.float32)
    full[..., 2] = 0.0
    full[torch.from_numpy(rows)] = keypoint_set.keypoints.to(torch.float32).cpu()
    return full[torch.from_numpy(order)]


def measure_session_depths(
    session,
    positions: np.ndarray,
    keypoints: Tensor,
    config: ProcessingConfig,
    device: torch.device,
    dtype: torch.dtype,
    progress: Callable[[int], None] | None = None,
) -> tuple[Tensor, np.ndarray]:
    """Joint-centre depth at every keypoint (stage 1), ``batch_frames`` frames at a time.

    Only frames with at least one keypoint are read, and of those only the windows around the
    keypoints (``Session.depth_windows`` memory-maps the ``.npy`` files).

    Args:
        session: an open ``Session``. positions: ``(F,)`` session positions in time order.
        keypoints: ``(F, 2, 21, 3)`` their 2D keypoints. device, dtype: of the result.
        progress: called with the number of frames done after every chunk.

    Returns:
        ``measured (F, 2, 21)`` metres (NaN where no surface) and ``frame_ok (F,)`` bool (False
        where the depth file could not be read).
    """
    F = positions.shape[0]
    size = config.depth.window_px
    measured = torch.full((F, 2, NUM_KEYPOINTS), float("nan"), dtype=dtype, device=device)
    frame_ok = np.ones(F, dtype=bool)
    present = (torch.isfinite(keypoints[..., :2]).all(-1) & (keypoints[..., 2] > 0)).any(-1).any(-1).numpy()
    todo = np.flatnonzero(present)
    step = config.batch_frames
    for start in range(0, todo.size, step):
        rows = todo[start:start + step]
        uv = keypoints[rows][..., :2].to(torch.float64)
        windows, ok = session.depth_windows(positions[rows], uv.reshape(rows.size, 2 * NUM_KEYPOINTS, 2), size)
        windows = windows.reshape(rows.size, 2, NUM_KEYPOINTS, size, size).to(device=device, dtype=dtype)
        depth, _ = keypoint_depths(windows, uv.to(device=device, dtype=dtype), session.camera, config.depth)
        measured[torch.from_numpy(rows).to(device)] = depth
        frame_ok[rows] = ok.cpu().numpy()
        if progress is not None:
            progress(rows.size)
    if progress is not None and F > todo.size:
        progress(F - todo.size)
    return measured, frame_ok


def _bone_metadata(lifted: LiftedKeypoints, config: ProcessingConfig) -> dict[str, Any]:
    lengths = lifted.bone_lengths.tolist()
    by_finger = {finger: [lengths[j] for j in chain] for finger, chain in zip(FINGER_NAMES, FINGER_CHAINS)}
    estimated = lifted.bone_lengths_estimated.tolist()
    if lifted.bone_length_scale is not None:
        source = "estimated scale x config" if any(estimated) else "config"
    else:
        source = "config" if not any(estimated) else ("estimated" if all(estimated[1:]) else "estimated+config")
    return {
        "source": source,
        "model": config.itp.bone_length_model,
        "scale": lifted.bone_length_scale,
        "estimation_enabled": config.itp.estimate_bone_lengths,
        "by_finger_m": by_finger,
        "per_keypoint_m": {KEYPOINT_NAMES[j]: lengths[j] for j in range(1, NUM_KEYPOINTS)},
        "estimated": {KEYPOINT_NAMES[j]: bool(estimated[j]) for j in range(1, NUM_KEYPOINTS)},
        "samples": {KEYPOINT_NAMES[j]: int(lifted.bone_length_samples[j]) for j in range(1, NUM_KEYPOINTS)},
        "configured_by_finger_m": {k: list(v) for k, v in config.hand.bone_lengths_m.items()},
        "note": "bone j joins PARENT[j] to keypoint j (kernels/hand_model.py); named by the child keypoint",
    }


def _counts(stages: TrajectoryStages, keypoints2d: Tensor, lifted: LiftedKeypoints, frame_ok: np.ndarray) -> dict[str, Any]:
    present = (torch.isfinite(keypoints2d[..., :2]).all(-1) & (keypoints2d[..., 2] > 0)).any(-1)  # (F, 2)
    out = stages.output
    counts: dict[str, Any] = {"frames": int(keypoints2d.shape[0]), "frames_depth_unreadable": int((~frame_ok).sum())}
    for h, name in enumerate(HAND_NAMES):
        valid = out.valid[:, h]
        interp = out.interpolated[:, h]
        source_counts = {SOURCE_NAMES[code]: int((lifted.source[:, h] == code).sum()) for code in SOURCE_NAMES}
        counts[name] = {
            "frames_detected": int(present[:, h].sum()),
            "frames_valid": int(stages.raw_valid[:, h].sum()),
            "frames_invalid": int((~stages.raw_valid[:, h]).sum()),
            "frames_orientation_outliers": int(stages.orientation_outliers[:, h].sum()),
            "samples": int(valid.numel()),
            "samples_valid": int(valid.sum()),
            "samples_interpolated": int(interp.sum()),
            "samples_invalid": int((~valid).sum()),
            "valid_fraction": float(valid.double().mean()) if valid.numel() else 0.0,
            "segments": len(segments(valid.cpu())),
            "keypoint_sources": source_counts,
        }
    return counts


def _npz_arrays(timestamps, positions, keypoints2d, lifted: LiftedKeypoints, stages: TrajectoryStages) -> dict[str, np.ndarray]:
    as_np = lambda x: x.detach().cpu().numpy()  # noqa: E731
    return {
        "t": np.asarray(timestamps, dtype=np.float64),
        "positions": np.asarray(positions, dtype=np.int64),
        "keypoints": as_np(lifted.points).astype(np.float32),
        "valid": as_np(lifted.valid).astype(bool),
        "source": as_np(lifted.source).astype(np.int8),
        "uv": as_np(keypoints2d).astype(np.float32),
        "measured_depth": as_np(lifted.measured_depth).astype(np.float32),
        "raw_position": as_np(stages.raw_position).astype(np.float64),
        "raw_rotation": as_np(stages.raw_rotation).astype(np.float64),
        "raw_valid": as_np(stages.raw_valid).astype(bool),
        "orientation_outlier": as_np(stages.orientation_outliers).astype(bool),
    }


def write_outputs(out_dir: Path, trajectories: Trajectories, arrays: dict[str, np.ndarray], metadata: dict[str, Any]) -> None:
    """Write the CSVs, keypoints3d.npz and metadata.json as a whole: into a staging folder, then
    renamed into ``out_dir`` (``outputs.staged_process_output``), so a failed run (disk full)
    leaves the previous run as it was and a reader never sees a mix of two runs."""
    as_np = lambda x: x.detach().cpu().double().numpy()  # noqa: E731
    with outputs.staged_process_output(out_dir, (metadata.get("session") or {}).get("path")) as stage:
        for h, name in enumerate(HAND_NAMES):
            outputs.write_trajectory_csv(
                outputs.trajectory_path(stage, name), as_np(trajectories.t), as_np(trajectories.position[:, h]),
                as_np(trajectories.quaternion[:, h]), as_np(trajectories.rpy[:, h]), trajectories.valid[:, h].cpu().numpy(),
            )
        outputs.write_keypoints3d(stage / outputs.KEYPOINTS_NAME, arrays)
        outputs.write_metadata(stage / outputs.METADATA_NAME, metadata)


def _progress_bar(total: int, enabled: bool, description: str):
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc=description, disable=not enabled, leave=False)


def run_process(
    session_dir: str | Path,
    out_dir: str | Path | None,
    keypoints: str | Path | Any | None = None,
    lifting: str = "itp",
    config: ProcessingConfig | str | Path | None = None,
    device: str | torch.device = "cpu",
    *,
    preset: str | None = None,
    force: bool = False,
    progress: bool = False,
    dtype: torch.dtype = torch.float64,
    command: str | None = None,
) -> ProcessResult:
    """The whole ``tensorpipe process`` command from Python.

    Args:
        session_dir: the session folder.
        out_dir: where to write (see :func:`outputs.prepare_output_folder`); None = write nothing.
        keypoints: a keypoint store file, a folder of OpenPose JSON files, a ``KeypointSet``, or
            None for the session's newest store.
        lifting: ``itp`` (exact ITP), ``itp-sweep`` (thesis) or ``naive``; overrides ``itp.mode``.
        config: a ``ProcessingConfig``, a YAML file (over the defaults) or None.
        device: where the tensor stages run (``cpu`` / ``cuda``); filtering runs on CPU.
        preset: a bundled preset under the user file (``thesis_grasp``).
        force: write into a non-empty folder that is not a previous process output.
        progress: show a tqdm progress bar.
        dtype: floating point type of the tensor stages.
        command: the command line that asked for this run, recorded in ``metadata.json``.

    Raises:
        ProcessError, ConfigError, outputs.OutputError, SessionError, KeypointStoreError: input that
        cannot be processed, with a message naming the file and what to do.
    """
    from handtraj.tensorpipe.keypoints.store import KeypointSet, load_keypoints
    from handtraj.tensorpipe.session import Session

    started = time.perf_counter()
    timing: dict[str, float] = {}
    notes = _Notes()
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ProcessError("--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    cfg = resolve_config(config, lifting, preset)
    session_dir = Path(session_dir)
    out_path = outputs.prepare_output_folder(out_dir, session_dir, force) if out_dir is not None else None

    tick = time.perf_counter()
    session = Session.open(session_dir)
    if len(session) == 0:
        raise ProcessError(f"session {session_dir} has no frames")
    resample_rate = cfg.resample.rate_hz or session.nominal_rate_hz
    check_rates(cfg, resample_rate)
    if isinstance(keypoints, KeypointSet):
        keypoint_set, keypoint_source = keypoints, str(keypoints.source or "in memory")
    else:
        if keypoints is None:
            keypoints = _default_keypoints(session_dir, session.manifest, notes)
        keypoint_set = load_keypoints(keypoints, session=session)
        keypoint_source = str(keypoint_set.source or keypoints)
    order = _session_order(np.asarray(session.timestamps, dtype=np.float64), notes, session_dir)
    timestamps = np.asarray(session.timestamps, dtype=np.float64)[order]
    keypoints2d = _gather_keypoints(keypoint_set, len(session), order, keypoint_source)
    timing["load_s"] = time.perf_counter() - tick
    if order.size == 1:
        notes.warn(f"{session_dir}: a single frame; the trajectory has one sample and is not filtered")

    present = (torch.isfinite(keypoints2d[..., :2]).all(-1) & (keypoints2d[..., 2] > 0)).any(-1)  # (F, 2)
    for h, name in enumerate(HAND_NAMES):
        if not bool(present[:, h].any()):
            notes.warn(f"{keypoint_source}: the {name} hand is never detected; its trajectory is all invalid")

    # short 2D gaps of single keypoints (detector drops) filled before depth sampling
    keypoints_used, gap_filled = fill_short_gaps(
        keypoints2d, torch.from_numpy(timestamps), cfg.itp.gap_fill_max_s, cfg.itp.gap_fill_confidence_scale,
        cfg.itp.min_confidence,
    )

    tick = time.perf_counter()
    with _progress_bar(order.size, progress, "depth at keypoints") as bar:
        measured, frame_ok = measure_session_depths(session, order, keypoints_used, cfg, device, dtype, bar.update)
    timing["depth_s"] = time.perf_counter() - tick
    if (~frame_ok).any():
        first = int(session.frame_indices[order[np.flatnonzero(~frame_ok)[0]]])
        notes.warn(f"{session_dir}: {int((~frame_ok).sum())} frame(s) have unreadable depth (first: frame {first}); "
                   "their keypoints are invalid")
    if bool(present.any()) and not bool(torch.isfinite(measured).any()):
        notes.warn(f"{session_dir}: no valid depth at any keypoint (depth all 0 / outside {cfg.depth.min_m}-"
                   f"{cfg.depth.max_m} m); every trajectory is invalid")

    tick = time.perf_counter()
    uv = keypoints_used[..., :2].to(device=device, dtype=dtype)
    confidence = keypoints_used[..., 2].to(device=device, dtype=dtype)
    with _progress_bar(order.size, progress, f"lifting ({lifting})") as bar:
        lifted = lift_measured(uv, measured, confidence, session.camera, cfg, progress=bar.update)
    timing["lift_s"] = time.perf_counter() - tick

    tick = time.perf_counter()
    stages = trajectories_from_keypoints(lifted.points, lifted.valid, timestamps, cfg, resample_rate)
    timing["trajectory_s"] = time.perf_counter() - tick
    for h, name in enumerate(HAND_NAMES):
        if bool(present[:, h].any()) and not bool(stages.output.valid[:, h].any()):
            notes.warn(f"the {name} hand has no frame with both its position keypoint "
                       f"{cfg.trajectory.position_keypoint} and orientation keypoints "
                       f"{list(cfg.trajectory.orientation_keypoints)} in 3D; its trajectory is all invalid")

    counts = _counts(stages, keypoints2d, lifted, frame_ok)
    counts["keypoints_gap_filled"] = int(gap_filled.sum())
    timing["total_s"] = time.perf_counter() - started
    frame_info = {
        "name": stages.output.frame,
        "camera_to_target": cfg.output.camera_to_target,
        "convention": "camera = OpenCV camera frame (x right, y down, z forward), metres",
        "keypoints3d_frame": "camera",
    }
    metadata = {
        "tool": outputs.TOOL_NAME,
        "format_version": outputs.OUTPUT_FORMAT_VERSION,
        "software_version": __version__,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": command,
        "session": {
            "path": str(session_dir.resolve()),
            "frames": len(session),
            "nominal_rate_hz": session.nominal_rate_hz,
            "format_version": session.manifest.get("format_version"),
            "camera": session.camera.to_dict(),
            "problems": list(session.problems),
        },
        "keypoints": {
            "source": keypoint_source,
            "backend": keypoint_set.backend,
            "settings": keypoint_set.settings,
            "frames": len(keypoint_set),
        },
        "lifting": lifting,
        "device": str(device),
        "dtype": str(dtype).replace("torch.", ""),
        "settings": to_mapping(cfg),
        "clock": {
            "resample_rate_hz": stages.uniform.rate_hz,
            "output_rate_hz": stages.output.rate_hz,
            "t_start_s": float(timestamps[0]),
            "t_stop_s": float(timestamps[-1]),
            "median_frame_interval_s": float(np.median(np.diff(timestamps))) if timestamps.size > 1 else None,
        },
        "bone_lengths": _bone_metadata(lifted, cfg),
        "frame": frame_info,
        "counts": counts,
        "warnings": list(notes.messages),
        "timing_s": timing,
        "host": {"python": platform.python_version(), "torch": torch.__version__, "machine": platform.machine()},
    }
    if out_path is not None:
        tick = time.perf_counter()
        arrays = _npz_arrays(timestamps, order, keypoints2d, lifted, stages)
        arrays["frame_index"] = np.asarray(session.frame_indices, dtype=np.int64)[order]
        arrays["gap_filled"] = gap_filled.cpu().numpy().astype(bool)
        write_outputs(out_path, stages.output, arrays, metadata)
        timing["write_s"] = time.perf_counter() - tick
    return ProcessResult(out_path, stages.output, stages, lifted, timestamps, order, metadata, list(notes.messages))


def summary_lines(result: ProcessResult) -> list[str]:
    """The short summary the CLI prints at the end."""
    meta = result.metadata
    counts = meta["counts"]
    lines = [
        f"{counts['frames']} frames, {meta['clock']['resample_rate_hz']:g} Hz clock -> "
        f"{len(result.trajectories.t)} samples at {meta['clock']['output_rate_hz']:g} Hz, frame: {meta['frame']['name']}",
    ]
    for name in HAND_NAMES:
        c = counts[name]
        lines.append(
            f"  {name:5s}: detected in {c['frames_detected']} frames, valid {100 * c['valid_fraction']:.1f}% of samples "
            f"({c['samples_interpolated']} interpolated, {c['segments']} segment(s))"
        )
    lines.append(f"bone lengths: {meta['bone_lengths']['source']}; took {meta['timing_s']['total_s']:.2f} s")
    if result.out_dir is not None:
        lines.append(f"wrote {result.out_dir}")
    return lines
