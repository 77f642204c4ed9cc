"""Fixtures of the keypoint tests: small real sessions written with the project's SessionWriter."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handtraj.kernels.camera import PinholeCamera
from .drawn_hand import render_hand
from handtraj.tensorpipe.session import SessionWriter


@pytest.fixture
def make_session():
    """``make_session(path, frames, hands=None, depth_mm=1000)`` -> session folder.

    ``hands(i)`` gives the render_hand ``hands`` list of frame ``i`` (None: background only).
    """

    def make(path: Path, frames: int = 5, hands=None, depth_mm: int = 1000, rate_hz: float = 15.0) -> Path:
        with SessionWriter(path, PinholeCamera.thesis_kinect_v2(), nominal_rate_hz=rate_hz) as writer:
            for i in range(frames):
                if hands is None:
                    image = np.full((424, 512, 3), 90, np.uint8)
                else:
                    image, _ = render_hand(hands=hands(i), seed=i)
                writer.write_frame(image, np.full((424, 512), depth_mm, np.uint16), i / rate_hz)
        return path

    return make
