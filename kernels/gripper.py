"""Gripper command from the hand: thumb-index aperture and a grasp / open state with hysteresis.

The seventh degree of freedom of a demonstration is how far the hand is open: the distance from
the thumb tip (keypoint 4) to the index tip (keypoint 8), the two fingers of a pinch, which is
what a two-finger gripper reproduces. The grasp state switches to closed when the aperture drops
below ``close_m`` and back to open only when it rises above ``open_m`` (> ``close_m``), so noise
around one threshold does not make the gripper chatter.
"""

from __future__ import annotations

import torch
from torch import Tensor

THUMB_TIP, INDEX_TIP = 4, 8


def aperture(points: Tensor, valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Thumb-tip to index-tip distance.

    Args:
        points: ``(*, 21, 3)`` keypoints in metres, NaN where missing.
        valid: ``(*, 21)`` bool (default: where finite).

    Returns:
        ``aperture (*,)`` metres (NaN where a tip is missing) and ``valid (*,)`` bool.
    """
    if points.dim() < 2 or points.shape[-2:] != (21, 3):
        raise ValueError(f"points must have shape (*, 21, 3), got {tuple(points.shape)}")
    distance = torch.linalg.vector_norm(points[..., THUMB_TIP, :] - points[..., INDEX_TIP, :], dim=-1)
    ok = torch.isfinite(distance)
    if valid is not None:
        ok = ok & valid[..., THUMB_TIP] & valid[..., INDEX_TIP]
    return torch.where(ok, distance, float("nan")), ok


def grasp_state(aperture_m: Tensor, valid: Tensor, close_m: float, open_m: float) -> Tensor:
    """Grasp (True) / open (False) over time with hysteresis, without a loop over samples.

    Every valid sample below ``close_m`` sets the state to grasp, every one above ``open_m`` to
    open; in between (and across invalid samples) the last state holds; before the first decisive
    sample the hand counts as open.

    Args:
        aperture_m: ``(*, T)`` metres. valid: ``(*, T)`` bool.
        close_m, open_m: thresholds, ``0 < close_m < open_m``.

    Returns:
        ``(*, T)`` bool; meaningful where ``valid`` (the caller leaves the others empty).
    """
    if not 0 < close_m < open_m:
        raise ValueError(f"grasp thresholds need 0 < close_m < open_m, got {close_m}, {open_m}")
    if aperture_m.shape != valid.shape:
        raise ValueError(f"aperture and valid must have one shape, got {tuple(aperture_m.shape)} / {tuple(valid.shape)}")
    T = aperture_m.shape[-1]
    closes = valid & (aperture_m < close_m)
    opens = valid & (aperture_m > open_m)
    steps = torch.arange(1, T + 1, device=aperture_m.device).expand(aperture_m.shape)
    # index (1-based) of the latest decisive sample up to each one; 0 = none yet
    latest = torch.cummax(torch.where(closes | opens, steps, 0), dim=-1).values
    state_at = torch.gather(closes, -1, (latest - 1).clamp_min(0))
    return state_at & (latest > 0)
