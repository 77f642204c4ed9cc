"""``tensorpipe process``: a session and its 2D keypoints to filtered, resampled 6-DoF hand trajectories.

Stages (thesis 4.3, with the fixes SPEC.md asks for):

1. **Depth at keypoints**, at most ``DEPTH_CHUNK_FRAMES`` (and ``batch_frames``) frames at a time,
   reading of each depth file only the rows its keypoint windows span (``Session.depth_windows``).
   Short 2D gaps of single keypoints (``itp.gap_fill_max_s``) are interpolated in time first
   (:func:`tensorpipe.hand.fill_short_gaps`, in chunks by :func:`fill_gaps_in_chunks`, marked
   ``gap_filled`` in keypoints3d.npz).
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

Memory: with ``keep_arrays=False`` (the CLI, ``batch``) nothing of what is written is kept for the
whole session: each per-frame array of keypoints3d.npz goes to a ``.npy`` file in a staging folder
inside OUT as soon as it is final (:class:`outputs.FrameArrays`), the output clock is computed and
written to the CSVs a piece at a time (:func:`trajectory.output_chunks`, ``OUTPUT_PIECE_SAMPLES``),
and the files are the bytes of the in-memory run. The stages' own whole-session working arrays
(the OpenPose reader's keypoints, the gathered and gap-filled 2D keypoints, the joint depths, the
lifting's joints, masks, sources and sigmas, float64 as computed) are files of a second staging
folder (:class:`spool.WorkSpool`), written and read back a block of frames at a time; it is
removed however the run ends. What stays in memory in proportion to the session: its timestamps
and index arrays, and stage 4's per-frame poses and the filters' state (the trajectory stage).

Python API for tensors (no files): :func:`lift_keypoints` (``[F, 2, 21, 3]`` keypoints + depth maps
-> 3D keypoints) and :func:`trajectories_from_keypoints` (3D keypoints + timestamps ->
:class:`Trajectories`). :func:`run_process` is the whole command.
"""

from __future__ import annotations

import logging
import os
import platform
import sys
import tempfile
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
from handtraj.kernels.hand_model import FINGER_CHAINS, FINGER_NAMES, HAND_NAMES, KEYPOINT_NAMES, NUM_KEYPOINTS
from handtraj.kernels.palm import TEMPLATE_MIN_POINTS
from handtraj.kernels.resample import segments
from handtraj.tensorpipe import __version__
from handtraj.tensorpipe.config import LIFTING_METHODS, ConfigError, ProcessingConfig, load_processing_config, to_mapping
from handtraj.tensorpipe.hand import fill_short_gaps
from handtraj.tensorpipe.keypoints.store import KeypointSet, list_stores, load_keypoints
from handtraj.tensorpipe.keypoints.tracking import enforce_consistency
from handtraj.tensorpipe.machine import torch_threads
from handtraj.tensorpipe.output_guard import STAGING_PREFIX
from handtraj.tensorpipe.session import Session

from . import outputs
from . import spool as work_spool
from .spool import DiskRows, WorkSpool
from .lifting import LiftedKeypoints, lift_keypoints, lift_measured, measure_session_depths  # noqa: F401 (API)
from .trajectory import (  # noqa: F401 (re-exported)
    Trajectories,
    TrajectoryStages,
    check_rates,
    frame_stages,
    hand_frame_metadata,
    output_chunks,
    resample_frames,
    smoothed_frames,
    trajectories_from_keypoints,
)

log = logging.getLogger(__name__)

#: ``--lifting`` choices (``lifting.method``)
LIFTING_MODES = tuple(LIFTING_METHODS)


class ProcessError(ValueError):
    """Input that cannot be processed at all; the message says what and what to do."""


class ProcessWarning(UserWarning):
    """Input that degrades the output (hands never seen, no valid depth, ...); processing goes on."""


# ---------------------------------------------------------------------------- results
@dataclass
class ProcessResult:
    """What :func:`run_process` produced.

    Attributes:
        out_dir: the output folder (None when nothing was written).
        trajectories: the output :class:`Trajectories` (None with ``keep_arrays=False``).
        stages: intermediate trajectories (:class:`TrajectoryStages`; None with ``keep_arrays=False``).
        keypoints: :class:`LiftedKeypoints` per session frame in time order (None with ``keep_arrays=False``).
        timestamps: ``(F,)`` float64 seconds of those frames; positions: ``(F,)`` session positions.
        metadata: the content of metadata.json.
        warnings: degradations met on the way, in words.
    """

    out_dir: Path | None
    trajectories: Trajectories | None
    stages: TrajectoryStages | None
    keypoints: LiftedKeypoints | None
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
        # attributed to the first caller outside this module (the stages call this at any depth)
        frame, level = sys._getframe(1), 2  # stacklevel 2 is the caller of warn()
        while frame is not None and frame.f_globals.get("__name__") == __name__:
            frame, level = frame.f_back, level + 1
        warnings.warn(message, ProcessWarning, stacklevel=level)


def resolve_config(
    config: ProcessingConfig | str | Path | None = None, lifting: str | None = None, preset: str | None = None
) -> ProcessingConfig:
    """A :class:`ProcessingConfig` from an object, a YAML file or the defaults, with ``lifting`` laid over.

    Raises:
        ConfigError: unknown keys, impossible values, unknown preset or lifting name.
    """
    if lifting is not None and lifting not in LIFTING_MODES:
        raise ConfigError(f"lifting must be one of {', '.join(LIFTING_MODES)}, got {lifting!r}")
    overrides = {"lifting": {"method": lifting}} if lifting is not None else None
    if isinstance(config, ProcessingConfig):
        if preset is not None:
            raise ConfigError("give either a ProcessingConfig object or a preset, not both")
        if overrides:
            config = replace(config, lifting=replace(config.lifting, method=lifting))
        return config
    return load_processing_config(config, preset=preset, overrides=overrides)




# ---------------------------------------------------------------------------- chunked stages
#: frames per chunk of the depth stage: its (chunk, 2, 21, S, S) windows and their sorting
#: temporaries are the largest arrays of a run; 256 frames keeps them at a few tens of MB
DEPTH_CHUNK_FRAMES = 256
#: frames per chunk of the 2D gap filling (plus the overlap its gaps need on both sides)
GAP_CHUNK_FRAMES = 1024


def fill_gaps_in_chunks(keypoints2d: Tensor | DiskRows, timestamps: np.ndarray, cfg: ProcessingConfig,
                        chunk: int | None = None, allocate=None) -> tuple[Tensor, Tensor]:
    """:func:`fill_short_gaps` over ``chunk`` frames at a time, the same result in bounded memory.

    A frame's fill depends only on the nearest detections before and after it, and only when they
    are at most ``itp.gap_fill_max_s`` apart; each chunk is read with that much time (and one frame)
    of context on both sides, so every frame sees the detections the whole-session call would.

    Args:
        keypoints2d: ``(F, 2, 21, 3)`` pixels and confidence, frames in time order (a tensor, or a
            :class:`~spool.DiskRows` read a chunk at a time).
        timestamps: ``(F,)`` seconds, increasing.
        allocate: with a :class:`~spool.DiskRows` input, where the results go
            (``spool.WorkSpool.allocator()``: files written a chunk at a time); None = tensors.

    Returns:
        ``filled (F, 2, 21, 3)`` and ``was_filled (F, 2, 21)`` bool, as :func:`fill_short_gaps`
        (with ``max_gap_s <= 0`` the input itself, as there).
    """
    chunk = chunk or GAP_CHUNK_FRAMES
    frames, max_gap = keypoints2d.shape[0], cfg.itp.gap_fill_max_s
    args = (cfg.itp.gap_fill_max_s, cfg.itp.gap_fill_confidence_scale, cfg.itp.min_confidence)
    on_disk = isinstance(keypoints2d, DiskRows)
    if on_disk and max_gap <= 0 and frames >= 3:  # nothing is filled: the input itself, as fill_short_gaps
        return keypoints2d, (allocate or _in_memory)("gap_filled", tuple(keypoints2d.shape[:-1]), torch.bool)
    if frames <= chunk or max_gap <= 0:
        return fill_short_gaps(keypoints2d[:] if on_disk else keypoints2d, torch.from_numpy(timestamps), *args)
    if allocate is not None:
        filled = allocate("keypoints_filled", tuple(keypoints2d.shape), keypoints2d.dtype)
        was_filled = allocate("gap_filled", tuple(keypoints2d.shape[:-1]), torch.bool)
    else:
        filled = torch.empty(tuple(keypoints2d.shape), dtype=keypoints2d.dtype)
        was_filled = torch.empty(tuple(keypoints2d.shape[:-1]), dtype=torch.bool)
    for start in range(0, frames, chunk):
        stop = min(start + chunk, frames)
        lo = max(0, int(np.searchsorted(timestamps, timestamps[start] - max_gap, side="left")) - 1)
        hi = min(frames, int(np.searchsorted(timestamps, timestamps[stop - 1] + max_gap, side="right")) + 1)
        part, part_filled = fill_short_gaps(keypoints2d[lo:hi], torch.from_numpy(timestamps[lo:hi]), *args)
        filled[start:stop] = part[start - lo:stop - lo]
        was_filled[start:stop] = part_filled[start - lo:stop - lo]
        del part, part_filled
    return filled, was_filled


def _in_memory(name: str, shape: tuple[int, ...], dtype: torch.dtype, fill=None) -> Tensor:
    """The stages' ``allocate`` without a spool: a CPU tensor (zeros, or ``fill``)."""
    return torch.zeros(shape, dtype=dtype) if fill is None else torch.full(shape, fill, dtype=dtype)


def _row_blocks(values: Tensor | DiskRows, size: int | None = None):
    """``(start, rows)`` of ``values`` ``size`` frames at a time (default ``spool.BLOCK_FRAMES``;
    views of a tensor, copies from a file)."""
    size = size or work_spool.BLOCK_FRAMES
    for start in range(0, int(values.shape[0]), size):
        yield start, values[start:start + size]


def _hands_present(keypoints2d: Tensor | DiskRows) -> Tensor:
    """``(F, 2)`` bool: a hand with at least one detected keypoint, read a block of frames at a time."""
    parts = [(torch.isfinite(block[..., :2]).all(-1) & (block[..., 2] > 0)).any(-1)
             for _, block in _row_blocks(keypoints2d)]
    return torch.cat(parts) if parts else torch.zeros((0, 2), dtype=torch.bool)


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
    if list_stores(session_dir):
        return session_dir
    named = (manifest.get("extra") or {}).get("openpose_json")
    if isinstance(named, str) and (session_dir / named).is_dir():
        notes.warn(f"{session_dir} has no keypoint store; using the OpenPose files in {session_dir / named}")
        return session_dir / named
    return session_dir  # load_keypoints says what to run


def _gather_keypoints(keypoint_set, session_len: int, order: np.ndarray, source: str,
                      allocate=None) -> Tensor | DiskRows:
    """Keypoints ``(F, 2, 21, 3)`` float32 for the session positions ``order``; frames without a row
    are missing. ``allocate`` (``spool.WorkSpool.allocator()``) puts them into a file, written a block
    of frames at a time; a set already on disk with a row per session position in time order
    (what the OpenPose reader writes for ``process``) is used as it is."""
    rows = np.asarray(keypoint_set.positions, dtype=np.int64)
    if rows.size == 0:
        raise ProcessError(f"{source}: the keypoint set has no frames; run `tensorpipe detect` on the session first")
    outside = rows[(rows < 0) | (rows >= session_len)]
    if outside.size:
        raise ProcessError(
            f"{source}: keypoints name session position(s) {outside[:5].tolist()} but the session has {session_len} "
            "frames; are these the keypoints of another session?"
        )
    in_order = order.size == session_len and bool((order == np.arange(session_len)).all())
    given = keypoint_set.keypoints
    if isinstance(given, DiskRows) or allocate is not None:
        if (isinstance(given, DiskRows) and given.dtype == torch.float32 and in_order
                and rows.size == session_len and bool((rows == np.arange(session_len)).all())):
            return given  # on disk, one row per position in time order: nothing to gather
        row_of = np.full(session_len, -1, dtype=np.int64)
        row_of[rows] = np.arange(rows.size)
        full = (allocate or _in_memory)("keypoints2d", (order.size, 2, NUM_KEYPOINTS, 3), torch.float32)
        for start in range(0, order.size, GATHER_BLOCK_FRAMES):
            wanted = row_of[order[start:start + GATHER_BLOCK_FRAMES]]
            block = torch.full((wanted.size, 2, NUM_KEYPOINTS, 3), float("nan"), dtype=torch.float32)
            block[..., 2] = 0.0
            have = np.flatnonzero(wanted >= 0)
            if have.size:
                picked = given[wanted[have]] if isinstance(given, DiskRows) else given[torch.from_numpy(wanted[have])]
                block[torch.from_numpy(have)] = picked.to(torch.float32).cpu()
            full[start:start + wanted.size] = block
        return full
    full = torch.full((session_len, 2, NUM_KEYPOINTS, 3), float("nan"), dtype=torch.float32)
    full[..., 2] = 0.0
    full[torch.from_numpy(rows)] = given.to(torch.float32).cpu()
    if in_order:
        return full  # frames already in time order (the usual case): no second whole-session copy
    return full[torch.from_numpy(order)]


#: frames gathered at a time into a keypoint file
GATHER_BLOCK_FRAMES = 2048


def _bone_metadata(lifted: LiftedKeypoints, config: ProcessingConfig) -> dict[str, Any]:
    lengths = lifted.bone_lengths.tolist()
    by_finger = {finger: [lengths[j] for j in chain] for finger, chain in zip(FINGER_NAMES, FINGER_CHAINS)}
    estimated = lifted.bone_lengths_estimated.tolist()
    if lifted.method == "fit":
        source = "fitted per hand" if any(estimated) else "config"
    elif lifted.bone_length_scale is not None:
        source = "estimated scale x config" if any(estimated) else "config"
    else:
        source = "config" if not any(estimated) else ("estimated" if all(estimated[1:]) else "estimated+config")
    per_hand = {}
    if lifted.hand_bone_lengths is not None:
        for h, name in enumerate(HAND_NAMES):
            row = lifted.hand_bone_lengths[h].tolist()
            per_hand[name] = {finger: [row[j] for j in chain] for finger, chain in zip(FINGER_NAMES, FINGER_CHAINS)}
    return {
        "source": source,
        "model": "per_hand_fit" if lifted.method == "fit" else config.itp.bone_length_model,
        "per_hand_by_finger_m": per_hand,
        "scale": lifted.bone_length_scale,
        "estimation_enabled": config.itp.estimate_bone_lengths,
        "by_finger_m": by_finger,
        "per_keypoint_m": {KEYPOINT_NAMES[j]: lengths[j] for j in range(1, NUM_KEYPOINTS)},
        "estimated": {KEYPOINT_NAMES[j]: bool(estimated[j]) for j in range(1, NUM_KEYPOINTS)},
        "samples": {KEYPOINT_NAMES[j]: int(lifted.bone_length_samples[j]) for j in range(1, NUM_KEYPOINTS)},
        "configured_by_finger_m": {k: list(v) for k, v in config.hand.bone_lengths_m.items()},
        "note": "bone j joins PARENT[j] to keypoint j (kernels/hand_model.py); named by the child keypoint",
    }


class OutputTally:
    """Per hand, what metadata.json counts of the output clock, summed over the pieces written."""

    def __init__(self) -> None:
        self.samples = [0, 0]
        self.valid = [0, 0]
        self.interpolated = [0, 0]
        self.segments = [0, 0]
        self._last = [False, False]

    def add(self, piece: Trajectories) -> None:
        for h in range(2):
            valid = piece.valid[:, h].cpu().numpy().astype(bool)
            if valid.size == 0:
                continue
            self.samples[h] += int(valid.size)
            self.valid[h] += int(valid.sum())
            self.interpolated[h] += int(piece.interpolated[:, h].sum())
            # a segment starts at every valid sample after an invalid one (or at the start)
            starts = valid & ~np.concatenate(([self._last[h]], valid[:-1]))
            self.segments[h] += int(starts.sum())
            self._last[h] = bool(valid[-1])


def _counts(tally: OutputTally, present: Tensor, raw_valid: Tensor, outliers: Tensor, lifted: LiftedKeypoints,
            frame_ok: np.ndarray) -> dict[str, Any]:
    """metadata.json's counts; ``present`` ``(F, 2)`` hands detected, ``raw_valid`` / ``outliers`` ``(F, 2)``."""
    counts: dict[str, Any] = {"frames": int(present.shape[0]), "frames_depth_unreadable": int((~frame_ok).sum())}
    names = lifted.source_names or {}
    tallies = torch.zeros((2, len(names)), dtype=torch.int64)
    for _, block in _row_blocks(lifted.source):  # (in memory or on disk) a block of frames at a time
        for k, code in enumerate(names):
            tallies[:, k] += (block == code).sum(dim=tuple(d for d in range(block.dim()) if d != 1)).cpu()
    for h, name in enumerate(HAND_NAMES):
        source_counts = {name: int(tallies[h, k]) for k, name in enumerate(names.values())}
        samples, valid = tally.samples[h], tally.valid[h]
        counts[name] = {
            "frames_detected": int(present[:, h].sum()),
            "frames_valid": int(raw_valid[:, h].sum()),
            "frames_invalid": int((~raw_valid[:, h]).sum()),
            "frames_orientation_outliers": int(outliers[:, h].sum()),
            "samples": samples,
            "samples_valid": valid,
            "samples_interpolated": tally.interpolated[h],
            "samples_invalid": samples - valid,
            "valid_fraction": valid / samples if samples else 0.0,
            "segments": tally.segments[h],
            "keypoint_sources": source_counts,
        }
    return counts


#: keypoints3d.npz's members in the order they are written (``joint_*`` only for the fit)
NPZ_ORDER = ("t", "positions", "keypoints", "valid", "source", "uv", "measured_depth", "raw_position", "raw_rotation",
             "raw_valid", "orientation_outlier", "raw_aperture", "raw_position_sigma", "raw_rotation_sigma",
             "palm_template", "joint_residual_px", "joint_residual_depth_m", "joint_sigma_m", "frame_index",
             "gap_filled")
#: frames converted and appended to the spooled arrays at a time
SPOOL_CHUNK_FRAMES = 8192
#: output-clock samples resampled and written to the CSVs at a time (``keep_arrays=False``): a
#: piece's working set (its clock, interpolations, rotations and CSV rows) scales with it, so it
#: is kept to the size of a short session's whole output (8192 samples: 82 s at 100 Hz)
OUTPUT_PIECE_SAMPLES = 8192


def _spool_rows(spool: outputs.FrameArrays | None, name: str, values: Tensor | np.ndarray | None, dtype) -> None:
    """Append a whole-session array to ``spool`` ``SPOOL_CHUNK_FRAMES`` frames at a time (so its
    conversion to the file's dtype never copies the whole session).

    The member is the one ``numpy.savez`` writes for ``values.astype(dtype)``: an array whose
    conversion would be Fortran-ordered (an ``(F, 2)`` view of a hands-first ``(2, F)`` tensor)
    is written whole, in that order, as before.
    """
    if spool is None or values is None:
        return
    if isinstance(values, DiskRows):  # C order; read a block at a time
        step = work_spool.BLOCK_FRAMES
        for start in range(0, max(int(values.shape[0]), 1), step):
            spool.append(name, values.numpy(slice(start, start + step)), dtype)
        return
    view = values.detach().cpu().numpy() if isinstance(values, Tensor) else np.asarray(values)
    layout = np.empty_like(view, dtype=dtype)  # the layout astype(dtype) gives, without the copy
    if layout.flags.f_contiguous and not layout.flags.c_contiguous:
        spool.put(name, view.astype(dtype))
        return
    for start in range(0, max(int(view.shape[0]), 1), SPOOL_CHUNK_FRAMES):
        spool.append(name, view[start:start + SPOOL_CHUNK_FRAMES], dtype)


def _spool_lifted(spool: outputs.FrameArrays | None, lifted: LiftedKeypoints) -> None:
    _spool_rows(spool, "keypoints", lifted.points, np.float32)
    _spool_rows(spool, "valid", lifted.valid, bool)
    _spool_rows(spool, "source", lifted.source, np.int8)  # (measured_depth: spooled after the depth stage)
    for name in ("residual_px", "residual_depth_m", "sigma_m"):
        _spool_rows(spool, f"joint_{name}", getattr(lifted, name), np.float32)


def _spool_frames(spool: outputs.FrameArrays | None, stages: TrajectoryStages) -> None:
    _spool_rows(spool, "raw_position", stages.raw_position, np.float64)
    _spool_rows(spool, "raw_rotation", stages.raw_rotation, np.float64)
    _spool_rows(spool, "raw_valid", stages.raw_valid, bool)
    _spool_rows(spool, "orientation_outlier", stages.orientation_outliers, bool)
    _spool_rows(spool, "raw_aperture", stages.raw_aperture, np.float64)
    _spool_rows(spool, "raw_position_sigma", stages.raw_position_sigma, np.float32)
    _spool_rows(spool, "raw_rotation_sigma", stages.raw_rotation_sigma, np.float32)
    if spool is not None:
        spool.put("palm_template", stages.palm_template, np.float64)


def _write_csv_pieces(writers: list[outputs.TrajectoryCsvWriter] | None, piece: Trajectories) -> None:
    if writers is None:
        return
    as_np = lambda x: x.detach().cpu().double().numpy()  # noqa: E731
    for h, writer in enumerate(writers):
        writer.write(
            as_np(piece.t), as_np(piece.position[:, h]), as_np(piece.quaternion[:, h]), as_np(piece.rpy[:, h]),
            piece.valid[:, h].cpu().numpy(), None if piece.aperture is None else as_np(piece.aperture[:, h]),
            None if piece.grasp is None else piece.grasp[:, h].cpu().numpy(),
        )


def _take(holder: Any, name: str) -> Any:
    """``holder.name``, set to None on the way: the caller passes on its only reference."""
    value = getattr(holder, name)
    setattr(holder, name, None)
    return value


def finish_outputs(out_dir: Path, spool: outputs.FrameArrays, metadata: dict[str, Any]) -> None:
    """Move the streamed CSVs, keypoints3d.npz (from the spooled arrays) and metadata.json into
    ``out_dir`` as a whole: into a staging folder, then renamed into ``out_dir``
    (``outputs.staged_process_output``), so a failed run (disk full) leaves the previous run as it
    was and a reader never sees a mix of two runs."""
    files = spool.close()
    with outputs.staged_process_output(out_dir, (metadata.get("session") or {}).get("path")) as stage:
        for name in HAND_NAMES:
            os.replace(outputs.trajectory_path(spool.folder, name), outputs.trajectory_path(stage, name))
        outputs.write_keypoints3d(stage / outputs.KEYPOINTS_NAME, {k: files[k] for k in NPZ_ORDER if k in files})
        outputs.write_metadata(stage / outputs.METADATA_NAME, metadata)


def _progress_bar(total: int, enabled: bool, description: str):
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc=description, disable=not enabled, leave=False)


def run_process(
    session_dir: str | Path,
    out_dir: str | Path | None,
    keypoints: str | Path | Any | None = None,
    lifting: str | None = None,
    config: ProcessingConfig | str | Path | None = None,
    device: str | torch.device = "cpu",
    *,
    preset: str | None = None,
    force: bool = False,
    progress: bool = False,
    dtype: torch.dtype = torch.float64,
    command: str | None = None,
    threads: int | None = 1,
    keep_arrays: bool = True,
) -> ProcessResult:
    """The whole ``tensorpipe process`` command from Python.

    Args:
        session_dir: the session folder.
        out_dir: where to write (see :func:`outputs.prepare_output_folder`); None = write nothing.
        keypoints: a keypoint store file, a folder of OpenPose JSON files, a ``KeypointSet``, or
            None for the session's newest store.
        lifting: ``fit`` (the hand-model fit), ``itp`` (thesis ITP, exact solve), ``itp-sweep``
            (thesis) or ``naive``; overrides ``lifting.method``; None = the config's.
        config: a ``ProcessingConfig``, a YAML file (over the defaults) or None.
        device: where the tensor stages run (``cpu`` / ``cuda``); filtering runs on CPU.
        preset: a bundled preset under the user file (``thesis_grasp``).
        force: write into a non-empty folder that is not a previous process output.
        progress: show a tqdm progress bar.
        dtype: floating point type of the tensor stages.
        command: the command line that asked for this run, recorded in ``metadata.json``.
        threads: torch CPU threads for the run (restored after it; :func:`machine.torch_threads`:
            1 is the fast setting for these many small tensor operations, above all when other
            jobs share the cores); None = leave torch's setting.
        keep_arrays: return the whole session's tensors in the result (lifting, trajectory stages,
            output trajectories). False (the CLI, batch) keeps memory flat in the session's length:
            every per-frame array goes to disk as soon as it is final and the output trajectories
            are computed and written a piece at a time; the result then holds the metadata only.
            The files are the same bytes either way.

    Raises:
        ProcessError, ConfigError, outputs.OutputError, SessionError, KeypointStoreError: input that
        cannot be processed, with a message naming the file and what to do.
    """
    with torch_threads(threads if torch.device(device).type == "cpu" else None):
        return _run_process(session_dir, out_dir, keypoints, lifting, config, device, preset=preset, force=force,
                            progress=progress, dtype=dtype, command=command, keep_arrays=keep_arrays)


def _run_process(
    session_dir: str | Path,
    out_dir: str | Path | None,
    keypoints: str | Path | Any | None,
    lifting: str | None,
    config: ProcessingConfig | str | Path | None,
    device: str | torch.device,
    *,
    preset: str | None,
    force: bool,
    progress: bool,
    dtype: torch.dtype,
    command: str | None,
    keep_arrays: bool,
) -> ProcessResult:
    """:func:`run_process` at the thread count it set."""
    started = time.perf_counter()
    timing: dict[str, float] = {}
    notes = _Notes()
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ProcessError("--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    cfg = resolve_config(config, lifting, preset)
    session_dir = Path(session_dir)
    out_path = outputs.prepare_output_folder(out_dir, session_dir, force) if out_dir is not None else None
    # with keep_arrays=False the stages' per-frame working arrays live in files of a staging folder
    # inside OUT (spool.WorkSpool), removed however the run ends
    work = None
    if out_path is not None and not keep_arrays:
        work = WorkSpool(tempfile.mkdtemp(prefix=STAGING_PREFIX + "work-", dir=out_path))
    try:
        return _run_session(session_dir, out_path, keypoints, cfg, device, progress=progress, dtype=dtype,
                            command=command, keep_arrays=keep_arrays, started=started, timing=timing, notes=notes,
                            work=work)
    finally:
        if work is not None:
            work.discard()


def _run_session(session_dir, out_path, keypoints, cfg, device, *, progress, dtype, command, keep_arrays, started,
                 timing, notes, work) -> ProcessResult:
    """:func:`_run_process` once the output folder (and the working spool ``work``) exist."""
    allocate = work.allocator() if work is not None else None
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
        keypoint_set = load_keypoints(keypoints, session=session, allocate=allocate)
        keypoint_source = str(keypoint_set.source or keypoints)
    order = _session_order(np.asarray(session.timestamps, dtype=np.float64), notes, session_dir)
    timestamps = np.asarray(session.timestamps, dtype=np.float64)[order]
    keypoints2d = _gather_keypoints(keypoint_set, len(session), order, keypoint_source, allocate)
    keypoint_info = {"source": keypoint_source, "backend": keypoint_set.backend, "settings": keypoint_set.settings,
                     "frames": len(keypoint_set)}
    # left/right identities by continuity before anything is lifted: a frame whose hands the
    # detector swapped would otherwise put each hand where the other is (corrected in place)
    # (in place: the gathered copy, in memory or in OUT's work spool, never the user's store)
    tracked = enforce_consistency(keypoints2d.numpy() if isinstance(keypoints2d, Tensor) else keypoints2d, timestamps,
                                  cfg.tracking, inplace=True)
    keypoint_info["tracking"] = tracked.counts()
    if tracked.frames_corrected:
        log.info(f"{keypoint_source}: the left/right consistency pass exchanged the hands in "
                   f"{int(tracked.swapped.sum())} frame(s) and dropped a second copy of one hand in "
                   f"{int(tracked.duplicates_removed.sum())} (tracking in the settings)")
    del tracked
    del keypoint_set  # the store's whole-session keypoints: only the gathered copy goes on
    timing["load_s"] = time.perf_counter() - tick
    if order.size == 1:
        notes.warn(f"{session_dir}: a single frame; the trajectory has one sample and is not filtered")

    present = _hands_present(keypoints2d)  # (F, 2)
    for h, name in enumerate(HAND_NAMES):
        if not bool(present[:, h].any()):
            notes.warn(f"{keypoint_source}: the {name} hand is never detected; its trajectory is all invalid")

    # every per-frame array of keypoints3d.npz goes to disk when it is final and is forgotten
    # (outputs.FrameArrays, in a staging folder inside OUT); the CSVs are written piece by piece
    spool = None
    if out_path is not None:
        spool = outputs.FrameArrays(tempfile.mkdtemp(prefix=STAGING_PREFIX + "frames-", dir=out_path), order.size)
    handed_over = [keypoints2d]  # _process_frames takes the only reference and frees it when spooled
    del keypoints2d
    try:
        stages, lifted, tally, frame_ok, gap_count, clock = _process_frames(
            session, session_dir, cfg, timestamps, order, handed_over, present, resample_rate, device, dtype,
            progress, notes, timing, spool, keep_arrays, work)
        timing["total_s"] = time.perf_counter() - started
        metadata = _metadata(session, session_dir, cfg, timestamps, keypoint_info, lifted, stages, tally, clock,
                             present, frame_ok, gap_count, device, dtype, command, notes, timing)
        if out_path is not None:
            tick = time.perf_counter()
            spool.put("t", timestamps, np.float64)
            spool.put("positions", order, np.int64)
            spool.put("frame_index", np.asarray(session.frame_indices, dtype=np.int64)[order], np.int64)
            finish_outputs(out_path, spool, metadata)
            timing["write_s"] = time.perf_counter() - tick
    finally:
        if spool is not None:
            spool.discard()
    if not keep_arrays:
        stages, lifted = None, None
    return ProcessResult(out_path, None if stages is None else stages.output, stages, lifted, timestamps, order,
                         metadata, list(notes.messages))


def _process_frames(session, session_dir, cfg, timestamps, order, handed_over, present, resample_rate, device, dtype,
                    progress, notes, timing, spool, keep_arrays, work=None):
    """Stages 1-8 of :func:`run_process`, each per-frame array spooled (and dropped) once final.

    With ``work`` (a ``spool.WorkSpool``) the stages' whole-session working arrays
    (2D keypoints and their gap-filled copy, joint depths, the lifting's joints, masks, sources and
    sigmas) are files, each written and read back a block of frames at a time.

    Returns the trajectory stages (per frame; the clocks' trajectories only with ``keep_arrays``),
    the lifting, the output tally, ``frame_ok``, the gap-filled keypoint count and
    ``(output frame, uniform rate, output rate)``.
    """
    keypoints2d = handed_over.pop()  # (F, 2, 21, 3) float32
    # the 2D keypoints are CPU tensors; the depths and the lifting's results are read back to the
    # stages' device, as their tensors were
    allocate = None if work is None else work.allocator()
    on_device = None if work is None else work.allocator(device)
    _spool_rows(spool, "uv", keypoints2d, np.float32)
    # short 2D gaps of single keypoints (detector drops) filled before depth sampling
    keypoints_used, gap_filled = fill_gaps_in_chunks(keypoints2d, timestamps, cfg, allocate=allocate)
    del keypoints2d
    gap_count = sum(int(block.sum()) for _, block in _row_blocks(gap_filled))
    _spool_rows(spool, "gap_filled", gap_filled, bool)
    del gap_filled

    tick = time.perf_counter()
    with _progress_bar(order.size, progress, "depth at keypoints") as bar:
        # the depth windows' working set is proportional to the chunk, not to the session
        depth_cfg = replace(cfg, batch_frames=min(cfg.batch_frames, DEPTH_CHUNK_FRAMES))
        measured, frame_ok = measure_session_depths(session, order, keypoints_used, depth_cfg, device, dtype, bar.update,
                                                    allocate=on_device)
    timing["depth_s"] = time.perf_counter() - tick
    if (~frame_ok).any():
        first = int(session.frame_indices[order[np.flatnonzero(~frame_ok)[0]]])
        notes.warn(f"{session_dir}: {int((~frame_ok).sum())} frame(s) have unreadable depth (first: frame {first}); "
                   "their keypoints are invalid")
    if bool(present.any()) and not any(bool(torch.isfinite(block).any()) for _, block in _row_blocks(measured)):
        notes.warn(f"{session_dir}: no valid depth at any keypoint (depth all 0 / outside {cfg.depth.min_m}-"
                   f"{cfg.depth.max_m} m); every trajectory is invalid")

    _spool_rows(spool, "measured_depth", measured, np.float32)

    tick = time.perf_counter()
    # views of the float32 keypoints: the lifting converts them a block of frames at a time
    # (or of their file, read a block at a time)
    if isinstance(keypoints_used, DiskRows):
        uv, confidence = keypoints_used.select(np.s_[..., :2]), keypoints_used.select(np.s_[..., 2])
    else:
        uv, confidence = keypoints_used[..., :2], keypoints_used[..., 2]
    with _progress_bar(order.size, progress, f"lifting ({cfg.lifting.method})") as bar:
        lifted = lift_measured(uv, measured, confidence, session.camera, cfg, timestamps, progress=bar.update,
                               dtype=dtype, device=device, allocate=on_device)
    del uv, confidence, keypoints_used, measured
    timing["lift_s"] = time.perf_counter() - tick
    _spool_lifted(spool, lifted)
    if not keep_arrays:  # on disk now; the trajectory stage needs only points, masks, sources and sigmas
        lifted.measured_depth = lifted.residual_px = lifted.residual_depth_m = None

    tick = time.perf_counter()
    if keep_arrays:
        frames = smoothed_frames(lifted.points, lifted.valid, timestamps, cfg, resample_rate,
                                 source=lifted.source, joint_sigma_m=lifted.sigma_m)
    else:  # the only references handed over: the stage frees the joints once it has the per-frame poses
        # the smoothers' forward states in the work spool too (files reused by their re-runs)
        frames = smoothed_frames(_take(lifted, "points"), _take(lifted, "valid"), timestamps, cfg, resample_rate,
                                 source=lifted.source, joint_sigma_m=_take(lifted, "sigma_m"),
                                 allocate=None if work is None else work.reusing_allocator())
    tally = OutputTally()
    writers = None
    if spool is not None:
        writers = [outputs.TrajectoryCsvWriter(outputs.trajectory_path(spool.folder, name)) for name in HAND_NAMES]
    try:
        if keep_arrays:
            stages = frame_stages(frames, *resample_frames(frames, cfg))
            pieces = [stages.output]
        else:
            stages = frame_stages(frames, None, None, None)
            # the raw per-frame arrays to their files first, then dropped (the metadata needs only
            # the masks): not in memory next to the output pieces
            _spool_frames(spool, stages)
            for name in ("raw_position", "raw_rotation", "raw_aperture", "raw_position_sigma", "raw_rotation_sigma"):
                setattr(stages, name, None)
            pieces = output_chunks(frames, cfg, OUTPUT_PIECE_SAMPLES)
        for piece in pieces:
            tally.add(piece)
            _write_csv_pieces(writers, piece)
            output_frame, output_rate = piece.frame, piece.rate_hz
        for writer in writers or ():
            writer.close()
    except BaseException:
        for writer in writers or ():
            writer._abandon()
        raise
    if keep_arrays:
        _spool_frames(spool, stages)
    timing["trajectory_s"] = time.perf_counter() - tick
    for h, name in enumerate(HAND_NAMES):
        if bool(present[:, h].any()) and not tally.valid[h]:
            notes.warn(f"the {name} hand has no frame with both its position keypoint "
                       f"{cfg.trajectory.position_keypoint} and orientation keypoints "
                       f"{list(cfg.trajectory.orientation_keypoints)} in 3D; its trajectory is all invalid")

        if cfg.trajectory.orientation_method == "palm" and stages.orientation_method[h] != "palm" and bool(present[:, h].any()):
            notes.warn(f"the {name} hand has too few frames with {TEMPLATE_MIN_POINTS} of its six palm points "
                       f"(0, 1, 5, 9, 13, 17), or a palm point seen in too few, for a palm template; its "
                       f"orientation is the triple {list(cfg.trajectory.orientation_keypoints)}")
    return stages, lifted, tally, frame_ok, gap_count, (output_frame, frames.rate_hz, output_rate)


def _metadata(session, session_dir, cfg, timestamps, keypoint_info, lifted, stages, tally, clock, present,
              frame_ok, gap_count, device, dtype, command, notes, timing) -> dict[str, Any]:
    output_frame, uniform_rate, output_rate = clock
    counts = _counts(tally, present, stages.raw_valid, stages.orientation_outliers, lifted, frame_ok)
    counts["keypoints_gap_filled"] = gap_count
    frame_info = {
        "name": output_frame,
        "camera_to_target": cfg.output.camera_to_target,
        "convention": "camera = OpenCV camera frame (x right, y down, z forward), metres",
        "keypoints3d_frame": "camera",
        "hand_frame": hand_frame_metadata(stages, cfg),
    }
    return {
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
        "keypoints": keypoint_info,
        "lifting": cfg.lifting.method,
        "source_codes": {str(code): name for code, name in (lifted.source_names or {}).items()},
        "device": str(device),
        "dtype": str(dtype).replace("torch.", ""),
        "settings": to_mapping(cfg),
        "clock": {
            "resample_rate_hz": uniform_rate,
            "output_rate_hz": output_rate,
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


def summary_lines(result: ProcessResult) -> list[str]:
    """The short summary the CLI prints at the end."""
    meta = result.metadata
    counts = meta["counts"]
    lines = [
        f"{counts['frames']} frames, {meta['clock']['resample_rate_hz']:g} Hz clock -> "
        f"{counts[HAND_NAMES[0]]['samples']} samples at {meta['clock']['output_rate_hz']:g} Hz, frame: {meta['frame']['name']}",
    ]
    for name in HAND_NAMES:
        c = counts[name]
        lines.append(
            f"  {name:5s}: detected in {c['frames_detected']} frames, valid {100 * c['valid_fraction']:.1f}% of samples "
            f"({c['samples_interpolated']} interpolated, {c['segments']} segment(s))"
        )
    tracking = meta.get("keypoints", {}).get("tracking") or {}
    if tracking.get("tracking_frames_corrected"):
        lines.append(f"left/right consistency: {tracking['tracking_swaps']} frame(s) with the hands exchanged back, "
                     f"{tracking['tracking_duplicates_removed']} with a second copy of a hand dropped")
    lines.append(f"bone lengths: {meta['bone_lengths']['source']}; took {meta['timing_s']['total_s']:.2f} s")
    if result.out_dir is not None:
        lines.append(f"wrote {result.out_dir}")
    return lines
