"""2D keypoints of a live frame and the joint-centre depth under them.

Two providers, one interface (``keypoints(frame) -> (2, 21, 3)`` pixels + confidence, hands
``(left, right)``, NaN / 0 where missing):

- :class:`StoredKeypoints` replays keypoints detected before (the session's keypoint store or a
  folder of OpenPose JSON, as ``process --keypoints`` reads them), looked up by session position;
- :class:`TrackerKeypoints` runs the MediaPipe tracker (video-mode tracking,
  :mod:`handtraj.tensorpipe.keypoints.mediapipe_backend`) on the registered colour frame.

:func:`joint_depths` is the depth stage of ``process`` (the nearest consistent surface in a
small window, moved from skin to joint centre) on one frame.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from handtraj.kernels.hand_model import NUM_KEYPOINTS
from handtraj.tensorpipe.keypoints.keypoint_set import check_hand


def _missing() -> np.ndarray:
    out = np.full((2, NUM_KEYPOINTS, 3), np.nan, dtype=np.float32)
    out[..., 2] = 0.0
    return out


class StoredKeypoints:
    """Keypoints detected earlier, for a replay (fast: no detector runs).

    Args:
        path: a keypoint store (``.npz``), a session folder (its newest store) or a folder of
            OpenPose JSON files (``handtraj.tensorpipe.keypoints.store.load_keypoints``).
        session: the replayed session (positions are checked against it).
    """

    name = "stored"

    def __init__(self, path, session) -> None:
        from handtraj.tensorpipe.keypoints.store import load_keypoints

        self.set = load_keypoints(path, session=session)
        self.source = str(self.set.source or path)
        self._rows = {int(p): i for i, p in enumerate(self.set.positions)}
        self._keypoints = self.set.keypoints.numpy()

    def keypoints(self, frame) -> np.ndarray:
        if frame.position is None:
            raise ValueError("stored keypoints need a replayed frame (a session position); use the detector live")
        row = self._rows.get(frame.position)
        return _missing() if row is None else self._keypoints[row].copy()

    def close(self) -> None:
        pass


class TrackerKeypoints:
    """The MediaPipe hand tracker on the registered colour frame, frame after frame.

    Args:
        config: :class:`~handtraj.tensorpipe.keypoints.mediapipe_backend.MediaPipeConfig` (its
            ``image`` must be ``registered`` or ``auto``: live frames are registered).
        outside_margin_px: a hand with keypoints this far outside the image is refused (as ``detect``).
    """

    name = "mediapipe"

    def __init__(self, config=None, outside_margin_px: float = 2.0) -> None:
        from handtraj.tensorpipe.keypoints.mediapipe_backend import MediaPipeConfig, MediaPipeHandDetector

        self.detector = MediaPipeHandDetector(config or MediaPipeConfig())
        self.source = f"mediapipe {self.detector.version}"
        self.margin = outside_margin_px
        self.errors = 0

    def keypoints(self, frame) -> np.ndarray:
        if frame.rgb is None:
            raise ValueError("the detector needs the colour frame")
        try:
            hands = self.detector.detect(frame.rgb)
        except Exception:
            self.detector.reset()  # tracking restarts with a whole-frame search, as `detect` does
            raise
        height, width = frame.rgb.shape[:2]
        for h in range(2):
            if (hands[h, :, 2] > 0).any() and check_hand(hands[h], width, height, self.margin) is not None:
                hands[h] = _missing()[h]
        return hands

    def close(self) -> None:
        self.detector.close()


def joint_depths(depth_m: np.ndarray, keypoints: np.ndarray, camera, depth_config) -> Tensor:
    """Joint-centre depth at each keypoint of one frame.

    Args:
        depth_m: ``(H, W)`` float32 metres, 0 where invalid.
        keypoints: ``(2, 21, 3)`` pixels (column, row) + confidence, NaN where missing.
        camera: the registered frame's intrinsics. depth_config: ``ProcessingConfig.depth``.

    Returns:
        ``(2, 21)`` float64 metres, NaN where no surface.
    """
    from handtraj.kernels.depth import extract_windows
    from handtraj.tensorpipe.hand import keypoint_depths

    uv = torch.from_numpy(np.asarray(keypoints[..., :2], dtype=np.float64))
    size = depth_config.window_px
    windows = extract_windows(torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32)),
                              uv.reshape(2 * NUM_KEYPOINTS, 2), size)
    windows = windows.reshape(2, NUM_KEYPOINTS, size, size).to(torch.float64)
    measured, _ = keypoint_depths(windows, uv, camera, depth_config)
    return measured
