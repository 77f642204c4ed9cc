"""Left/right temporal consistency: keep each hand's identity by position continuity.

Detectors swap hands from one frame to the next and report the same hand twice (two "right" hands,
or OpenPose's left and right boxes both locking onto one hand). This pass goes through the frames
in time order and, for each frame, chooses between keeping the detector's labels and swapping
them — a 2x2 assignment whose cost is the distance of each hand to the last position of the
identity it would be given, in units of hand size. Then:

- **duplicates**: two hands whose centres are closer than ``duplicate_fraction`` hand sizes are one
  hand; the copy farther from its identity's last position (or with the lower confidence) is dropped;
- **swaps**: the labels are swapped when that is cheaper by more than ``switch_margin`` hand sizes;
  an identity not seen within ``max_gap_s`` has no position and costs ``unknown_cost``;
- **majority**: within a *segment* (a stretch in which at least one hand stays tracked), continuity
  fixes identities only relative to each other; if most of the segment's frames were swapped, the
  detector's labels were right and the segment's first frames wrong, so the whole segment is
  flipped back. The detector's label thus decides which hand is which, continuity keeps it stable.

The decisions are sequential by nature (each depends on the identities chosen before), so the
loop runs over frames with the per-frame centres, sizes and costs computed batched beforehand.
:class:`IdentityTracker` holds those per-frame decisions; ``detect`` and ``process`` run
:func:`enforce_consistency` over a whole session, ``live`` the tracker frame by frame (no
majority pass: it cannot look ahead).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from handtraj.tensorpipe.config import TrackingConfig  # also imported from here (keypoints.detect)
from handtraj.tensorpipe.keypoints.store import valid_mask


@dataclass
class TrackingResult:
    """Output of :func:`enforce_consistency`.

    Attributes:
        keypoints: ``(F, 2, 21, 3)`` corrected keypoints (float32).
        swapped: ``(F,)`` bool, frames whose left and right were exchanged.
        duplicates_removed: ``(F,)`` bool, frames where one of two copies of a hand was dropped.
        reasons: frame row -> texts, for the store.
    """

    keypoints: np.ndarray
    swapped: np.ndarray
    duplicates_removed: np.ndarray
    reasons: dict[int, list[str]] = field(default_factory=dict)

    @property
    def frames_corrected(self) -> int:
        return int((self.swapped | self.duplicates_removed).sum())

    def counts(self) -> dict[str, int]:
        return {"tracking_frames_corrected": self.frames_corrected,
                "tracking_swaps": int(self.swapped.sum()),
                "tracking_duplicates_removed": int(self.duplicates_removed.sum())}


def hand_centres_and_sizes(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and size of every hand.

    Args:
        keypoints: ``(*, 21, 3)`` pixels + confidence (NaN / 0 where missing).

    Returns:
        ``(*, 2)`` mean of the present keypoints (NaN if none) and ``(*,)`` box diagonal in pixels
        (NaN if none, at least 1 px otherwise).
    """
    valid = valid_mask(keypoints)
    xy = np.where(valid[..., None], keypoints[..., :2], np.nan)
    count = valid.sum(axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN hands give NaN, as intended
        centre = np.nanmean(xy, axis=-2)
        size = np.linalg.norm(np.nanmax(xy, axis=-2) - np.nanmin(xy, axis=-2), axis=-1)
    size = np.where(count > 0, np.maximum(size, 1.0), np.nan)
    return centre, size


#: keypoint k of a hand against keypoint MIRROR[k] of the other: the same fingers of a mirrored
#: hand (thumb <-> little, index <-> ring), as a left-hand model reads a right hand
_MIRROR = np.array([0] + list(range(17, 21)) + list(range(13, 17)) + list(range(9, 13)) + list(range(5, 9))
                   + list(range(1, 5)))


def _same_keypoints(hands: np.ndarray, tolerance_px: float) -> bool:
    """Whether the two ``(2, 21, 3)`` hands are one hand reported twice: the median distance of the
    keypoints both have, in the same order or mirrored (:data:`_MIRROR`), within ``tolerance_px``.

    Two hands close together (a clap, one hand over the other) have close centres too, but their
    keypoints lie a finger's width or more apart; two reports of one hand only by the detector's
    jitter. Fewer than 3 keypoints in common: decided by the centres alone (True).
    """
    valid = valid_mask(hands)
    best = np.inf
    for order in (slice(None), _MIRROR):
        other, other_valid = hands[1, order], valid[1, order]
        both = valid[0] & other_valid
        if both.sum() < 3:
            return True
        best = min(best, float(np.median(np.linalg.norm(hands[0, both, :2] - other[both, :2], axis=-1))))
    return best < tolerance_px


class IdentityTracker:
    """The per-frame decisions of :func:`enforce_consistency`, one frame at a time (causal: no
    majority pass), for a live stream.

    The state is each identity's last centre and time; a frame's decision is a few scalar
    distances, computed in plain floats (a session of an hour is ~50k frames: numpy's per-call
    overhead on 2-vectors would be most of the pass).

    Args:
        config: thresholds (``enabled: false``: frames pass unchanged).
    """

    def __init__(self, config: TrackingConfig = TrackingConfig()) -> None:
        self.config = config
        self.last_pos = [(math.nan, math.nan), (math.nan, math.nan)]
        self.last_time = [-math.inf, -math.inf]
        self.swaps = 0
        self.duplicates = 0

    def tracked(self, now: float) -> bool:
        """Whether any identity has a recent position (within ``max_gap_s`` of ``now``)."""
        return any(now - t <= self.config.max_gap_s for t in self.last_time)

    def _cost(self, x: float, y: float, size: float, identity: int, now: float) -> float:
        c = self.config
        lx, ly = self.last_pos[identity]
        if now - self.last_time[identity] > c.max_gap_s or math.isnan(lx) or math.isnan(ly):
            return c.unknown_cost
        return math.hypot(x - lx, y - ly) / size

    def step(self, hands: np.ndarray, now: float, centres=None, sizes=None, confidence=None) -> tuple[bool, int | None]:
        """Correct one frame's ``(2, 21, 3)`` (left, right) hands in place.

        Args:
            hands: the frame's keypoints (pixels + confidence).
            now: its time, seconds.
            centres, sizes, confidence: ``(2, 2)``, ``(2,)``, ``(2,)`` (nested sequences of floats
                welcome) of :func:`hand_centres_and_sizes` and the summed confidences, when computed
                for many frames at once.

        Returns:
            ``(swapped, dropped)``: whether left and right were exchanged, and which hand (0 left,
            1 right, in the labels before the exchange) was dropped as a second copy of the other.
        """
        c = self.config
        if not c.enabled:
            return False, None
        if centres is None:
            centres, sizes = hand_centres_and_sizes(hands)
            confidence = np.where(valid_mask(hands), hands[..., 2], 0).sum(axis=-1)
        (x0, y0), (x1, y1) = (tuple(map(float, centres[0])), tuple(map(float, centres[1])))
        s0, s1 = float(sizes[0]), float(sizes[1])
        present = [not math.isnan(s0), not math.isnan(s1)]
        if not (present[0] or present[1]):
            return False, None
        xy, size_of = [(x0, y0), (x1, y1)], [s0, s1]
        dropped = None
        if present[0] and present[1]:
            size = 0.5 * (s0 + s1)
            if (math.hypot(x0 - x1, y0 - y1) < c.duplicate_fraction * size
                    and _same_keypoints(hands, c.duplicate_keypoint_fraction * size)):
                # one hand reported twice: keep the copy that fits its identity best
                fit = [self._cost(*xy[h], size_of[h], h, now) for h in (0, 1)]
                dropped = 0 if (fit[0], -float(confidence[0])) > (fit[1], -float(confidence[1])) else 1
                hands[dropped] = (np.nan, np.nan, 0.0)
                present[dropped] = False
                self.duplicates += 1
        keep = sum(self._cost(*xy[h], size_of[h], h, now) for h in (0, 1) if present[h])
        swap = sum(self._cost(*xy[h], size_of[h], 1 - h, now) for h in (0, 1) if present[h])
        swapped = swap + c.switch_margin < keep
        if swapped:
            hands[:] = hands[::-1].copy()
            xy, present = xy[::-1], present[::-1]
            self.swaps += 1
        for h in (0, 1):
            if present[h]:
                self.last_pos[h] = xy[h]
                self.last_time[h] = now
        return swapped, dropped


#: frames read at a time by :func:`enforce_consistency` from keypoints that are not an array in memory
BLOCK_FRAMES = 4096


def enforce_consistency(
    keypoints,
    timestamps: Optional[np.ndarray] = None,
    config: TrackingConfig = TrackingConfig(),
    inplace: bool = False,
) -> TrackingResult:
    """Fix left/right swaps and duplicated hands over a sequence.

    Args:
        keypoints: ``(F, 2, 21, 3)`` (left, right) pixels + confidence, frames in time order.
        timestamps: ``(F,)`` seconds; default: 30 Hz frame numbers.
        config: thresholds.
        inplace: correct ``keypoints`` in place (no whole-session copy); the result's
            ``keypoints`` is then ``keypoints`` itself. A float32 array is changed in memory; any
            other rows object with ``shape``, ``obj[a:b]`` (an array or CPU tensor of those rows)
            and ``obj[a:b] = rows`` (a file of rows, ``process``'s work spool) is read and written
            :data:`BLOCK_FRAMES` frames at a time.

    Returns:
        A :class:`TrackingResult`; reasons are keyed by row ``0..F-1``.
    """
    blocks = inplace and not isinstance(keypoints, np.ndarray) and hasattr(keypoints, "shape")
    if not blocks and not (inplace and isinstance(keypoints, np.ndarray) and keypoints.dtype == np.float32):
        keypoints = np.array(keypoints, dtype=np.float32, copy=True)
    shape = tuple(keypoints.shape)
    if len(shape) != 4 or shape[1:] != (2, 21, 3):
        raise ValueError(f"keypoints must have shape (F, 2, 21, 3), got {shape}")
    frames = shape[0]
    times = np.arange(frames) / 30.0 if timestamps is None else np.asarray(timestamps, dtype=np.float64)
    swapped = np.zeros(frames, dtype=bool)
    duplicates = np.zeros(frames, dtype=bool)
    reasons: dict[int, list[str]] = {}
    if not config.enabled or frames == 0:
        return TrackingResult(keypoints, swapped, duplicates, reasons)

    step = BLOCK_FRAMES if blocks else max(frames, 1)
    tracker = IdentityTracker(config)
    segment = np.full(frames, -1)
    segment_id = -1
    for first in range(0, frames, step):
        rows = keypoints[first:first + step]
        rows = np.array(rows, dtype=np.float32) if blocks else rows  # a copy from a file; else a view
        centres, sizes = hand_centres_and_sizes(rows)  # (B, 2, 2), (B, 2)
        confidence = np.where(valid_mask(rows), rows[..., 2], 0).sum(axis=-1)  # (B, 2)
        present_any = np.isfinite(sizes).any(axis=-1).tolist()
        centres, sizes, confidence = centres.tolist(), sizes.tolist(), confidence.tolist()
        now = times[first:first + step].tolist()
        changed = False
        for i in range(len(present_any)):
            if not present_any[i]:
                continue
            f = first + i
            if not tracker.tracked(now[i]):
                segment_id += 1
            segment[f] = segment_id
            swapped[f], drop = tracker.step(rows[i], now[i], centres[i], sizes[i], confidence[i])
            changed = changed or swapped[f] or drop is not None
            if drop is not None:
                duplicates[f] = True
                reasons.setdefault(f, []).append(
                    f"{('left', 'right')[drop]}: dropped, a second copy of the {('left', 'right')[1 - drop]} hand")
        if blocks and changed:
            keypoints[first:first + step] = rows

    # majority: a segment mostly swapped means its start was wrong, not the detector
    flip = np.zeros(frames, dtype=bool)
    for s in range(segment_id + 1):
        rows = np.flatnonzero(segment == s)
        if rows.size and swapped[rows].sum() * 2 > rows.size:
            flip[rows] = True
    for first in np.unique(np.flatnonzero(flip) // step) * step:
        rows = keypoints[first:first + step]
        rows = np.array(rows, dtype=np.float32) if blocks else rows
        pick = flip[first:first + len(rows)]
        rows[pick] = rows[pick][:, ::-1].copy()
        if blocks:
            keypoints[first:first + step] = rows
    swapped ^= flip
    for f in np.flatnonzero(swapped):
        reasons.setdefault(int(f), []).append("both: left and right exchanged by the consistency pass")
    return TrackingResult(keypoints, swapped, duplicates, reasons)
