"""The hand model as tensors, and the depth at keypoints driven by the processing config.

``HandConfig`` (YAML, per finger, degrees) becomes the ``(21,)`` / ``(21, 2)`` arrays the kernels
use (per keypoint, radians, bones indexed by their child keypoint); ``DepthConfig`` gives the skin
to joint-centre offset of every keypoint. :func:`keypoint_depths` chains :mod:`kernels.depth` with
those settings; :func:`fill_short_gaps` fills short 2D gaps before it. The lifting itself is
``tensorpipe.process.lifting``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from handtraj.kernels.camera import PinholeCamera, pixel_rays
from handtraj.kernels.depth import sample_surface_depth, surface_to_centre
from handtraj.kernels.hand_model import FINGER_CHAINS, FINGER_NAMES, NUM_KEYPOINTS
from handtraj.tensorpipe.config import DepthConfig, HandConfig


def bone_lengths_tensor(
    hand: HandConfig, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> Tensor:
    """``(21,)`` metres: entry ``j`` is bone ``PARENT[j] -> j``; entry 0 (no bone) is NaN."""
    lengths = [float("nan")] * NUM_KEYPOINTS
    for finger, chain in zip(FINGER_NAMES, FINGER_CHAINS):
        for joint, length in zip(chain, hand.bone_lengths_m[finger]):
            lengths[joint] = float(length)
    return torch.tensor(lengths, dtype=dtype, device=device)


def angle_limits_tensor(
    hand: HandConfig,
    margin_deg: float = 0.0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tensor:
    """``(21, 2)`` radians: the range of the eq. 4.7 angle at ``PARENT[j]`` tested when placing ``j``.

    ``joint_limits_deg[finger][i]`` is the angle at the chain's keypoint ``i`` (0 = the first
    joint after the wrist), tested when placing keypoint ``i + 1``. Rows of the wrist and of the
    first joint of every chain are NaN (the thesis tests no angle on the wrist->first link).
    ``margin_deg`` widens every range on both sides; the ITP leaves it 0 and passes the margin to
    :func:`kernels.itp.lift_hands` instead (don't apply it twice).
    """
    limits = [[float("nan"), float("nan")] for _ in range(NUM_KEYPOINTS)]
    for finger, chain in zip(FINGER_NAMES, FINGER_CHAINS):
        for joint, (low, high) in zip(chain[1:], hand.joint_limits_deg[finger]):
            limits[joint] = [math.radians(low - margin_deg), math.radians(high + margin_deg)]
    return torch.tensor(limits, dtype=dtype, device=device)


def surface_offsets_tensor(
    depth: DepthConfig, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> Tensor:
    """``(21,)`` metres from the measured skin to the joint centre: wrist, finger MCPs 5/9/13/17
    (inside the palm), the other finger joints."""
    offsets = torch.full((NUM_KEYPOINTS,), float(depth.surface_offset_finger_m), dtype=dtype, device=device)
    offsets[0] = float(depth.surface_offset_wrist_m)
    offsets[[5, 9, 13, 17]] = float(depth.surface_offset_mcp_m)
    return offsets


def keypoint_depths(
    windows: Tensor, uv: Tensor, camera: PinholeCamera, depth: DepthConfig
) -> tuple[Tensor, Tensor]:
    """Joint-centre depths at hand keypoints from depth windows around them.

    Args:
        windows: ``(*, 21, S, S)`` metres around each keypoint (``Session.depth_windows`` or
            :func:`kernels.depth.extract_windows`), 0 = no measurement.
        uv: ``(*, 21, 2)`` the keypoints' pixels (column, row); NaN where missing.
        camera: intrinsics of the depth image.
        depth: sampling settings and skin offsets.

    Returns:
        ``centre_depth (*, 21)`` metres (surface + offset along the ray; NaN where no surface)
        and ``surface_valid (*, 21)`` bool.
    """
    surface, valid = sample_surface_depth(
        windows, depth.min_m, depth.max_m, depth.surface_tolerance_m, depth.min_surface_pixels
    )
    size, core = windows.shape[-1], depth.core_window_px
    if 0 < core < size:
        # the keypoint's own surface is the one at its pixel: the nearest surface of the small
        # core window wins, unless the pixel missed the hand (no surface there, or only one far
        # behind the nearest surface of the whole window)
        cut = (size - core) // 2
        core_surface, core_valid = sample_surface_depth(
            windows[..., cut:cut + core, cut:cut + core], depth.min_m, depth.max_m, depth.surface_tolerance_m,
            min(depth.min_surface_pixels, core * core),
        )
        # a core surface far behind the window's nearest one is the background past the hand
        own = core_valid & (~valid | (core_surface <= surface + depth.core_max_behind_m))
        surface = torch.where(own, core_surface, surface)
        valid = own | valid
    finite = torch.isfinite(uv).all(-1, keepdim=True)
    rays = pixel_rays(torch.where(finite, uv, torch.zeros_like(uv)), camera).to(surface.dtype)
    offsets = surface_offsets_tensor(depth, surface.dtype, surface.device)
    valid = valid & finite.squeeze(-1)
    centre = surface_to_centre(surface, rays, offsets)
    return torch.where(valid, centre, torch.full_like(centre, float("nan"))), valid


def fill_short_gaps(
    keypoints: Tensor, timestamps: Tensor, max_gap_s: float, confidence_scale: float, min_confidence: float,
    min_hand_keypoints: int = 6,
) -> tuple[Tensor, Tensor]:
    """Fill short 2D gaps of every keypoint by linear interpolation in time (batched, no frame loop).

    A keypoint is present where its pixel is finite and its confidence at least ``min_confidence``.
    A missing keypoint between two present ones of the same hand and joint, which are at most
    ``max_gap_s`` apart, gets the pixel interpolated linearly in time between them and the
    confidence ``confidence_scale * min(both)`` (it stays recognisable, and a downstream threshold
    can drop it). Longer gaps and the ends of the recording are left alone: no extrapolation.
    Only hands with at least ``min_hand_keypoints`` present keypoints in the frame are filled.

    Args:
        keypoints: ``(F, *, 21, 3)`` pixels (column, row) and confidence, frames in time order.
        timestamps: ``(F,)`` seconds, increasing.
        max_gap_s: largest time between the detections around a gap.
        confidence_scale: in ``(0, 1]``.
        min_confidence: presence threshold (``itp.min_confidence``).

    Returns:
        ``filled (F, *, 21, 3)`` and ``was_filled (F, *, 21)`` bool.
    """
    F = keypoints.shape[0]
    present = torch.isfinite(keypoints[..., :2]).all(-1) & (keypoints[..., 2] >= min_confidence)
    if F < 3 or max_gap_s <= 0:
        return keypoints, torch.zeros_like(present)
    t = torch.as_tensor(timestamps, dtype=torch.float64, device=keypoints.device)
    index = torch.arange(F, device=keypoints.device).view(F, *([1] * (present.dim() - 1))).expand_as(present)
    before = torch.where(present, index, -1).cummax(0).values  # last present frame at or before each
    after = torch.where(present, index, F).flip(0).cummin(0).values.flip(0)  # first present at or after
    # only joints of a hand that is seen in the frame: a whole-hand drop is the trajectory
    # stage's gap to interpolate (resample.max_gap_s), not 21 guessed pixels
    hand_seen = present.sum(-1, keepdim=True) >= min_hand_keypoints
    fill = ~present & hand_seen & (before >= 0) & (after < F)
    before_c, after_c = before.clamp(0, F - 1), after.clamp(0, F - 1)
    t_before, t_after = t[before_c], t[after_c]
    fill &= (t_after - t_before) <= max_gap_s
    weight = ((t[index] - t_before) / (t_after - t_before).clamp(min=1e-9)).to(keypoints.dtype).unsqueeze(-1)
    gather = lambda rows: torch.gather(keypoints, 0, rows.unsqueeze(-1).expand_as(keypoints))  # noqa: E731
    first, second = gather(before_c), gather(after_c)
    pixel = first[..., :2] + weight * (second[..., :2] - first[..., :2])
    confidence = confidence_scale * torch.minimum(first[..., 2:], second[..., 2:])
    filled = torch.where(fill.unsqueeze(-1), torch.cat((pixel, confidence), -1), keypoints)
    return filled, fill
