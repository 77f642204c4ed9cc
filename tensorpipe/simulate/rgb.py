"""Registered colour frame for overlays: the rendered labels painted and shaded (OpenCV BGR)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from . import depth_render as R

#: BGR colour per surface label (skin for the hands and forearms)
_SKIN = (120, 150, 205)
_PALETTE = np.zeros((128, 3), dtype=np.float32)
_PALETTE[:] = (90, 90, 90)
for _hand in (0, 1):
    for _part in range(R.LABELS_PER_HAND):
        _PALETTE[R.hand_label(_hand, _part)] = _SKIN
    _PALETTE[R.hand_label(_hand, R.UPPER_ARM)] = (110, 60, 40)  # sleeve
_PALETTE[R.LEATHER] = (40, 75, 125)
_PALETTE[R.TORSO] = (105, 55, 35)
_PALETTE[R.HEAD] = _SKIN
_PALETTE[R.WALL] = (185, 190, 195)
_PALETTE[R.FLOOR] = (95, 110, 120)


class Painter:
    """Paints BGR frames from labels and incidence; a fixed grain texture stands in for the leather's."""

    def __init__(self, height: int, width: int, rng: np.random.Generator):
        grain = cv2.GaussianBlur(rng.normal(0.0, 1.0, (height, width)).astype(np.float32), (0, 0), 1.2)
        self.grain = torch.from_numpy(1.0 + 0.12 * grain / max(float(grain.std()), 1e-6))
        self.palette = torch.from_numpy(_PALETTE)
        self.rng = rng

    def paint(self, label: torch.Tensor, cos_incidence: torch.Tensor) -> np.ndarray:
        """``(T, H, W)`` labels and incidence to ``(T, H, W, 3)`` uint8 BGR."""
        colour = self.palette[label.long()]
        shade = 0.35 + 0.65 * cos_incidence.float().clamp(0, 1)
        leather = (label == R.LEATHER).float()
        grain = self.grain[: label.shape[1], : label.shape[2]] if label.shape[1:] != self.grain.shape else self.grain
        shade = shade * (1.0 + leather * (grain - 1.0))
        return np.clip((colour * shade.unsqueeze(-1)).numpy(), 0, 255).astype(np.uint8)

    def paint_frames(self, result, static: np.ndarray) -> np.ndarray:
        """Frames of a render: the static scene's colours, the moving region painted per frame.

        Args:
            result: a ``render.RenderResult`` with its ``region``.
            static: ``(H, W, 3)`` uint8, :meth:`paint` of the static scene.
        """
        T = result.label.shape[0]
        out = np.repeat(static[None], T, axis=0)
        v0, v1, u0, u1 = result.region
        grain, self.grain = self.grain, self.grain[v0:v1, u0:u1]
        try:
            out[:, v0:v1, u0:u1] = self.paint(result.label[:, v0:v1, u0:u1], result.cos_incidence[:, v0:v1, u0:u1])
        finally:
            self.grain = grain
        for frame in out:  # registered colour is resampled from a larger image: a slight blur
            cv2.blur(frame, (2, 2), dst=frame)
        return out
