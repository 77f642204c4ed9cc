"""The in-memory form of 2D hand keypoints and its conventions, shared by every reader and writer.

``keypoints[f, h, k] = (x, y, confidence)``: x (column) and y (row) in pixels, origin at the
top-left pixel centre, confidence in 0..1. Hands are ``(left, right)`` = the person's real left and
right hand; keypoints in the 21-point OpenPose/MediaPipe order. A missing keypoint is
``x = y = NaN`` with confidence 0 (never 0, 0). The store (:mod:`.store`), the OpenPose JSON reader
(:mod:`.openpose_json`) and the colour-to-registered mapping (:mod:`.color_mapping`) all build on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from handtraj.kernels.hand_model import NUM_KEYPOINTS


class KeypointStoreError(ValueError):
    """A keypoint store (or OpenPose folder) that cannot be read or written; names the file."""


@dataclass
class KeypointSet:
    """2D keypoints of both hands over a run of session frames.

    Attributes:
        positions: ``(F,)`` int64 session positions (rows of frames.csv) the rows belong to.
        keypoints: ``(F, 2, 21, 3)`` float32: x, y in registered-frame pixels, confidence;
            x = y = NaN and confidence 0 where missing.
        backend: detector that produced them (``openpose-json``, ``openpose``, ``mediapipe``, ...).
        settings: the settings the backend ran with.
        reasons: session position -> why hands/keypoints of that frame are missing (human text).
        counts: summary numbers (frames, hands detected, missing per reason, corrections, ...).
        source: the file or folder the set was read from (None when built in memory).
    """

    positions: np.ndarray
    keypoints: torch.Tensor
    backend: str
    settings: dict
    reasons: dict[int, list[str]] = field(default_factory=dict)
    counts: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    @property
    def valid(self) -> torch.Tensor:
        """``(F, 2, 21)`` bool: keypoint present (finite and confidence > 0)."""
        return valid_mask(self.keypoints)

    @property
    def hand_present(self) -> torch.Tensor:
        """``(F, 2)`` bool: at least one keypoint of that hand present."""
        return self.valid.any(dim=-1)


def valid_mask(keypoints: torch.Tensor | np.ndarray):
    """``(*, 21)`` bool mask of present keypoints for ``(*, 21, 3)`` keypoints (tensor or array)."""
    if isinstance(keypoints, torch.Tensor):
        return torch.isfinite(keypoints[..., :2]).all(dim=-1) & (keypoints[..., 2] > 0)
    keypoints = np.asarray(keypoints)
    return np.isfinite(keypoints[..., :2]).all(axis=-1) & (keypoints[..., 2] > 0)


def empty_keypoints(frames: int) -> np.ndarray:
    """``(frames, 2, 21, 3)`` float32, every keypoint missing (NaN, NaN, 0)."""
    out = np.full((frames, 2, NUM_KEYPOINTS, 3), np.nan, dtype=np.float32)
    out[..., 2] = 0.0
    return out


def normalize_missing(keypoints: np.ndarray) -> np.ndarray:
    """Enforce the store's missing-value convention on ``(*, 21, 3)`` keypoints (a copy, float32).

    A keypoint with a non-finite coordinate or confidence, or confidence <= 0, becomes
    ``(NaN, NaN, 0)``.
    """
    out = np.array(keypoints, dtype=np.float32, copy=True)
    bad = ~(np.isfinite(out).all(axis=-1) & (out[..., 2] > 0))
    out[bad] = (np.nan, np.nan, 0.0)
    return out


def check_hand(hand: np.ndarray, width: int, height: int, margin_px: float) -> Optional[str]:
    """Why a ``(21, 3)`` hand cannot be used in a ``width`` x ``height`` image, or None."""
    return check_hands(hand[None], width, height, margin_px)[0]


def check_hands(hands: np.ndarray, width: int, height: int, margin_px: float) -> list[Optional[str]]:
    """:func:`check_hand` of every hand of ``hands`` ``(N, 21, 3)`` (x, y pixels, confidence) at once."""
    hands = np.asarray(hands)
    xy, confidence = hands[..., :2], hands[..., 2]
    present = confidence > 0  # (N, 21)
    non_finite = ~np.isfinite(confidence).all(-1) | (present[..., None] & ~np.isfinite(xy)).any((-1, -2))
    low, high_x, high_y = -0.5 - margin_px, width - 0.5 + margin_px, height - 0.5 + margin_px
    with np.errstate(invalid="ignore"):
        outside = present & ((xy[..., 0] < low) | (xy[..., 0] > high_x) | (xy[..., 1] < low) | (xy[..., 1] > high_y))
    reasons: list[Optional[str]] = [None] * hands.shape[0]
    for n in np.flatnonzero(non_finite | ~present.any(-1) | outside.any(-1)).tolist():
        if non_finite[n]:
            reasons[n] = "non-finite value (NaN/inf)"
        elif not present[n].any():
            reasons[n] = "no keypoint found (all 0,0,0)"
        else:
            x, y = xy[n, np.argmax(outside[n])]
            reasons[n] = f"keypoint outside the {width}x{height} image (x={x:.1f}, y={y:.1f})"
    return reasons
