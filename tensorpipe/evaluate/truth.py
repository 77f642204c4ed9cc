"""Ground truth as the evaluation uses it: one track per hand, from a Nexus CSV or a TUM file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from handtraj.kernels.orientation import frames_from_keypoints, quaternion_to_rotation
from handtraj.tensorpipe.session import read_regular_file

from .config import EvaluateConfig
from .tum import read_tum
from .vicon import ViconCapture, read_nexus_csv

#: First cells that start a Nexus export block.
NEXUS_TITLES = ("Trajectories", "Model Outputs", "Segments", "Devices", "Joints", "Events")


@dataclass
class TruthTrack:
    """One hand's ground truth.

    Attributes:
        times: ``(N,)`` seconds on the ground-truth clock.
        positions: ``(N, 3)`` metres in the ground-truth frame, NaN where missing.
        rotations: ``(N, 3, 3)`` hand-to-world rotations (NaN where missing), or None.
        source: what the numbers came from (``"marker RFIN"``, ``"segment Subject:RHand"``...).
        orientation_source: likewise for the rotations, or None.
    """

    times: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray | None
    source: str
    orientation_source: str | None


def _first_line(path: Path) -> str | None:
    """The first non-blank line (None for an empty file); a named pipe is refused, not read."""
    text = read_regular_file(path)[:65536].decode("utf-8-sig", errors="replace")
    return next((line for line in text.splitlines() if line.strip()), None)


def is_nexus_csv(path: Path) -> bool:
    line = _first_line(path)
    return line is not None and line.replace(";", ",").split(",")[0].strip() in NEXUS_TITLES


def load_truth(path: str | Path, config: EvaluateConfig, hands: list[str], marker: str | None = None,
               strict: bool = True) -> tuple[dict[str, TruthTrack], ViconCapture | None]:
    """Ground-truth tracks for ``hands``.

    Args:
        path: Nexus CSV export or ``t x y z [qx qy qz qw]`` file.
        hands: hands we have trajectories for (``left``/``right``); a TUM file holds one track and
            needs exactly one hand.
        marker: position marker overriding ``config.markers`` (with exactly one hand).

    Returns:
        hand -> :class:`TruthTrack` for the hands the file has, and the Vicon capture (or None).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ground truth {path} does not exist")
    if _first_line(path) is None:
        raise ValueError(f"{path}: the ground-truth file is empty; expected a Vicon Nexus CSV export or a "
                         "'t x y z [qx qy qz qw]' file")
    if not is_nexus_csv(path):
        if len(hands) != 1:
            raise ValueError(f"{path} holds one trajectory; choose the hand it belongs to (--hand left/right)")
        track = read_tum(path)
        rotations = None
        if track.has_orientation:
            rotations = quaternion_to_rotation(torch.from_numpy(track.quaternions_wxyz)).numpy()
        return {hands[0]: TruthTrack(track.times, track.positions, rotations, f"{path.name} positions",
                                     f"{path.name} quaternions" if rotations is not None else None)}, None
    capture = read_nexus_csv(path, strict=strict)
    tracks: dict[str, TruthTrack] = {}
    for hand in hands:
        name = marker if marker is not None else config.markers.get(hand)
        if name is None or not capture.has_marker(name):
            continue
        rotations, orientation_source = None, None
        for segment in config.segments.get(hand, []):
            try:
                track = capture.segment(segment)
            except KeyError:
                continue
            rotations, orientation_source = track.matrices(), f"segment {segment}"
            break
        triple = config.hand_frame_markers.get(hand)
        if rotations is None and triple and all(capture.has_marker(m) for m in triple):
            points = torch.from_numpy(np.stack([capture.marker_m(m) for m in triple], axis=1))
            R, _ = frames_from_keypoints(points, (0, 1, 2))
            rotations, orientation_source = R.numpy(), f"markers {'/'.join(triple)}"
        tracks[hand] = TruthTrack(capture.times, capture.marker_m(name), rotations, f"marker {name}", orientation_source)
    if not tracks:
        wanted = [marker] if marker else [config.markers.get(h) for h in hands]
        raise ValueError(f"{path}: none of the markers {wanted} is in the export (markers: "
                         f"{sorted(m.split(':')[-1] for m in capture.markers)}); pass --marker")
    return tracks, capture
