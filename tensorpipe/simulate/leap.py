"""Real hand motion from Leap Motion recordings as simulator scenes.

A recording of the ``leapjs-playback`` recorder (``*.json.lz``: LZString-compressed JSON in
base64, or the plain ``*.json``) holds about 110 frames per second of a real hand: per finger the
MCP, PIP, DIP and tip joint positions, per hand the palm centre, normal and direction
(millimetres, the device's frame: x right, y up, z towards the user). :func:`load_leap` turns it
into 21 OpenPose keypoints per hand; :class:`LeapPerformance` places the hand in front of a
simulated Kinect so that :func:`simulate_session` renders it like any other scene.

Keypoints (OpenPose order):

- fingers: ``mcpPosition``, ``pipPosition``, ``dipPosition``, ``tipPosition`` are keypoints
  MCP, PIP, DIP, tip of the index..little chains (5-8, 9-12, 13-16, 17-20);
- thumb: the Leap models the thumb with a zero-length metacarpal, so its ``mcpPosition`` is the
  base of the thumb's metacarpal (the CMC joint, 1), ``pipPosition`` the thumb's MCP (2),
  ``dipPosition`` its IP (3) and ``tipPosition`` the tip (4);
- wrist (0): the Leap tracks none. It is placed in the palm plane (orthogonal to ``palmNormal``),
  behind the middle finger's MCP along the palm ``direction`` (projected into that plane) by one
  middle metacarpal. That length is this hand's own: the table's middle metacarpal
  (``configs/default.yaml hand.bone_lengths_m``) times the median ratio of the recording's four
  proximal phalanges (MCP->PIP) to the table's, i.e. the person's size read off the fingers; it is
  one number per recording, so the wrist moves rigidly with the palm.

The palm orientation the sensor reports (``direction``, ``palmNormal``) is kept as an orientation
truth independent of the keypoints: the palm frame with columns x = ``direction`` (made
orthogonal to the normal), z = ``palmNormal`` (out of the palm), y = z x x.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from handtraj.kernels.hand_model import FINGER_CHAINS, FINGER_NAMES, LEFT, NUM_KEYPOINTS, PARENT, RIGHT
from handtraj.tensorpipe.config import HandConfig

from .config import LeapConfig, SimulationConfig
from .kinematics import thesis_frame
from .motions import SceneState

log = logging.getLogger(__name__)

#: pointable fields in chain order (base .. tip)
JOINT_FIELDS = ("mcpPosition", "pipPosition", "dipPosition", "tipPosition")
#: upper arm length from the elbow to the shoulder, metres
UPPER_ARM_M = 0.29


class LeapError(ValueError):
    """A recording that cannot be read; the message names the file and, where known, the frame."""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass
class LeapHand:
    """One hand of a recording, at the frames it was tracked (``N``), in the Leap frame.

    Attributes:
        times: ``(N,)`` seconds from the recording's first frame.
        keypoints: ``(N, 21, 3)`` metres, OpenPose order (module docstring).
        palm_rotation: ``(N, 3, 3)`` the sensor's palm frame (columns x distal, y, z palmar).
        palm_position: ``(N, 3)`` metres, the sensor's palm centre.
        metacarpal_m: the middle metacarpal length used to place the wrist, metres.
    """

    times: np.ndarray
    keypoints: np.ndarray
    palm_rotation: np.ndarray
    palm_position: np.ndarray
    metacarpal_m: float


@dataclass
class LeapRecording:
    """``hands``: {LEFT/RIGHT: LeapHand} for each hand type the recording holds; ``duration_s``."""

    path: Path
    hands: dict[int, LeapHand]
    duration_s: float
    frame_rate_hz: float


def read_leap_json(path: str | Path) -> dict:
    """The recording's JSON (``.lz``: LZString base64, as the leapjs-playback recorder saves it)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise LeapError(f"{path}: cannot read ({exc})") from None
    if not text.startswith("{"):
        try:
            import lzstring
        except ImportError:  # pragma: no cover - an extra
            raise LeapError(f"{path}: compressed recordings need the 'lzstring' package (pip install 'handtraj[sim]')") from None
        decoded = _decompress_base64(lzstring, text)
        if not decoded:
            raise LeapError(f"{path}: not LZString base64 data")
        text = decoded
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LeapError(f"{path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise LeapError(f"{path}: no 'frames' list (not a leapjs-playback recording)")
    return data


def _decompress_base64(lzstring, text: str) -> str | None:
    """``LZString.decompressFromBase64``, None for text outside the base64 alphabet.

    lzstring 1.0.4's public call rebuilds its 65-entry reverse alphabet for every character
    (4x the time of the decoding itself), so the characters are looked up here and handed to its
    decoder; the public call is the fallback should that internal function move.
    """
    table = {c: i for i, c in enumerate(lzstring.keyStrBase64)} if hasattr(lzstring, "keyStrBase64") else None
    try:
        if table is None or not hasattr(lzstring, "_decompress"):
            return lzstring.LZString().decompressFromBase64(text)
        values = [table[c] for c in text]
        return lzstring._decompress(len(values), 32, values.__getitem__)
    except (KeyError, ValueError, TypeError, IndexError):
        return None


def _frame_dicts(path: Path, frames: list) -> list[tuple[int, dict]]:
    """Frames as dicts with their index. Format 2 packs frames as lists after a key list."""
    out = []
    keys = frames[0] if frames and isinstance(frames[0], list) and all(isinstance(k, str) for k in frames[0]) else None
    for i, frame in enumerate(frames):
        if keys is not None and i == 0:
            continue
        if isinstance(frame, list) and keys is not None:
            if len(frame) != len(keys):
                raise LeapError(f"{path}: frame {i}: {len(frame)} values for {len(keys)} keys")
            frame = dict(zip(keys, frame))
        if not isinstance(frame, dict):
            raise LeapError(f"{path}: frame {i}: not an object")
        out.append((i, frame))
    return out


def load_leap(path: str | Path, hand_model: HandConfig) -> LeapRecording:
    """Read a recording into 21-keypoint hands (module docstring), skipping broken frames.

    A frame without a usable hand (missing fields, non-finite values) is left out for that hand
    and logged as a warning naming the file and frames; no usable frame at all is an error.

    Args:
        hand_model: the bone table the wrist placement scales (``hand.bone_lengths_m``).
    """
    path = Path(path)
    data = read_leap_json(path)
    frames = _frame_dicts(path, data["frames"])
    rows: dict[int, list] = {LEFT: [], RIGHT: []}
    problems = []
    t0 = None
    for index, frame in frames:
        try:
            stamp = float(frame["timestamp"]) * 1e-6
        except (KeyError, TypeError, ValueError):
            problems.append(f"frame {index}: no timestamp")
            continue
        t0 = stamp if t0 is None else t0
        fingers_by_hand: dict = {}
        for p in frame.get("pointables") or []:
            if isinstance(p, dict) and not p.get("tool", False):
                fingers_by_hand.setdefault(p.get("handId"), {})[p.get("type")] = p
        for hand in frame.get("hands") or []:
            side = {"left": LEFT, "right": RIGHT}.get(hand.get("type"))
            fingers = fingers_by_hand.get(hand.get("id"), {})
            try:
                joints = np.array([[fingers[f][k] for k in JOINT_FIELDS] for f in range(5)], dtype=np.float64)
                palm = np.array([hand["palmPosition"], hand["palmNormal"], hand["direction"]], dtype=np.float64)
            except (KeyError, TypeError, ValueError):
                problems.append(f"frame {index}: hand {hand.get('id')} lacks joints")
                continue
            if side is None or joints.shape != (5, 4, 3) or not (np.isfinite(joints).all() and np.isfinite(palm).all()):
                problems.append(f"frame {index}: hand {hand.get('id')} unusable")
                continue
            rows[side].append((stamp - t0, joints * 1e-3, palm))
    hands = {}
    generic = np.array([hand_model.bone_lengths_m[f] for f in FINGER_NAMES])
    for side, entries in rows.items():
        if not entries:
            continue
        entries.sort(key=lambda e: e[0])
        times = np.array([e[0] for e in entries])
        keep = np.concatenate(([True], np.diff(times) > 0))  # repeated timestamps: the first one
        times = times[keep]
        if len(times) < 2:
            problems.append(f"the {('left', 'right')[side]} hand is tracked in only one frame")
            continue
        joints = np.stack([e[1] for e in entries])[keep]  # (N, 5, 4, 3)
        palm = np.stack([e[2] for e in entries])[keep]
        keypoints = np.zeros((len(times), NUM_KEYPOINTS, 3))
        for finger, chain in enumerate(FINGER_CHAINS):
            keypoints[:, list(chain)] = joints[:, finger]
        normal = _unit(palm[:, 1])
        direction = palm[:, 2] - (palm[:, 2] * normal).sum(-1, keepdims=True) * normal
        direction = _unit(direction)
        proximal = np.linalg.norm(joints[:, 1:, 1] - joints[:, 1:, 0], axis=-1)  # (N, 4) MCP->PIP
        scale = float(np.median(np.median(proximal, axis=0) / generic[1:, 1]))
        metacarpal = scale * generic[2, 0]
        keypoints[:, 0] = keypoints[:, 9] - metacarpal * direction
        rotation = np.stack((direction, np.cross(normal, direction), normal), axis=-1)
        hands[side] = LeapHand(times=times, keypoints=keypoints, palm_rotation=rotation,
                               palm_position=palm[:, 0] * 1e-3, metacarpal_m=metacarpal)
    if not hands:
        detail = "; ".join(problems[:3]) or "no frames"
        raise LeapError(f"{path}: no usable hand in any frame ({detail})")
    if problems:
        log.warning("%s: %d hand-frames left out (%s%s)", path, len(problems), "; ".join(problems[:3]),
                    ", ..." if len(problems) > 3 else "")
    duration = max(h.times[-1] for h in hands.values())
    if duration <= 0.2:
        raise LeapError(f"{path}: only {duration:.2f} s of hand motion (needs > 0.2 s)")
    n = max(len(h.times) for h in hands.values())
    return LeapRecording(path=path, hands=hands, duration_s=float(duration), frame_rate_hz=float((n - 1) / duration))


def bone_lengths(keypoints: np.ndarray) -> np.ndarray:
    """``(..., 21)`` length of bone ``PARENT[j] -> j`` (entry 0 = 0), metres."""
    parents = np.array([max(p, 0) for p in PARENT])
    out = np.linalg.norm(keypoints - keypoints[..., parents, :], axis=-1)
    out[..., 0] = 0.0
    return out


def camera_from_leap(leap: LeapConfig, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation ``(3, 3)`` and translation ``(3,)`` taking Leap-frame metres into the Kinect's frame.

    The Kinect stands across the desk from the person, ``leap.distance_m`` from ``centre`` (the
    hand's mean palm position), raised by ``elevation_deg`` and turned by ``azimuth_deg`` (about
    the vertical, positive towards the person's right), looking at ``centre`` with the image's
    up along the world's up. OpenCV camera frame: x right, y down, z forward.
    """
    e, a = np.radians(leap.elevation_deg), np.radians(leap.azimuth_deg)
    towards_camera = np.array([np.sin(a) * np.cos(e), np.sin(e), -np.cos(a) * np.cos(e)])  # Leap frame
    z = -towards_camera
    x = _unit(np.cross(z, [0.0, 1.0, 0.0]))
    y = np.cross(z, x)
    rotation = np.stack((x, y, z))  # rows: camera axes in Leap coordinates
    position = centre + leap.distance_m * towards_camera
    return rotation, -rotation @ position


class LeapPerformance:
    """A recorded hand as a :class:`~.motions.Performance`: the scene at any times.

    Joints are interpolated linearly between the recording's samples (about 9 ms apart) and the
    palm frame by slerp; scene time 0 is ``config.leap.start_s`` into the recording; before the
    first and after the last sample the hand holds its pose. The
    forearm leaves the wrist backwards along the palm direction, the upper arm rises from the
    elbow towards the person's shoulder. Hands the recording does not hold are absent (NaN).
    """

    def __init__(self, recording: LeapRecording, config: SimulationConfig):
        self.recording = recording
        self.config = config
        centre = np.concatenate([h.palm_position for h in recording.hands.values()]).mean(0)
        self.rotation, self.translation = camera_from_leap(config.leap, centre)
        self.present = np.array([LEFT in recording.hands, RIGHT in recording.hands])
        self.moving = self.present.copy()
        #: true bones per hand ``(5, 4)`` metres: the median over the recording (NaN when absent)
        self.bones = {}
        for side in (LEFT, RIGHT):
            hand = recording.hands.get(side)
            if hand is None:
                self.bones[side] = np.full((5, 4), np.nan)
            else:
                self.bones[side] = np.median(bone_lengths(hand.keypoints), axis=0)[1:].reshape(5, 4)
        self._slerp = {side: Slerp(h.times, Rotation.from_matrix(h.palm_rotation)) for side, h in recording.hands.items()}

    def _recording_times(self, times: np.ndarray, recorded: np.ndarray) -> np.ndarray:
        """The recording's times the scene ``times`` show: ``leap.start_s`` on, or with ``leap.shuffle``
        a pseudo-random time of the used stretch per scene time (a golden-ratio sequence over the
        time in microseconds: the same scene time always shows the same pose, the depth, colour
        and truth of one frame agree, and neighbouring frames are unrelated poses)."""
        leap = self.config.leap
        if not leap.shuffle:
            return times + leap.start_s
        first = recorded[0] + leap.start_s
        last = recorded[-1] if leap.duration_s is None else min(recorded[-1], first + leap.duration_s)
        key = np.round(times * 1e6).astype(np.int64)
        fraction = np.mod(key * 0.6180339887498949, 1.0)
        return first + fraction * max(last - first, 0.0)

    def _to_camera(self, points: np.ndarray) -> np.ndarray:
        return points @ self.rotation.T + self.translation

    def state(self, times: np.ndarray, drape_sheet: bool = True):
        times = np.asarray(times, dtype=np.float64)
        T = len(times)
        keypoints = np.full((T, 2, NUM_KEYPOINTS, 3), np.nan)
        palm = np.full((T, 2, 3, 3), np.nan)
        elbow = np.full((T, 2, 3), np.nan)
        shoulder = np.full((T, 2, 3), np.nan)
        for side, hand in self.recording.hands.items():
            t = np.clip(self._recording_times(times, hand.times), hand.times[0], hand.times[-1])
            index = np.clip(np.searchsorted(hand.times, t, side="right") - 1, 0, len(hand.times) - 2)
            w = ((t - hand.times[index]) / (hand.times[index + 1] - hand.times[index]))[:, None, None]
            leap_points = (1 - w) * hand.keypoints[index] + w * hand.keypoints[index + 1]
            rotation = self._slerp[side](t).as_matrix()
            forearm = rotation[:, :, 0]
            leap_elbow = leap_points[:, 0] - self.config.hand.forearm_length_m * forearm
            towards_body = _unit(np.array([0.0, 0.45, 0.9]))  # up and back towards the person (+z)
            leap_shoulder = leap_elbow + UPPER_ARM_M * towards_body
            keypoints[:, side] = self._to_camera(leap_points)
            palm[:, side] = np.einsum("ij,tjk->tik", self.rotation, rotation)
            elbow[:, side] = self._to_camera(leap_elbow)
            shoulder[:, side] = self._to_camera(leap_shoulder)
        with np.errstate(invalid="ignore"):
            hand_rotation = thesis_frame(keypoints)
        radial = palm[..., 1] * np.array([1.0, -1.0])[None, :, None]
        return SceneState(keypoints=keypoints, hand_rotation=hand_rotation, palmar=palm[..., 2], radial=radial,
                          elbow=elbow, shoulder=shoulder, sheet=None, sheet_normal=None, moving=self.moving.copy(),
                          palm_rotation=palm, present=self.present.copy())
