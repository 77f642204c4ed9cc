"""Processed sessions (OUT folders of ``tensorpipe process``) as export episodes.

One episode per session, one step per trajectory sample (every ``step``-th sample when a lower
export rate is asked for, so every exported number is a sample of the CSV, never an interpolation).
Leading and trailing samples where neither hand is valid are trimmed; a session with no valid
sample is skipped with a reason.

Vectors (hands ordered left, right; :data:`HAND_FIELDS` per hand):

- ``state`` ``(N, 16)``: per hand ``x y z`` metres, ``qw qx qy qz`` unit quaternion (w first),
  ``aperture`` metres (thumb tip to index tip), in the frame ``frame`` names (OUT/metadata.json).
- ``action`` ``(N, 16 [+ 14])``: the state of the *next* step (the target a controller is sent
  next; the last step holds its own state), then, where ``OUT/robot/joints_<hand>.csv`` exists,
  the arm's joint targets ``q1..q7`` per hand in radians at that next step.
- masks of the same shapes: False where the value is missing (invalid sample, no aperture column,
  no joint solution). Missing values are NaN in the arrays; writers keep the NaN and the mask.

The gripper columns ``aperture`` (m) and ``grasp`` (0/1) of the trajectory CSV are optional: a CSV
without them gives NaN with a False mask, and :attr:`Episode.has_aperture` says so.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.tensorpipe.session import Session, SessionError

from ..process.outputs import TOOL_NAME, OutputError, frame_name, read_metadata, read_trajectory_csv, trajectory_path

log = logging.getLogger(__name__)

HAND_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz", "aperture")
HAND_UNITS = ("m", "m", "m", "1", "1", "1", "1", "m")
JOINT_FIELDS = tuple(f"q{i}" for i in range(1, 8))
#: seconds: how close a joint CSV time must be to a trajectory sample to belong to it
JOINT_TIME_TOLERANCE_S = 5e-6


def state_names() -> list[str]:
    return [f"{hand}.{name}" for hand in HAND_NAMES for name in HAND_FIELDS]


def state_units() -> list[str]:
    return [unit for _ in HAND_NAMES for unit in HAND_UNITS]


def joint_names() -> list[str]:
    return [f"{hand}.robot.{name}" for hand in HAND_NAMES for name in JOINT_FIELDS]


class SkippedSession(Exception):
    """A session that cannot become an episode; the message is the reason."""


@dataclass
class Episode:
    """One session ready for a writer (see the module notes for the vectors).

    Attributes:
        name: the session folder's name. out_dir: the OUT folder. session_dir: the recorded session
        (None when unknown). frame: the frame of reference of the poses. fps: export rate, Hz.
        t: ``(N,)`` seconds on the session clock. state/state_mask ``(N, 16)``.
        action/action_mask ``(N, 16)`` or ``(N, 30)`` with joints. rpy ``(N, 2, 3)`` rad.
        grasp ``(N, 2)`` 0/1, NaN missing. image_positions ``(N,)`` int64: the session frame
        nearest in time to each step (-1 when the session is unknown).
        has_aperture / has_joints: the optional inputs were there. notes: what was left out and why.
        first_row / step: step ``k`` is CSV row ``first_row + k * step``.
    """

    name: str
    out_dir: Path
    session_dir: Path | None
    frame: str
    frame_metadata: dict[str, Any]
    fps: int
    t: np.ndarray
    state: np.ndarray
    state_mask: np.ndarray
    action: np.ndarray
    action_mask: np.ndarray
    rpy: np.ndarray
    grasp: np.ndarray
    image_positions: np.ndarray
    has_aperture: bool
    has_joints: bool
    notes: list[str] = field(default_factory=list)
    #: step k is row ``first_row + k * step`` of the trajectory CSVs (0-based, header not counted)
    first_row: int = 0
    step: int = 1

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def pose_valid(self) -> np.ndarray:
        """``(N, 2)`` bool: each hand's pose is defined."""
        return self.state_mask.reshape(-1, 2, len(HAND_FIELDS))[:, :, 0]

    def with_joint_columns(self) -> "Episode":
        """The same episode with NaN joint columns appended to the action (when others have them)."""
        if self.has_joints or self.action.shape[1] > len(state_names()):
            return self
        rows = len(self)
        self.action = np.concatenate([self.action, np.full((rows, 14), np.nan)], axis=1)
        self.action_mask = np.concatenate([self.action_mask, np.zeros((rows, 14), bool)], axis=1)
        return self


def _rate_step(t: np.ndarray, fps: int | None, camera_rate: float | None, where: Path) -> tuple[int, int]:
    """The export rate (integer Hz, as LeRobot requires) and the sample step that gives it.

    Default (``fps`` None): the highest rate that is a whole divisor of the trajectory rate and not
    above the camera's nominal rate: the images carry nothing faster, and every step stays a CSV sample.
    """
    if t.shape[0] < 2:
        return (fps or 1), 1
    rate = 1.0 / float(np.median(np.diff(t)))
    if fps is None:
        if abs(rate - round(rate)) > 1e-3 * rate:
            raise SkippedSession(f"{where}: the trajectory rate {rate:.4f} Hz is not a whole number; pass --fps")
        whole = int(round(rate))
        limit = camera_rate if camera_rate and camera_rate > 0 else whole
        step = next(s for s in range(1, whole + 1) if whole % s == 0 and whole / s <= limit + 1e-9)
        return whole // step, step
    step = rate / fps
    if fps <= 0 or abs(step - round(step)) > 1e-3 or round(step) < 1:
        raise SkippedSession(
            f"{where}: --fps {fps} does not divide the trajectory rate {rate:.4f} Hz; choose a divisor "
            "(every exported value is a CSV sample, never an interpolation)")
    return int(fps), int(round(step))


def _read_joints(out_dir: Path, hand: str, t: np.ndarray, notes: list[str]) -> np.ndarray | None:
    """``(N, 7)`` radians at the trajectory samples (NaN where none), or None without a file."""
    path = out_dir / "robot" / f"joints_{hand}.csv"
    if not path.exists():
        return None
    try:
        table = np.genfromtxt(path, delimiter=",", names=True, dtype=np.float64)
        table = np.atleast_1d(table)
        joint_t = np.asarray(table["t"], dtype=np.float64)
        # the seven joint columns follow `t`, whatever they are named (joint_a1.., iiwa_joint_1..)
        names = table.dtype.names
        joints = names[names.index("t") + 1:names.index("t") + 8]
        if len(joints) != 7:
            raise ValueError(f"expected 7 joint columns after t, got {list(joints)}")
        q = np.stack([np.asarray(table[n], dtype=np.float64) for n in joints], 1)
    except (ValueError, KeyError, OSError) as exc:
        notes.append(f"{path}: unreadable, joint targets left out ({exc})")
        return None
    result = np.full((t.shape[0], 7), np.nan)
    nearest = np.clip(np.searchsorted(t, joint_t), 1, max(t.shape[0] - 1, 1))
    nearest = np.where(np.abs(t[nearest - 1] - joint_t) <= np.abs(t[nearest] - joint_t), nearest - 1, nearest)
    match = np.abs(t[nearest] - joint_t) <= JOINT_TIME_TOLERANCE_S
    if not match.any():
        # `robot` time-scaled the trajectory: its joint times are another clock than the poses'.
        notes.append(f"{path}: no joint time matches a trajectory sample (time-scaled?); joint targets left out")
        return None
    result[nearest[match]] = q[match]
    return result


def _session_positions(session_dir: Path | None, t: np.ndarray, notes: list[str]) -> np.ndarray:
    if session_dir is None:
        return np.full(t.shape, -1, dtype=np.int64)

    try:
        stamps = Session.open(session_dir).timestamps
    except SessionError as exc:
        notes.append(f"session {session_dir} unreadable, no images: {exc}")
        return np.full(t.shape, -1, dtype=np.int64)
    right = np.clip(np.searchsorted(stamps, t), 1, max(len(stamps) - 1, 1))
    left = right - 1
    return np.where(np.abs(stamps[left] - t) <= np.abs(stamps[right] - t), left, right).astype(np.int64)


def _session_dir(metadata: dict, out_dir: Path) -> Path | None:
    path = (metadata.get("session") or {}).get("path")
    if not path:
        return None
    path = Path(path)
    return path if path.is_absolute() else (out_dir / path)


def load_episode(out_dir: str | Path, fps: int | None = None, session_dir: str | Path | None = None) -> Episode:
    """Read one OUT folder as an episode.

    Args:
        out_dir: a ``tensorpipe process`` output. fps: export rate (a divisor of the trajectory
            rate); None = the trajectory's own rate. session_dir: the recorded session for images
            (default: the one metadata.json names).

    Raises:
        SkippedSession: with the reason (not a process output, damaged file, no valid sample, rate).
    """
    out_dir = Path(out_dir)
    try:
        metadata = read_metadata(out_dir)
        if metadata.get("tool") != TOOL_NAME:
            raise SkippedSession(f"{out_dir}: not a `{TOOL_NAME}` output (metadata.json)")
        hands = [read_trajectory_csv(trajectory_path(out_dir, hand)) for hand in HAND_NAMES]
        frame = frame_name(metadata, out_dir / "metadata.json")
    except OutputError as exc:
        raise SkippedSession(str(exc)) from None
    if hands[0].t.shape != hands[1].t.shape or not np.array_equal(hands[0].t, hands[1].t):
        raise SkippedSession(f"{out_dir}: the two trajectory CSVs are not on one clock")
    any_valid = hands[0].valid | hands[1].valid
    if not any_valid.any():
        raise SkippedSession(f"{out_dir}: no valid sample in either hand")
    camera_rate = (metadata.get("session") or {}).get("nominal_rate_hz")
    export_fps, step = _rate_step(hands[0].t, fps, camera_rate, out_dir)
    first, last = np.flatnonzero(any_valid)[[0, -1]]
    rows = np.arange(first, last + 1, step)
    notes: list[str] = []
    if not all(hand.has_gripper for hand in hands):
        notes.append("no aperture/grasp columns in the trajectory CSVs: aperture is NaN with a False mask")

    t = hands[0].t[rows]
    per_hand = []
    for hand in hands:
        values = np.concatenate([hand.position[rows], hand.quaternion[rows], hand.aperture[rows, None]], axis=1)
        mask = np.concatenate([np.repeat(hand.valid[rows, None], 7, axis=1), np.isfinite(hand.aperture[rows, None])], 1)
        per_hand.append((np.where(mask, values, np.nan), mask))
    state = np.concatenate([p[0] for p in per_hand], axis=1)
    state_mask = np.concatenate([p[1] for p in per_hand], axis=1)

    joints = [_read_joints(out_dir, hand, hands[0].t, notes) for hand in HAND_NAMES]
    has_joints = any(j is not None for j in joints)
    if has_joints:
        stacked = np.concatenate([(j if j is not None else np.full((len(hands[0].t), 7), np.nan))[rows] for j in joints], 1)
        action_source = np.concatenate([state, stacked], axis=1)
        action_source_mask = np.concatenate([state_mask, np.isfinite(stacked)], axis=1)
    else:
        action_source, action_source_mask = state, state_mask
    # action[k] = the target of step k + 1; the last step holds.
    following = np.minimum(np.arange(len(rows)) + 1, len(rows) - 1)
    action = action_source[following]
    action_mask = action_source_mask[following]

    session = Path(session_dir) if session_dir is not None else _session_dir(metadata, out_dir)
    name = session.name if session is not None else out_dir.name
    return Episode(
        name=name, out_dir=out_dir, session_dir=session, frame=frame,
        frame_metadata=dict(metadata.get("frame", {})), fps=export_fps, t=t, state=state, state_mask=state_mask,
        action=action, action_mask=action_mask,
        rpy=np.stack([hand.rpy[rows] for hand in hands], axis=1),
        grasp=np.stack([np.where(hand.gripper_valid, hand.grasp, np.nan)[rows] for hand in hands], axis=1),
        image_positions=_session_positions(session, t, notes),
        has_aperture=all(hand.has_gripper for hand in hands), has_joints=has_joints, notes=notes,
        first_row=int(first), step=step,
    )


def load_episodes(out_dirs: Iterable[str | Path], fps: int | None = None) -> tuple[list[Episode], list[str]]:
    """Every OUT folder that can be an episode, and the reasons for those skipped.

    All episodes share one rate (the first episode's unless ``fps`` is given) and one action
    layout (joint columns for all when any session has them).
    """
    episodes, skipped = [], []
    for out_dir in out_dirs:
        try:
            episode = load_episode(out_dir, fps=fps)
        except SkippedSession as exc:
            log.warning("skipped: %s", exc)
            skipped.append(str(exc))
            continue
        if episodes and episode.fps != episodes[0].fps:
            skipped.append(f"{out_dir}: rate {episode.fps} Hz differs from the first episode's {episodes[0].fps} Hz; "
                           "pass --fps with a rate both divide into")
            continue
        if fps is None:
            fps = episode.fps
        episodes.append(episode)
    if any(e.has_joints for e in episodes):
        episodes = [e.with_joint_columns() for e in episodes]
    return episodes, skipped


def nan_statistics(values: np.ndarray, mask: np.ndarray) -> dict[str, list]:
    """Per-column min, max, mean, std, count over the masked-in entries of ``(N, D)`` values.

    Columns with no entry get NaN statistics (written as null in JSON) and count 0.
    """
    values = np.where(mask, values, np.nan).astype(np.float64)
    count = mask.sum(axis=0)
    with warnings.catch_warnings():  # all-NaN columns: NaN statistics are the answer
        warnings.simplefilter("ignore", RuntimeWarning)
        stats = {
            "min": np.nanmin(values, axis=0), "max": np.nanmax(values, axis=0),
            "mean": np.nanmean(values, axis=0), "std": np.nanstd(values, axis=0),
        }
    return {**{k: v.tolist() for k, v in stats.items()}, "count": count.tolist()}


def with_readable_session(episodes: list, skipped: list[str], advice: str) -> list:
    """The episodes whose session folder (their images) can be read; each other one is added to
    ``skipped`` with ``advice`` (what to pass to export it without images)."""
    kept = []
    for episode in episodes:
        if episode.session_dir is None or (episode.image_positions < 0).all():
            skipped.append(f"{episode.out_dir}: {advice}")
        else:
            kept.append(episode)
    return kept
