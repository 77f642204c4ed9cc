"""2D keypoints as a detector (OpenPose) would report them for the simulated frames.

Ground-truth projection plus: white pixel noise and a slowly varying bias (AR(1) over frames),
larger for occluded joints; a per-finger offset shared by the finger's joints (mostly along the
finger, growing towards the tip, AR(1) over frames: a finger drifts as a whole, as real
detectors' errors do); now and
then two neighbouring fingers' joints exchanged (the detector confuses the fingers); keypoints dropped (more often when occluded); whole hands missed;
occasional left/right swaps; outliers thrown several pixels away with a plausible confidence;
confidences that are lower for occluded and displaced keypoints. Points outside the image are
not reported (OpenPose cannot place them there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from handtraj.kernels.hand_model import FINGER_CHAINS

from .config import DetectorSimConfig

#: how much of its finger's shared offset each joint of a chain takes (base .. tip)
FINGER_OFFSET_WEIGHT = np.array([0.4, 0.7, 0.9, 1.0])


@dataclass
class Detections:
    """``keypoints`` ``(F, 2, 21, 3)``: x, y pixels and confidence, NaN/0 where missing.

    ``swapped`` ``(F,)`` bool marks frames whose hands were exchanged; ``outlier`` ``(F, 2, 21)``
    marks thrown keypoints and ``finger_swapped`` ``(F, 2, 21)`` keypoints that belong to the
    neighbouring finger (both after the hand swap, i.e. as written).
    """

    keypoints: np.ndarray
    swapped: np.ndarray
    outlier: np.ndarray
    finger_swapped: np.ndarray | None = None


def _ar1(shape: tuple[int, ...], sigma: float, rho: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary AR(1) over axis 0 with marginal sd ``sigma``."""
    drive = rng.standard_normal(shape) * sigma * np.sqrt(1 - rho**2)
    drive[0] = drive[0] / np.sqrt(1 - rho**2)
    return lfilter([1.0], [1.0, -rho], drive, axis=0)


def finger_offsets(uv: np.ndarray, config: DetectorSimConfig, rng: np.random.Generator) -> np.ndarray:
    """``(F, H, 21, 2)`` pixels: one slowly drifting offset per finger, shared by its joints.

    A detector places a finger's joints on the finger it sees, so the shared offset is mostly
    along the finger (``finger_sigma_px``) and less across it (``finger_across_ratio`` of that).
    The wrist gets none; a finger's joints take ``FINGER_OFFSET_WEIGHT`` of it from base to tip.

    Args:
        uv: ``(F, H, 21, 2)`` true projections (their finger directions orient the offsets).
    """
    frames, hands = uv.shape[:2]
    sigma = config.finger_sigma_px * np.array([1.0, config.finger_across_ratio])
    shared = _ar1((frames, hands, len(FINGER_CHAINS), 2), 1.0, config.finger_correlation, rng) * sigma
    out = np.zeros((frames, hands, 21, 2))
    for finger, chain in enumerate(FINGER_CHAINS):
        along = uv[:, :, chain[-1]] - uv[:, :, chain[0]]
        length = np.linalg.norm(along, axis=-1, keepdims=True)
        along = np.where(np.isfinite(length) & (length > 1e-6), along / np.where(length > 1e-6, length, 1.0), [1.0, 0.0])
        across = np.stack((-along[..., 1], along[..., 0]), -1)
        offset = shared[:, :, finger, :1] * along + shared[:, :, finger, 1:] * across  # (F, H, 2)
        out[:, :, list(chain)] = offset[:, :, None] * FINGER_OFFSET_WEIGHT[None, None, :, None]
    return out


def swap_fingers(points: np.ndarray, rate: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Exchange the joints beyond the knuckle of two neighbouring fingers in some hand-frames.

    Args:
        points: ``(F, H, 21, C)``.
        rate: probability per hand and frame.

    Returns:
        the points and ``(F, H, 21)`` bool marking the exchanged keypoints.
    """
    F_, H_ = points.shape[:2]
    out = points.copy()
    marked = np.zeros((F_, H_, 21), dtype=bool)
    events = np.argwhere(rng.random((F_, H_)) < rate)
    pairs = rng.integers(1, len(FINGER_CHAINS) - 1, len(events))  # index..ring with its ulnar neighbour
    for (f, h), k in zip(events, pairs):
        a, b = list(FINGER_CHAINS[k][1:]), list(FINGER_CHAINS[k + 1][1:])
        out[f, h, a], out[f, h, b] = points[f, h, b], points[f, h, a]
        marked[f, h, a + b] = True
    return out, marked


def detect(uv: np.ndarray, occluded: np.ndarray, width: int, height: int, config: DetectorSimConfig,
           rng: np.random.Generator) -> Detections:
    """Simulated detections.

    Args:
        uv: ``(F, 2, 21, 2)`` true projections of the joint centres, pixels.
        occluded: ``(F, 2, 21)`` bool, the joint's own surface is not what the camera sees.
        width, height: image size.
    """
    F_, H_, K_ = occluded.shape
    factor = np.where(occluded, config.occluded_sigma_factor, 1.0)[..., None]
    white = rng.standard_normal((F_, H_, K_, 2)) * config.pixel_sigma_px
    bias = _ar1((F_, H_, K_, 2), config.correlated_sigma_px, config.correlation, rng)
    # separate stream: the per-joint noise stays the same draw whatever the finger settings are
    finger_rng = np.random.default_rng(rng.integers(2**63))
    noise = factor * (white + bias) + finger_offsets(uv, config, finger_rng)
    points = uv + noise
    # a confused finger comes with the confidence of a good detection (the detector is sure of it)
    error = np.linalg.norm(noise, axis=-1)
    points, finger_swapped = swap_fingers(points, config.finger_swap, finger_rng)
    confidence = np.where(occluded, rng.normal(0.38, 0.14, (F_, H_, K_)), rng.normal(0.74, 0.12, (F_, H_, K_)))
    confidence = confidence - 0.03 * error
    outlier = rng.random((F_, H_, K_)) < config.outlier
    angle = rng.uniform(0, 2 * np.pi, (F_, H_, K_))
    distance = rng.uniform(*config.outlier_px, (F_, H_, K_))
    throw = np.stack((np.cos(angle), np.sin(angle)), -1) * distance[..., None]
    points = np.where(outlier[..., None], points + throw, points)
    confidence = np.where(outlier, rng.uniform(0.2, 0.6, (F_, H_, K_)), confidence)
    confidence = np.clip(confidence, 0.02, 0.98)
    dropped = rng.random((F_, H_, K_)) < np.where(occluded, config.drop_occluded, config.drop_visible)
    dropped |= (rng.random((F_, H_)) < config.hand_drop)[..., None]
    outside = (points[..., 0] < 0) | (points[..., 0] > width - 1) | (points[..., 1] < 0) | (points[..., 1] > height - 1)
    dropped |= outside | ~np.isfinite(points).all(-1)
    keypoints = np.concatenate((points, confidence[..., None]), axis=-1)
    keypoints[dropped] = (np.nan, np.nan, 0.0)
    outlier &= ~dropped
    swapped = rng.random(F_) < config.swap
    keypoints[swapped] = keypoints[swapped][:, ::-1]
    outlier[swapped] = outlier[swapped][:, ::-1]
    finger_swapped &= ~dropped
    finger_swapped[swapped] = finger_swapped[swapped][:, ::-1]
    return Detections(keypoints=keypoints, swapped=swapped, outlier=outlier, finger_swapped=finger_swapped)
