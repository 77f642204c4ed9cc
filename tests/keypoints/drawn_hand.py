"""A shaded open hand drawn with OpenCV, with its exact 21 keypoints: the detector tests' images.

No freely licensed hand photograph ships with the packages we depend on (the MediaPipe wheel holds
models, no images), so the tests draw one: an open hand with the palm
towards the camera, a forearm, rounded (distance-transform) shading, knuckle creases and nails, on a
textured background. The keypoints are the drawing's own skeleton, so they are exact ground truth.
"""

from __future__ import annotations

import numpy as np

#: 21 keypoints of an open hand in units of the wrist -> middle-MCP distance, image axes (x right,
#: y down), fingers up, thumb towards -x. Drawn with nails, so the camera sees the *back* of the
#: hand: this is the person's *right* hand seen by a non-mirrored camera (``flip``: the left hand).
OPEN_HAND = np.array([
    (0.00, 0.00),
    (-0.28, -0.18), (-0.50, -0.38), (-0.66, -0.58), (-0.80, -0.76),
    (-0.24, -1.00), (-0.30, -1.42), (-0.33, -1.67), (-0.35, -1.88),
    (0.00, -1.04), (0.00, -1.52), (0.00, -1.80), (0.00, -2.02),
    (0.21, -0.98), (0.25, -1.40), (0.28, -1.64), (0.30, -1.84),
    (0.40, -0.88), (0.48, -1.18), (0.52, -1.36), (0.55, -1.52),
])
_CHAINS = ((0, 1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20))
#: finger widths at base, in the same units
_WIDTHS = (0.21, 0.19, 0.20, 0.19, 0.16)


def hand_keypoints(centre_xy: tuple[float, float], size_px: float, angle_deg: float = 0.0, flip: bool = False) -> np.ndarray:
    """``(21, 2)`` pixel keypoints of :data:`OPEN_HAND`.

    Args:
        centre_xy: pixel position of the palm centre (midway wrist -> middle MCP).
        size_px: wrist-to-middle-fingertip length in pixels (the "hand size" of the benchmark).
        angle_deg: in-plane rotation, counter-clockwise on screen.
        flip: mirror horizontally (thumb towards +x).
    """
    points = OPEN_HAND.copy()
    if flip:
        points[:, 0] *= -1
    scale = size_px / 2.02
    points = points - OPEN_HAND[9] / 2.0
    theta = np.deg2rad(angle_deg)
    rot = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    return points @ rot.T * scale + np.asarray(centre_xy, dtype=np.float64)


def _background(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    import cv2

    base = rng.uniform(60, 160, size=3)
    noise = rng.normal(0, 1, size=(height // 8 + 1, width // 8 + 1, 3)).astype(np.float32)
    noise = cv2.resize(cv2.GaussianBlur(noise, (0, 0), 2), (width, height), interpolation=cv2.INTER_CUBIC)
    ramp = np.linspace(-25, 25, width, dtype=np.float32)[None, :, None]
    return np.clip(base + 18 * noise + ramp, 0, 255).astype(np.float32)


def render_hand(
    height: int = 424,
    width: int = 512,
    hands: list[dict] | None = None,
    seed: int = 0,
    skin_bgr: tuple[int, int, int] = (120, 150, 205),
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Draw hands (back towards the camera, nails visible) on a textured background.

    Args:
        hands: one mapping per hand: ``centre`` (x, y) pixels, ``size`` px, optional ``angle``
            degrees and ``flip``; default one hand of 180 px in the image centre.
        skin_bgr: base skin colour, BGR.

    Returns:
        ``(H, W, 3)`` uint8 BGR image and, per hand, its ``(21, 2)`` keypoints in pixels.
    """
    import cv2

    rng = np.random.default_rng(seed)
    hands = hands or [{"centre": (width / 2, height / 2), "size": 180.0}]
    image = _background(height, width, rng)
    truths = []
    for hand in hands:
        points = hand_keypoints(hand["centre"], hand["size"], hand.get("angle", 0.0), hand.get("flip", False))
        truths.append(points)
        unit = hand["size"] / 2.02
        mask = np.zeros((height, width), np.uint8)
        # forearm: from the wrist away from the fingers
        down = points[0] - points[9]
        down /= np.linalg.norm(down)
        side = np.array([-down[1], down[0]])
        arm = np.array([points[0] + side * 0.42 * unit, points[0] - side * 0.42 * unit,
                        points[0] - side * 0.55 * unit + down * 3 * unit, points[0] + side * 0.55 * unit + down * 3 * unit])
        cv2.fillConvexPoly(mask, np.round(arm * 16).astype(np.int32), 255, cv2.LINE_AA, shift=4)
        palm = points[[0, 1, 2, 5, 9, 13, 17]]
        cv2.fillConvexPoly(mask, np.round(cv2.convexHull(palm.astype(np.float32)).reshape(-1, 2) * 16).astype(np.int32),
                           255, cv2.LINE_AA, shift=4)
        for chain, width_units in zip(_CHAINS, _WIDTHS):
            for k, (a, b) in enumerate(zip(chain[:-1], chain[1:])):
                thickness = max(1, int(round(width_units * unit * (1 - 0.1 * k))))
                cv2.line(mask, tuple(np.round(points[a] * 16).astype(int)), tuple(np.round(points[b] * 16).astype(int)),
                         255, thickness, cv2.LINE_AA, shift=4)
                cv2.circle(mask, tuple(np.round(points[b] * 16).astype(int)), thickness // 2, 255, -1, cv2.LINE_AA, shift=4)
        # rounded shading: brighter towards the middle of each limb
        dist = cv2.distanceTransform((mask > 127).astype(np.uint8), cv2.DIST_L2, 5)
        limb = max(1.0, 0.1 * unit)
        shade = 0.55 + 0.45 * np.sqrt(np.clip(dist / limb, 0, 1))
        skin = np.asarray(skin_bgr, np.float32) * shade[..., None]
        # knuckle creases and nails
        creases = np.zeros((height, width), np.float32)
        for chain in _CHAINS[1:]:
            for j in chain[1:3]:
                direction = points[j] - points[j - 1]
                normal = np.array([-direction[1], direction[0]]) / (np.linalg.norm(direction) + 1e-9)
                half = 0.08 * unit
                cv2.line(creases, tuple(np.round((points[j] - normal * half) * 16).astype(int)),
                         tuple(np.round((points[j] + normal * half) * 16).astype(int)), 1.0, max(1, int(0.02 * unit)),
                         cv2.LINE_AA, shift=4)
        creases = cv2.GaussianBlur(creases, (0, 0), max(0.5, 0.01 * unit))
        skin *= (1 - 0.35 * creases)[..., None]
        for chain in _CHAINS:
            tip, before = points[chain[-1]], points[chain[-2]]
            centre = tip + (before - tip) * 0.25
            angle = np.degrees(np.arctan2(*(tip - before)[::-1]))
            axes = (max(1, int(0.09 * unit)), max(1, int(0.06 * unit)))
            cv2.ellipse(skin, tuple(np.round(centre).astype(int)), axes, angle, 0, 360, (175, 185, 225), -1, cv2.LINE_AA)
        alpha = cv2.GaussianBlur(mask.astype(np.float32) / 255.0, (0, 0), max(0.6, 0.004 * unit))[..., None]
        image = image * (1 - alpha) + skin * alpha
    image = image + rng.normal(0, 2.0, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8), truths
