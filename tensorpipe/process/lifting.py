"""The lifting stage: 2D keypoints and the depth at them to 3D joints, by the configured method.

Methods (``lifting.method``, ``tensorpipe process --lifting``):

``fit`` (default)
    the hand model fitted to all frames of the session at once (:mod:`kernels.handfit`): per-person
    bone lengths, 2D reprojection, depth with a visibility model (own surface, occluder,
    background) and joint-angle and motion priors, solved as one robust least-squares problem.
    ``source`` holds ``kernels.handfit.EVIDENCE_*`` codes; the residuals and a per-joint sigma
    come with it.
``itp`` / ``itp-sweep``
    the thesis' iterative pose estimation (section 4.3.1) with the exact constraint solve or the
    5 mm sweep, as the thesis describes it plus its documented fallbacks (:mod:`kernels.itp`);
    bone lengths are the table hand times one per-person scale (:func:`estimate_person`).
    ``source`` holds ``kernels.itp.SOURCE_*`` codes.
``naive``
    the measured depth under every keypoint, deprojected.

Depth at the keypoints (:func:`measure_session_depths`, :func:`keypoint_depths`) comes first for
every method: the nearest consistent surface in a small window, moved from skin to joint centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from handtraj.kernels.camera import PinholeCamera
from handtraj.kernels.depth import extract_windows
from handtraj.kernels.handfit import EVIDENCE_NAMES, FitWeights, edge_lengths_from_bones, fit_hands, table_palm_spans
from handtraj.kernels.hand_model import NUM_KEYPOINTS, PARENT
from handtraj.kernels.itp import SOURCE_NAMES, bone_length_samples, estimate_hand_scale, lift_hands, robust_bone_lengths
from handtraj.tensorpipe.config import LIFTING_METHODS, ProcessingConfig
from handtraj.tensorpipe.hand import angle_limits_tensor, bone_lengths_tensor, keypoint_depths

from . import spool
from .spool import DiskRows, whole

#: ``allocate(name, shape, dtype, fill=None)`` -> an array the stages write their whole-session
#: results into a block at a time: None = tensors in memory; ``spool.WorkSpool.allocator()`` = files
Allocate = Callable[..., Any]

#: hands are ordered (left, right): the fit's handedness signs (kernels.handfit.palm_side_bend)
HANDEDNESS = torch.tensor([-1.0, 1.0])
#: plausible person / model hand size (adult hand length 0.16-0.22 m against the model's 0.19 m, with margin)
HAND_SCALE_RANGE = (0.8, 1.25)


@dataclass
class LiftedKeypoints:
    """3D keypoints of both hands over frames.

    Attributes:
        points: ``(F, 2, 21, 3)`` metres, camera frame (OpenCV), NaN where invalid.
        valid: ``(F, 2, 21)`` bool.
        source: ``(F, 2, 21)`` int8 per-joint codes, named by ``source_names`` (the fit's evidence,
            or ``kernels.itp`` SOURCE_* codes).
        measured_depth: ``(F, 2, 21)`` joint-centre depth measured at each keypoint, metres, NaN.
        bone_lengths: ``(21,)`` metres used, both hands' mean (entry ``j`` = bone ``PARENT[j] -> j``, entry 0 NaN).
        bone_length_samples: ``(21,)`` int64 frames that measured each bone (0 when not estimated).
        bone_lengths_estimated: ``(21,)`` bool, True where the bone was estimated from the session.
        bone_length_scale: the person's hand size relative to the configured model, None when not estimated.
        method: the ``lifting.method`` that produced them.
        source_names: code -> name of ``source``.
        hand_bone_lengths: ``(2, 21)`` metres per hand (the fit's own; both rows equal otherwise).
        residual_px: ``(F, 2, 21)`` fit only: pixels between the fitted joint's projection and its detection.
        residual_depth_m: ``(F, 2, 21)`` fit only: fitted minus measured depth, metres.
        sigma_m: ``(F, 2, 21)`` a 1-sigma position uncertainty per joint, metres (NaN invalid);
            for the ITP methods from their source (measured or constrained).
    """

    points: Tensor
    valid: Tensor
    source: Tensor
    measured_depth: Tensor
    bone_lengths: Tensor
    bone_length_samples: Tensor
    bone_lengths_estimated: Tensor
    bone_length_scale: float | None = None
    method: str = "fit"
    source_names: dict[int, str] | None = None
    hand_bone_lengths: Tensor | None = None
    residual_px: Tensor | None = None
    residual_depth_m: Tensor | None = None
    sigma_m: Tensor | None = None


def fit_weights(config: ProcessingConfig) -> FitWeights:
    """The kernel's :class:`~kernels.handfit.FitWeights` from ``config.fit`` (the fields of the same
    name; the angles from degrees) and ``itp.min_confidence``."""
    f = config.fit
    same = {field.name: getattr(f, field.name) for field in fields(FitWeights) if hasattr(f, field.name)}
    return FitWeights(**same, angle_sigma_rad=math.radians(f.angle_sigma_deg),
                      hyperextension_rad=math.radians(f.hyperextension_deg), min_confidence=config.itp.min_confidence)

def itp_lift(uv: Tensor, measured_depth: Tensor, confidence: Tensor, camera: PinholeCamera, config: ProcessingConfig,
             method: str, bone_lengths: Tensor | None = None):
    """:func:`kernels.itp.lift_hands` (thesis rule set) with the config's hand model; ``method`` is
    ``itp``, ``itp-sweep`` or ``naive``. Shapes as :func:`kernels.itp.lift_hands` (``(*, 21, ...)``)."""
    dtype, device = uv.dtype, uv.device
    lengths = bone_lengths_tensor(config.hand, dtype, device)
    if bone_lengths is not None:
        given = torch.as_tensor(bone_lengths, dtype=dtype, device=device)
        lengths = torch.where(torch.isfinite(given), given, lengths)
    itp = config.itp
    return lift_hands(
        uv, measured_depth, confidence, camera, lengths, angle_limits_tensor(config.hand, 0.0, dtype, device),
        mode=LIFTING_METHODS[method], sweep_step_m=itp.sweep_step_m, angle_margin_rad=math.radians(itp.angle_margin_deg),
        min_confidence=itp.min_confidence, depth_agreement_m=itp.depth_agreement_m,
    )


def _blocks(frames: int, size: int) -> range:
    """The first frame of every block of ``size`` frames."""
    return range(0, frames, max(int(size), 1))


def _block_inputs(uv: Tensor, measured_depth: Tensor, confidence: Tensor, rows: slice, dtype: torch.dtype,
                  device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """One block of frames of the lifting's inputs in the working dtype and device (a session's
    inputs are converted a block at a time: the same numbers, no whole-session copy)."""
    return (uv[rows].to(device=device, dtype=dtype), measured_depth[rows].to(device=device, dtype=dtype),
            confidence[rows].to(device=device, dtype=dtype))


def _allocator(allocate: Allocate | None, device: torch.device) -> Allocate:
    """``allocate``, or whole-session tensors on ``device`` (zeros, or ``fill``)."""
    if allocate is not None:
        return allocate

    def in_memory(name, shape, dtype, fill=None):
        if fill is None:
            return torch.zeros(shape, dtype=dtype, device=device)
        return torch.full(shape, fill, dtype=dtype, device=device)
    return in_memory


def _lift_in_batches(uv: Tensor | DiskRows, measured_depth: Tensor | DiskRows, confidence: Tensor | DiskRows,
                     camera: PinholeCamera, config: ProcessingConfig, method: str, bone_lengths: Tensor | None = None,
                     progress: Callable[[int], None] | None = None, dtype: torch.dtype | None = None,
                     device: torch.device | None = None, with_sigma: bool = False, allocate: Allocate | None = None
                     ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """:func:`itp_lift` ``config.batch_frames`` frames at a time, each batch converted to ``dtype``
    on ``device`` (default: ``uv``'s) and written into the whole-session result (no list of pieces
    to concatenate, no whole-session copy of the inputs: one copy of the result in memory, or on
    disk with ``allocate``; see :func:`lift_measured`).

    Returns ``points (F, 2, 21, 3)`` (``dtype``), ``valid (F, 2, 21)``, ``source (F, 2, 21)`` int8
    and, with ``with_sigma``, ``sigma (F, 2, 21)`` (:func:`_itp_sigma`; else None).
    """
    dtype = dtype or uv.dtype
    device = torch.device(device) if device is not None else uv.device
    F = uv.shape[0]
    alloc = _allocator(allocate, device)
    points = alloc("points", (F, *uv.shape[1:-1], 3), dtype)
    valid = alloc("valid", tuple(uv.shape[:-1]), torch.bool)
    source = alloc("source", tuple(uv.shape[:-1]), torch.int8)
    sigma = alloc("sigma", tuple(uv.shape[:-1]), dtype) if with_sigma else None
    for start in _blocks(F, config.batch_frames):
        rows = slice(start, start + config.batch_frames)
        piece = itp_lift(*_block_inputs(uv, measured_depth, confidence, rows, dtype, device), camera, config, method,
                         bone_lengths)
        points[rows], valid[rows], source[rows] = piece.points, piece.valid, piece.source
        if sigma is not None:
            sigma[rows] = _itp_sigma(piece.source, piece.valid, config, dtype)
        if progress is not None:
            progress(piece.points.shape[0])
    return points, valid, source, sigma


def estimate_person(uv: Tensor, measured: Tensor, confidence: Tensor, camera: PinholeCamera, config: ProcessingConfig,
                    dtype: torch.dtype | None = None, device: str | torch.device | None = None
                    ) -> tuple[Tensor, Tensor, Tensor, float | None]:
    """Bone lengths of this person for the ITP methods, from the naive joints.

    One factor of the table hand, voted on by the long bones (:func:`kernels.itp.estimate_hand_scale`:
    per-bone estimates from surface depths are biased bone by bone, their median ratio is not), or
    every bone's own median with ``itp.bone_length_model: per_bone``.

    A first pass over the session, ``batch_frames`` frames at a time: each block's naive joints
    give their bone-length samples (:func:`kernels.itp.bone_length_samples`) and only the plausible
    samples are kept (at most 2 x 20 numbers per frame, not the joints); the robust medians over
    all of them (:func:`kernels.itp.robust_bone_lengths`) are exactly the whole-session estimate.

    Args:
        uv, measured, confidence: as :func:`lift_measured` (any float dtype; ``dtype``, default
            ``uv``'s, is the one the naive joints are computed in, on ``device``, default ``uv``'s).

    Returns:
        ``lengths (21,)`` metres, ``counts (21,)`` samples per bone used, ``used (21,)`` bool and the
        hand scale (None unless ``scaled_prior`` with estimation on).
    """
    dtype = dtype or uv.dtype
    device = torch.device(device) if device is not None else uv.device
    configured = bone_lengths_tensor(config.hand, torch.float64, device)
    none = torch.zeros(NUM_KEYPOINTS, dtype=torch.int64), torch.zeros(NUM_KEYPOINTS, dtype=torch.bool)
    if not config.itp.estimate_bone_lengths:
        return configured, none[0], none[1], None
    if uv.shape[0] == 0:
        return configured, none[0], none[1], None
    per_bone = config.itp.bone_length_model == "per_bone"
    # a joint whose measured depth differs from the wrist's by more than the largest hand's chain
    # between them cannot be that joint (an occluder in front, the background behind): no vote
    reach = torch.zeros(NUM_KEYPOINTS, dtype=torch.float64, device=device)
    for joint in range(1, NUM_KEYPOINTS):  # parents come first in keypoint order
        reach[joint] = reach[PARENT[joint]] + configured[joint]
    largest = HAND_SCALE_RANGE[1] * reach
    columns: list[list[Tensor]] = [[] for _ in range(NUM_KEYPOINTS)]
    for start in _blocks(uv.shape[0], config.batch_frames):
        rows = slice(start, start + config.batch_frames)
        piece = itp_lift(*_block_inputs(uv, measured, confidence, rows, dtype, device), camera, config, "naive")
        points, measured_valid = piece.points.double(), piece.valid
        if not per_bone:
            wrist_z = points[..., :1, 2]
            measured_valid = measured_valid & measured_valid[..., :1] & ((points[..., 2] - wrist_z).abs() <= largest)
        samples = bone_length_samples(points, measured_valid, prior=configured)
        for j in range(1, NUM_KEYPOINTS):
            columns[j].append(samples[:, j][torch.isfinite(samples[:, j])])
        del piece, points, measured_valid, samples
    empty = configured.new_zeros(0)
    joined = [torch.cat(c) if c else empty for c in columns]
    del columns
    estimated, counts = robust_bone_lengths(joined)
    if per_bone:
        use = torch.isfinite(estimated)
        return torch.where(use, estimated, configured), counts.cpu(), use.cpu(), None
    scale, used = estimate_hand_scale(estimated, counts, configured, scale_range=HAND_SCALE_RANGE)
    counts = torch.where(used, counts, torch.zeros_like(counts))
    return configured * scale, counts.cpu(), used.cpu(), float(scale)


def _itp_sigma(source: Tensor, valid: Tensor, config: ProcessingConfig, dtype: torch.dtype) -> Tensor:
    """Per-joint sigma for the ITP methods: a measured joint the depth noise, a chained one more."""
    measured = source == 1  # kernels.itp.SOURCE_MEASURED
    sigma = torch.where(measured, config.fit.depth_sigma_m, 2.5 * config.fit.depth_sigma_m).to(dtype)
    return torch.where(valid, sigma, float("nan"))


def _itp_start_depth(uv: Tensor, measured_depth: Tensor, confidence: Tensor, camera: PinholeCamera,
                     config: ProcessingConfig, bone_lengths: Tensor | None, dtype: torch.dtype,
                     device: torch.device, allocate: Allocate | None = None) -> Tensor | DiskRows:
    """The fit's start where a joint's own depth is implausible (an occluder): exact ITP's depth
    ``(F, 2, 21)``, NaN where it placed nothing, ``batch_frames`` frames at a time (each hand's
    ITP is its own: the numbers of one whole-session call); into an array of ``allocate`` when
    given (else a tensor)."""
    depth = (allocate("fit_start_depth", tuple(uv.shape[:-1]), dtype) if allocate is not None
             else torch.empty(uv.shape[:-1], dtype=dtype, device=device))
    for first in _blocks(uv.shape[0], config.batch_frames):
        rows = slice(first, first + config.batch_frames)
        start = itp_lift(*_block_inputs(uv, measured_depth, confidence, rows, dtype, device), camera, config, "itp",
                         bone_lengths)
        depth[rows] = torch.where(start.valid, start.points[..., 2], float("nan"))
    return depth


def _lift_fit(uv: Tensor | DiskRows, measured_depth: Tensor | DiskRows, confidence: Tensor | DiskRows,
              timestamps: Tensor, camera: PinholeCamera, config: ProcessingConfig, bone_lengths: Tensor | None,
              dtype: torch.dtype, device: torch.device, allocate: Allocate | None = None) -> LiftedKeypoints:
    table = bone_lengths_tensor(config.hand, dtype, device)
    prior = edge_lengths_from_bones(table, table_palm_spans(table))
    frozen = None
    if bone_lengths is not None:
        given = torch.as_tensor(bone_lengths, dtype=dtype, device=device)
        given = torch.where(torch.isfinite(given), given, table)
        frozen = edge_lengths_from_bones(given, table_palm_spans(given)).expand(uv.shape[1], -1)
    on_disk = isinstance(measured_depth, DiskRows)
    if not on_disk:
        measured_depth = measured_depth.to(device=device, dtype=dtype)
    F, H = uv.shape[:2]
    limits = angle_limits_tensor(config.hand, config.itp.angle_margin_deg, dtype, device)
    start = _itp_start_depth(uv, measured_depth, confidence, camera, config, bone_lengths, dtype, device, allocate)
    if allocate is None:
        # the converted inputs and the ITP start are fit_hands' only references: it drops each once
        # it has its float32 working copy (a long session's memory)
        inputs = [whole(x).to(device=device, dtype=dtype) for x in (uv, confidence, measured_depth)]
        sink = None
    else:
        # the inputs (files or tensors) read and converted a block of frames at a time, the fit's
        # float32 working arrays in files too, and the result written into files chunk by chunk
        # as the fit finishes it (fit_hands' sink)
        inputs = [spool.Converted(x, dtype, device) for x in (uv, confidence, measured_depth)]
        joint = (F, H, NUM_KEYPOINTS)
        sink = {name: allocate(name, shape, kind) for name, shape, kind in (
            ("points", (*joint, 3), dtype), ("valid", joint, torch.bool), ("evidence", joint, torch.int8),
            ("residual_px", joint, dtype), ("residual_depth_m", joint, dtype), ("sigma_m", joint, dtype),
            ("fitted", (F, H), torch.bool))}
    result = fit_hands(*inputs, timestamps, camera, prior, limits, fit_weights(config), init_depth=start,
                       lengths=frozen, handedness=HANDEDNESS.to(dtype), out=sink, allocate=allocate)
    del inputs, start
    lengths = result.lengths  # (H, E): bones first, indexed j - 1
    per_hand = torch.cat((torch.full_like(lengths[:, :1], float("nan")), lengths[:, :NUM_KEYPOINTS - 1]), dim=-1)
    fitted_frames = whole(result.fitted)  # (F, H)
    fitted = fitted_frames.any(0).to(dtype)  # hands fitted anywhere weigh the mean
    weights = fitted / fitted.sum() if bool(fitted.any()) else torch.full_like(fitted, 1 / len(fitted))
    mean = (per_hand * weights[:, None]).sum(0)
    counts = torch.zeros(NUM_KEYPOINTS - 1, dtype=torch.int64)
    for first, valid in spool.blocks(result.valid):
        rows = fitted_frames[first:first + valid.shape[0]]
        counts += (valid[..., 1:] & rows[..., None]).sum(dim=(0, 1)).cpu().long()
    counts = torch.cat((torch.zeros(1, dtype=torch.int64), counts))
    estimated = torch.zeros(NUM_KEYPOINTS, dtype=torch.bool)
    if bone_lengths is None and bool(fitted.any()):
        estimated[1:] = True
    scale = None
    if bone_lengths is None and bool(fitted.any()):
        scale = float(torch.exp(torch.nanmean(torch.log(mean[1:] / table[1:]))))
    arrays = {name: getattr(result, name) for name in ("points", "valid", "evidence", "residual_px",
                                                         "residual_depth_m", "sigma_m")}
    del result, fitted_frames
    return LiftedKeypoints(
        arrays["points"], arrays["valid"], arrays["evidence"], measured_depth, mean.cpu(), counts, estimated, scale,
        method="fit", source_names=dict(EVIDENCE_NAMES), hand_bone_lengths=per_hand.cpu(),
        residual_px=arrays["residual_px"], residual_depth_m=arrays["residual_depth_m"], sigma_m=arrays["sigma_m"],
    )


def lift_measured(
    uv: Tensor | DiskRows,
    measured_depth: Tensor | DiskRows,
    confidence: Tensor | DiskRows,
    camera: PinholeCamera,
    config: ProcessingConfig,
    timestamps: Tensor | np.ndarray | None = None,
    bone_lengths: Tensor | None = None,
    progress: Callable[[int], None] | None = None,
    dtype: torch.dtype | None = None,
    device: str | torch.device | None = None,
    allocate: Allocate | None = None,
) -> LiftedKeypoints:
    """Lift 2D keypoints whose joint depths are already measured, by ``config.lifting.method``.

    The ITP methods work ``config.batch_frames`` frames at a time: a first pass for the person's
    bone lengths (:func:`estimate_person`, which keeps only the bone samples), then the lift, each
    block's inputs converted to ``dtype`` on ``device`` on the way (so the inputs may be views of
    the float32 keypoints: the memory is the results', not copies of the inputs). The fit takes
    the whole session (:func:`kernels.handfit.fit_hands` solves it in overlapping chunks).

    With ``allocate`` (``spool.WorkSpool.allocator()``) the per-frame results (points, valid,
    source, sigma; the fit's residuals) are :class:`~spool.DiskRows` written a block at a time (the
    fit's copied there as soon as it returns) instead of whole-session tensors, and the inputs may
    be :class:`~spool.DiskRows` too (read a block at a time; the fit reads them whole): the same
    numbers, on disk.

    Args:
        uv: ``(F, 2, 21, 2)`` pixels (column, row), NaN where missing; frames in time order.
        measured_depth: ``(F, 2, 21)`` joint-centre depth in metres, NaN where not measured.
        confidence: ``(F, 2, 21)`` detector confidence.
        camera: the registered frame's intrinsics.
        config: the processing settings.
        timestamps: ``(F,)`` seconds (the fit's motion prior); None = frames 1/15 s apart.
        bone_lengths: ``(21,)`` metres to use as they are; None = estimate from these frames.
        progress: called with the number of frames done.
        dtype, device: of the work and of the result; None = ``uv``'s.

    Returns:
        :class:`LiftedKeypoints` on ``device`` in ``dtype``.
    """
    method = config.lifting.method
    dtype = dtype or uv.dtype
    device = torch.device(device) if device is not None else uv.device
    F = uv.shape[0]
    if bone_lengths is not None:
        lengths = torch.as_tensor(bone_lengths, dtype=torch.float64, device=device)
        if lengths.shape != (NUM_KEYPOINTS,):
            raise ValueError(f"bone_lengths must have shape (21,), got {tuple(lengths.shape)}")
        if bool((torch.isfinite(lengths[1:]) & (lengths[1:] <= 0)).any()):
            raise ValueError(f"bone lengths must be positive metres, got {lengths.tolist()}")
    if method == "fit":
        if timestamps is None:
            timestamps = torch.arange(F, dtype=torch.float64) / 15.0
        t = torch.as_tensor(np.asarray(timestamps, dtype=np.float64), device=device)
        lifted = _lift_fit(uv, measured_depth, confidence, t, camera, config, bone_lengths, dtype, device, allocate)
        if progress is not None:
            progress(F)
        return lifted
    if bone_lengths is None:
        lengths, counts, estimated, scale = estimate_person(uv, measured_depth, confidence, camera, config, dtype, device)
    else:
        counts = torch.zeros(NUM_KEYPOINTS, dtype=torch.int64)
        estimated = torch.zeros(NUM_KEYPOINTS, dtype=torch.bool)
        scale = None
    points, valid, source, sigma = _lift_in_batches(uv, measured_depth, confidence, camera, config, method,
                                                    lengths.to(dtype), progress, dtype, device, with_sigma=True,
                                                    allocate=allocate)
    if not isinstance(measured_depth, DiskRows):
        measured_depth = measured_depth.to(device=device, dtype=dtype)
    return LiftedKeypoints(points, valid, source, measured_depth, lengths.cpu(), counts, estimated, scale,
                           method=method, source_names=dict(SOURCE_NAMES),
                           hand_bone_lengths=lengths.cpu().expand(2, -1).clone(), sigma_m=sigma)


def lift_keypoints(
    keypoints: Tensor,
    depth: Tensor,
    camera: PinholeCamera,
    config: ProcessingConfig | None = None,
    timestamps: Tensor | np.ndarray | None = None,
    bone_lengths: Tensor | None = None,
) -> LiftedKeypoints:
    """2D hand keypoints + depth maps to 3D keypoints (the Python API for learning users).

    Args:
        keypoints: ``(F, 2, 21, 3)`` x (column), y (row) in pixels of the depth image and detector
            confidence; hands ``(left, right)``; NaN (confidence 0) where missing.
        depth: ``(F, H, W)`` depth in metres (z), 0 or NaN where invalid, aligned with the pixels.
        camera: intrinsics of the depth image.
        config: settings (None = the defaults; ``config.lifting.method`` picks the method).
        timestamps: ``(F,)`` seconds; None = 15 frames/s.
        bone_lengths: ``(21,)`` metres; None = estimate from these frames.

    Returns:
        :class:`LiftedKeypoints` (``points (F, 2, 21, 3)`` metres, camera frame) on the inputs' device.
    """
    from handtraj.tensorpipe.config import load_processing_config

    if keypoints.dim() != 4 or keypoints.shape[1:] != (2, NUM_KEYPOINTS, 3):
        raise ValueError(f"keypoints must have shape (F, 2, 21, 3) (x, y, confidence), got {tuple(keypoints.shape)}")
    if depth.dim() != 3 or depth.shape[0] != keypoints.shape[0]:
        raise ValueError(f"depth must have shape (F={keypoints.shape[0]}, H, W), got {tuple(depth.shape)}")
    cfg = config if config is not None else load_processing_config()
    F = keypoints.shape[0]
    uv = keypoints[..., :2]
    depth = torch.nan_to_num(depth.to(keypoints.device), nan=0.0)
    windows = extract_windows(depth, uv.reshape(F, 2 * NUM_KEYPOINTS, 2), cfg.depth.window_px)
    windows = windows.reshape(F, 2, NUM_KEYPOINTS, cfg.depth.window_px, cfg.depth.window_px)
    measured, _ = keypoint_depths(windows.to(keypoints.dtype), uv, camera, cfg.depth)
    return lift_measured(uv, measured, keypoints[..., 2], camera, cfg, timestamps, bone_lengths)


def measure_session_depths(
    session,
    positions: np.ndarray,
    keypoints: Tensor | DiskRows,
    config: ProcessingConfig,
    device: torch.device,
    dtype: torch.dtype,
    progress: Callable[[int], None] | None = None,
    allocate: Allocate | None = None,
) -> tuple[Tensor, np.ndarray]:
    """Joint-centre depth at every keypoint, ``batch_frames`` frames at a time.

    Only frames with at least one keypoint are read, and of those only the windows around the
    keypoints (``Session.depth_windows`` memory-maps the ``.npy`` files).

    Args:
        session: an open ``Session``. positions: ``(F,)`` session positions in time order.
        keypoints: ``(F, 2, 21, 3)`` their 2D keypoints (a tensor or :class:`~spool.DiskRows`,
            read a chunk at a time). device, dtype: of the result.
        progress: called with the number of frames done after every chunk.
        allocate: where ``measured`` goes (see :func:`lift_measured`; None: a tensor on ``device``).

    Returns:
        ``measured (F, 2, 21)`` metres (NaN where no surface) and ``frame_ok (F,)`` bool (False
        where the depth file could not be read).
    """
    F = positions.shape[0]
    size = config.depth.window_px
    measured = _allocator(allocate, device)("measured_depth", (F, 2, NUM_KEYPOINTS), dtype, float("nan"))
    frame_ok = np.ones(F, dtype=bool)
    present = np.zeros(F, dtype=bool)
    for first in range(0, F, spool.BLOCK_FRAMES):
        block = keypoints[first:first + spool.BLOCK_FRAMES]
        present[first:first + block.shape[0]] = (
            (torch.isfinite(block[..., :2]).all(-1) & (block[..., 2] > 0)).any(-1).any(-1).cpu().numpy())
        del block
    todo = np.flatnonzero(present)
    step = config.batch_frames
    for start in range(0, todo.size, step):
        rows = todo[start:start + step]
        uv = keypoints[rows][..., :2].to(torch.float64)
        windows, ok = session.depth_windows(positions[rows], uv.reshape(rows.size, 2 * NUM_KEYPOINTS, 2), size)
        windows = windows.reshape(rows.size, 2, NUM_KEYPOINTS, size, size).to(device=device, dtype=dtype)
        depth, _ = keypoint_depths(windows, uv.to(device=device, dtype=dtype), session.camera, config.depth)
        if isinstance(measured, DiskRows):
            measured[rows] = depth
        else:
            measured[torch.from_numpy(rows).to(device)] = depth
        frame_ok[rows] = ok.cpu().numpy()
        if progress is not None:
            progress(rows.size)
    if progress is not None and F > todo.size:
        progress(F - todo.size)
    return measured, frame_ok


__all__ = [
    "HAND_SCALE_RANGE", "LiftedKeypoints", "estimate_person", "fit_weights", "itp_lift", "lift_keypoints",
    "lift_measured", "measure_session_depths",
]
