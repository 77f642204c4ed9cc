"""OpenPose through its Python API (``pyopenpose``), with the thesis' flags by default.

OpenPose is not on PyPI: it is built from source with ``-DBUILD_PYTHON=ON`` (CUDA GPU recommended)
and its ``python/`` build folder put on ``PYTHONPATH``; ``model_folder`` must point at its
``models/`` (the ``getModels`` script downloads them — at install time, never here). Without it,
run the ``openpose`` binary with ``--write_json DIR`` on the session's images and use
``tensorpipe detect SESSION --backend openpose-json --json DIR``.

Per frame the person with the highest summed hand confidence is used (as for JSON files); a frame
on which OpenPose raises is marked missing with the error and the run goes on.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from handtraj.kernels.hand_model import NUM_KEYPOINTS
from handtraj.tensorpipe.config import to_mapping
from handtraj.tensorpipe.keypoints.openpose_json import OpenPosePerson, select_person

log = logging.getLogger(__name__)

INSTALL_HINT = (
    "the openpose backend needs OpenPose's Python API (pyopenpose), which is not on PyPI: build "
    "OpenPose with -DBUILD_PYTHON=ON (https://github.com/CMU-Perceptual-Computing-Lab/openpose, "
    "doc/installation), add its build/python folder to PYTHONPATH and set openpose.model_folder "
    "(or $OPENPOSE_MODELS). Alternatively run the OpenPose binary with --hand --write_json DIR on the "
    "session's frames and use `tensorpipe detect SESSION --backend openpose-json --json DIR`, or use "
    "the embedded CPU detector: --backend mediapipe"
)


@dataclass(frozen=True)
class OpenPoseConfig:
    """OpenPose flags (``configs/detect.yaml``, section ``openpose``); defaults = the thesis' run.

    Attributes:
        model_folder: OpenPose's ``models/`` folder; empty: ``$OPENPOSE_MODELS``.
        hand, hand_detector, hand_net_resolution, hand_scale_range, hand_scale_number,
        number_people_max, maximize_positives, net_resolution: OpenPose flags of the same name.
        extra_flags: any further OpenPose flags, passed as they are.
    """

    model_folder: str = ""
    hand: bool = True
    hand_detector: int = 1
    hand_net_resolution: str = "-1x368"
    hand_scale_range: float = 0.4
    hand_scale_number: int = 6
    number_people_max: int = 1
    maximize_positives: bool = False
    net_resolution: str = "-1x368"
    extra_flags: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.hand_detector not in (0, 1, 2, 3):
            raise ValueError(f"hand_detector must be 0..3, got {self.hand_detector}")
        if self.hand_scale_number < 1 or not 0 <= self.hand_scale_range <= 1:
            raise ValueError("hand_scale_number must be >= 1 and hand_scale_range within 0..1")

    def flags(self) -> dict[str, Any]:
        """The parameter mapping ``WrapperPython.configure`` takes."""
        model_folder = self.model_folder or os.environ.get("OPENPOSE_MODELS", "")
        if not model_folder:
            raise ValueError("set openpose.model_folder (or $OPENPOSE_MODELS) to OpenPose's models/ folder")
        flags = {
            "model_folder": model_folder, "hand": self.hand, "hand_detector": self.hand_detector,
            "hand_net_resolution": self.hand_net_resolution, "hand_scale_range": self.hand_scale_range,
            "hand_scale_number": self.hand_scale_number, "number_people_max": self.number_people_max,
            "maximize_positives": self.maximize_positives, "net_resolution": self.net_resolution,
            "display": 0, "render_pose": 0,
        }
        flags.update(self.extra_flags)
        return flags


def import_pyopenpose():
    """The ``pyopenpose`` module (``from openpose import pyopenpose`` or a top-level build)."""
    try:
        from openpose import pyopenpose as op  # the layout `make install` produces
        return op
    except ImportError:
        pass
    try:
        import pyopenpose as op  # build/python/openpose on PYTHONPATH
        return op
    except ImportError as exc:
        raise ImportError(f"{INSTALL_HINT} ({exc})") from None


def _hand(array: Any, person: int) -> np.ndarray | None:
    if array is None or np.ndim(array) != 3 or person >= np.shape(array)[0]:
        return None
    hand = np.array(array[person], dtype=np.float32).reshape(NUM_KEYPOINTS, 3)
    absent = (hand == 0).all(axis=1)
    hand[absent] = (np.nan, np.nan, 0.0)
    return hand


class OpenPoseHandDetector:
    """``pyopenpose`` over single frames; :meth:`detect` returns ``(2, 21, 3)`` image pixels."""

    name = "openpose"

    def __init__(self, config: OpenPoseConfig = OpenPoseConfig()):
        self._op = import_pyopenpose()
        self.config = config
        self._wrapper = self._op.WrapperPython()
        self._wrapper.configure(config.flags())
        self._wrapper.start()

    def close(self) -> None:
        self._wrapper.stop()

    def reset(self) -> None:
        """OpenPose detects every frame afresh (no tracking state)."""

    def detect(self, image_bgr: np.ndarray) -> np.ndarray:
        """Hands in one ``(H, W, 3)`` uint8 BGR frame: ``(2, 21, 3)`` (left, right), NaN/0 missing."""
        datum = self._op.Datum()
        datum.cvInputData = image_bgr
        if hasattr(self._op, "VectorDatum"):  # OpenPose >= 1.7
            self._wrapper.emplaceAndPop(self._op.VectorDatum([datum]))
        else:
            self._wrapper.emplaceAndPop([datum])
        hands = datum.handKeypoints if datum.handKeypoints is not None else (None, None)
        left_all, right_all = (hands[0], hands[1]) if len(hands) == 2 else (None, None)
        count = max(np.shape(left_all)[0] if np.ndim(left_all) == 3 else 0,
                    np.shape(right_all)[0] if np.ndim(right_all) == 3 else 0)
        people = [OpenPosePerson(None, _hand(left_all, p), _hand(right_all, p)) for p in range(count)]
        out = np.full((2, NUM_KEYPOINTS, 3), np.nan, dtype=np.float32)
        out[..., 2] = 0.0
        chosen = select_person(people)
        if chosen is not None:
            for h, hand in enumerate((people[chosen].left, people[chosen].right)):
                if hand is not None:
                    out[h] = hand
        return out

    def settings(self) -> dict[str, Any]:
        return {"api": "pyopenpose", **to_mapping(self.config)}
