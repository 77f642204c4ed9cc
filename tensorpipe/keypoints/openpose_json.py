"""OpenPose ``--write_json`` files: reader (folder -> keypoint store rows) and writer.

The format, as OpenPose's ``PeopleJsonSaver`` writes it (one file per frame, one line, no spaces)::

    {"version":1.3,"people":[{"person_id":[-1],"pose_keypoints_2d":[x,y,c,...],
     "face_keypoints_2d":[],"hand_left_keypoints_2d":[x,y,c,...x21],"hand_right_keypoints_2d":[...],
     "pose_keypoints_3d":[],"face_keypoints_3d":[],"hand_left_keypoints_3d":[],"hand_right_keypoints_3d":[]}]}

- ``version`` 1.2 has no ``person_id``; 1.0/1.1 name the arrays without ``_2d`` (accepted too).
- ``"people": []`` when nobody is detected.
- A hand array is empty when the hand model did not run, 63 numbers otherwise; a keypoint the
  network did not find is ``0,0,0``. Numbers are C++ ``ostream`` floats (6 significant digits).
- File names: ``<image or video name>_keypoints.json``; for video input the name is
  ``<video>_<12-digit frame number>``, for an image folder the image's stem (``000123``). The
  reader takes the last run of digits before ``_keypoints.json`` as the frame number.

Several people in one file (``number_people_max 1`` limits the body detector, but other versions or
settings write more): the person whose two hands have the highest summed confidence is used
(``person_rule: max_hand_confidence``, ties to the first listed), or the first (``first``).

Bad input never stops a folder: an unreadable or truncated file, a hand array that is not 63
numbers, non-finite values or keypoints outside the image mark that frame's hand missing with a
reason; the reasons and their counts go into the store.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from handtraj.kernels.hand_model import HAND_NAMES, NUM_KEYPOINTS
from handtraj.tensorpipe.config import require
from handtraj.tensorpipe.keypoints.color_mapping import ColorCalibration, map_color_keypoints
from handtraj.tensorpipe.keypoints.keypoint_set import KeypointSet, KeypointStoreError, check_hands, empty_keypoints
from handtraj.tensorpipe.session import Session, read_regular_file

log = logging.getLogger(__name__)

FILE_SUFFIX = "_keypoints.json"
_FRAME_NUMBER = re.compile(r"(\d+)_keypoints\.json$")
#: array names per hand, newest format first (1.2+ ``*_2d``, 1.0/1.1 without)
HAND_KEYS = {
    "left": ("hand_left_keypoints_2d", "hand_left_keypoints"),
    "right": ("hand_right_keypoints_2d", "hand_right_keypoints"),
}
_ARRAY_NAMES = (
    "pose_keypoints_2d", "face_keypoints_2d", "hand_left_keypoints_2d", "hand_right_keypoints_2d",
    "pose_keypoints_3d", "face_keypoints_3d", "hand_left_keypoints_3d", "hand_right_keypoints_3d",
)


@dataclass(frozen=True)
class OpenPoseJsonConfig:
    """How to read a folder of OpenPose JSON files (``detect --backend openpose-json``).

    Attributes:
        coordinates: ``registered`` (x, y are 512x424 registered-frame pixels: OpenPose ran on the
            session's JPGs), ``color`` (1920x1080 colour pixels, mapped with the calibration), or
            ``auto`` (the manifest's ``extra.openpose_coordinates``, else ``registered``).
        match_by: the number in the file name is the session's frame ``index`` (frames.csv
            ``index``; OpenPose run on the session's image folders) or its ``position`` (0-based
            row; OpenPose run on a video of the session).
        person_rule: ``max_hand_confidence`` or ``first`` (see the module docstring).
        outside_margin_px: a keypoint may lie this far outside the image before the hand is refused.
        recursive: also read ``*_keypoints.json`` in sub-folders.
    """

    coordinates: str = "auto"
    match_by: str = "index"
    person_rule: str = "max_hand_confidence"
    outside_margin_px: float = 2.0
    recursive: bool = True

    def __post_init__(self) -> None:
        require(self.coordinates in ("auto", "registered", "color"),
                 f"coordinates must be auto, registered or color, got {self.coordinates!r}")
        require(self.match_by in ("index", "position"), f"match_by must be index or position, got {self.match_by!r}")
        require(self.person_rule in ("max_hand_confidence", "first"),
                 f"person_rule must be max_hand_confidence or first, got {self.person_rule!r}")
        require(self.outside_margin_px >= 0, "outside_margin_px must be >= 0")


class OpenPoseJsonError(ValueError):
    """One OpenPose file that cannot be used; the message names the file."""


# ---------------------------------------------------------------------------- one file
def frame_number(path: str | Path) -> int | None:
    """The frame number in an OpenPose file name (``clip_000000000042_keypoints.json`` -> 42)."""
    match = _FRAME_NUMBER.search(Path(path).name)
    if not match or len(match.group(1).lstrip("0")) > 18:  # beyond int64: not a frame number
        return None
    return int(match.group(1))


@dataclass
class OpenPosePerson:
    """One entry of ``people``: hands as ``(21, 3)`` float32 (x, y, c; NaN, NaN, 0 where 0,0,0).

    ``left``/``right`` are None when the array is empty (hand model off); ``problems`` holds the
    reason a non-empty array was refused (wrong length, non-numbers).
    """

    person_id: Optional[int]
    left: Optional[np.ndarray]
    right: Optional[np.ndarray]
    problems: dict[str, str] = field(default_factory=dict)

    def hand(self, name: str) -> Optional[np.ndarray]:
        return self.left if name == "left" else self.right

    def hand_confidence(self) -> float:
        return float(sum(np.nansum(h[:, 2]) for h in (self.left, self.right) if h is not None))


@dataclass
class OpenPoseFrame:
    path: Path
    version: Optional[float]
    people: list[OpenPosePerson]


#: the Python types a JSON number decodes to (``bool`` is its own type, so true/false are refused)
_NUMBER_TYPES = frozenset((int, float))


def _parse_hand(values: Any, where: str) -> tuple[Optional[np.ndarray], Optional[str]]:
    if values is None or (isinstance(values, list) and len(values) == 0):
        return None, None
    if not isinstance(values, list):
        return None, f"{where} is not an array"
    if len(values) != NUM_KEYPOINTS * 3:
        return None, f"{where} has {len(values)} numbers, expected {NUM_KEYPOINTS * 3} (21 x [x, y, c])"
    # true/false and "512" are not numbers here (numpy would take True as 1.0 and "512" as 512);
    # one pass over the types in C instead of an isinstance per value
    if not set(map(type, values)) <= _NUMBER_TYPES:
        return None, f"{where} contains values that are not numbers (text, true/false, null or arrays)"
    try:
        array = np.array(values, dtype=np.float64).reshape(NUM_KEYPOINTS, 3)
    except OverflowError:  # a 400-digit integer
        return None, f"{where} contains a number too large for a pixel coordinate"
    hand = array.astype(np.float32)
    hand[~array.any(axis=1)] = (np.nan, np.nan, 0.0)  # OpenPose writes 0,0,0 for a keypoint it did not find
    return hand, None


def read_openpose_json(path: str | Path) -> OpenPoseFrame:
    """Parse one OpenPose ``*_keypoints.json`` file.

    Raises:
        OpenPoseJsonError: unreadable, not JSON (e.g. truncated), or without a ``people`` array.
    """
    path = Path(path)
    try:
        text = read_regular_file(path).decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise OpenPoseJsonError(f"{path}: unreadable ({str(exc)[:200]})") from None
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:
        # ValueError: JSONDecodeError, or an integer beyond Python's 4300-digit limit;
        # RecursionError: arrays nested thousands deep.
        reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)[:200]
        raise OpenPoseJsonError(f"{path}: not valid JSON, truncated or corrupt ({reason})") from None
    if not isinstance(data, dict) or not isinstance(data.get("people"), list):
        raise OpenPoseJsonError(f"{path}: no 'people' array; not an OpenPose --write_json file")
    version = data.get("version")
    people = []
    for number, entry in enumerate(data["people"]):
        if not isinstance(entry, dict):
            raise OpenPoseJsonError(f"{path}: people[{number}] is not an object")
        person_id = _person_id(entry.get("person_id"))
        hands, problems = {}, {}
        for name, keys in HAND_KEYS.items():
            key = next((k for k in keys if k in entry), keys[0])
            hands[name], problem = _parse_hand(entry.get(key), f"people[{number}].{key}")
            if problem:
                problems[name] = problem
        people.append(OpenPosePerson(person_id, hands["left"], hands["right"], problems))
    return OpenPoseFrame(path, _version(version), people)


def _person_id(value: Any) -> Optional[int]:
    """``person_id: [n]`` as an int; None for anything else (NaN, 400 digits, text, true)."""
    if not (isinstance(value, list) and value):
        return None
    first = value[0]
    if isinstance(first, bool) or not isinstance(first, (int, float)):
        return None
    if isinstance(first, float) and not (math.isfinite(first) and first.is_integer()):
        return None
    first = int(first)
    return first if -2**63 <= first < 2**63 else None


def _version(value: Any) -> Optional[float]:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        version = float(value)
    except OverflowError:
        return None
    return version if math.isfinite(version) else None


def select_person(people: Sequence[OpenPosePerson], rule: str = "max_hand_confidence") -> Optional[int]:
    """Index of the person whose hands are used (None when ``people`` is empty)."""
    if not people:
        return None
    if rule == "first" or len(people) == 1:
        return 0
    scores = [p.hand_confidence() for p in people]
    return int(np.argmax(scores))  # argmax: the first of equal scores


# ---------------------------------------------------------------------------- folder
@dataclass
class OpenPoseFolderResult:
    """A folder matched to session frames.

    Attributes:
        keypoints: ``(F, 2, 21, 3)`` float32 registered-frame pixels (after any colour mapping); a
            numpy array, or the ``allocate``'d array (a file) :func:`read_openpose_folder` was given.
        positions: ``(F,)`` session positions (every frame of the session, or the files' numbers
            when read without a session).
        reasons: position -> reasons for missing hands.
        counts: summary numbers (files, matched, frames without a file, reasons by kind, ...).
        frames_without_file: session frame numbers (``match_by`` units) with no JSON file.
        files_without_frame: JSON files whose number is not a session frame.
    """

    keypoints: np.ndarray
    positions: np.ndarray
    reasons: dict[int, list[str]]
    counts: dict[str, Any]
    settings: dict[str, Any]
    frames_without_file: list[int]
    files_without_frame: list[Path]
    source: Path

    def to_keypoint_set(self) -> KeypointSet:
        import torch

        keypoints = self.keypoints if not isinstance(self.keypoints, np.ndarray) else torch.from_numpy(self.keypoints)
        return KeypointSet(self.positions, keypoints, "openpose-json", self.settings,
                           self.reasons, self.counts, self.source)


def list_openpose_files(folder: str | Path, recursive: bool = True) -> dict[int, Path]:
    """Frame number -> file for every ``*_keypoints.json`` in ``folder``.

    Raises:
        KeypointStoreError: the folder is missing, holds no such file, or two files share a number.
    """
    folder = Path(folder)
    numbers, names = _list_files(folder, recursive)
    return {int(n): folder / name for n, name in zip(numbers, names)}


def _matching_names(folder: Path, recursive: bool) -> list[str]:
    """Paths relative to ``folder`` of every entry named ``*_keypoints.json``, as ``folder.glob``
    (``rglob``: also in sub-folders, not through symlinked ones) finds them, in no order; the
    folders are scanned entry by entry (``os.scandir`` / ``os.walk``), keeping the names only."""
    if not recursive:
        with os.scandir(folder) as entries:
            return [entry.name for entry in entries if entry.name.endswith(FILE_SUFFIX)]
    names: list[str] = []
    for root, dirs, files in os.walk(folder):
        prefix = os.path.relpath(root, folder)
        prefix = "" if prefix == os.curdir else prefix + os.sep
        names.extend(prefix + name for name in dirs if name.endswith(FILE_SUFFIX))
        names.extend(prefix + name for name in files if name.endswith(FILE_SUFFIX))
    return names


def _list_files(folder: Path, recursive: bool) -> tuple[np.ndarray, list[str]]:
    """:func:`list_openpose_files` in compact form: the frame numbers ``(N,)`` int64 and each
    file's path relative to ``folder``, in the order of the paths (a long session's 45780 files as
    one array and short strings, not a dict of ``Path`` objects).

    Raises:
        KeypointStoreError: as :func:`list_openpose_files`.
    """
    if not folder.is_dir():
        raise KeypointStoreError(f"OpenPose folder {folder} does not exist")
    names = _matching_names(folder, recursive)
    # the order of sorted Path objects (part by part); within one folder that is the names' order
    if any(os.sep in name for name in names):
        names.sort(key=lambda name: Path(name).parts)
    else:
        names.sort()
    numbers = np.full(len(names), -1, dtype=np.int64)
    for k, name in enumerate(names):
        number = frame_number(name)
        if number is None:
            log.warning("%s: no frame number in the file name; skipped", folder / name)
        else:
            numbers[k] = number
    keep = numbers >= 0
    numbers = numbers[keep]
    names = [name for name, kept in zip(names, keep) if kept]
    if not names:
        raise KeypointStoreError(f"{folder}: no OpenPose *{FILE_SUFFIX} files with a frame number")
    _, first = np.unique(numbers, return_index=True)
    if first.size != numbers.size:  # the first file (in path order) whose number an earlier one has
        repeat = int(np.setdiff1d(np.arange(numbers.size), first)[0])
        earlier = int(np.flatnonzero(numbers == numbers[repeat])[0])
        raise KeypointStoreError(
            f"{folder}: {Path(names[earlier]).name} and {Path(names[repeat]).name} both claim frame "
            f"{int(numbers[repeat])}; keep one OpenPose run per folder"
        )
    return numbers, names


def _coordinates_mode(config: OpenPoseJsonConfig, session: Any) -> str:
    if config.coordinates != "auto":
        return config.coordinates
    if session is not None:
        stated = (session.manifest.get("extra") or {}).get("openpose_coordinates")
        if stated in ("registered", "color"):
            return stated
    return "registered"


#: files parsed and checked at a time by :func:`read_openpose_folder`
_FILE_BLOCK = 4096


def _read_block(items, config, image_w, image_h, keypoints, reasons, kinds, people_counts, refuse) -> None:
    """One block of ``(session position, file)`` of :func:`read_openpose_folder`: its hands into
    ``keypoints`` (one write for the block: an array, or a file's rows), its refusals into
    ``reasons`` / ``kinds`` / ``people_counts``."""
    chosen_hands: list[tuple[int, Path, str, Any]] = []  # (position, path, hand name, array or problem text)
    accepted: list[tuple[int, int, np.ndarray]] = []  # (position, hand, keypoints) to write
    for position, path in items:
        try:
            frame = read_openpose_json(path)
        except OpenPoseJsonError as exc:
            chosen_hands.append((position, path, "", exc))
            continue
        people_counts[str(min(len(frame.people), 2)) if len(frame.people) < 2 else "2+"] += 1
        chosen = select_person(frame.people, config.person_rule)
        if chosen is None:
            continue  # "people": [] is a normal "nobody seen", not an error
        person = frame.people[chosen]
        for name in HAND_NAMES:
            if name in person.problems:
                chosen_hands.append((position, path, name, person.problems[name]))
            elif person.hand(name) is not None:
                chosen_hands.append((position, path, name, person.hand(name)))
    arrays = [entry[3] for entry in chosen_hands if isinstance(entry[3], np.ndarray)]
    checks = iter(check_hands(np.stack(arrays), image_w, image_h, config.outside_margin_px) if arrays else [])
    for position, path, name, item in chosen_hands:
        if isinstance(item, OpenPoseJsonError):
            log.warning("%s", item)
            reasons.setdefault(position, []).append(f"both: {item}")
            kinds["unreadable_file"] += 1
        elif isinstance(item, str):
            log.warning("%s: %s", path, item)
            refuse(position, name, f"{path.name}: {item}", "bad_array")
        else:
            why = next(checks)
            if why == "no keypoint found (all 0,0,0)":
                continue  # OpenPose's plain "hand not found"
            if why is not None:
                log.warning("%s: %s hand: %s", path, name, why)
                refuse(position, name, f"{path.name}: {why}", "non_finite" if "finite" in why else "outside_image")
                continue
            accepted.append((position, HAND_NAMES.index(name), item))
    if accepted:
        keypoints[np.array([a[0] for a in accepted]), np.array([a[1] for a in accepted])] = np.stack(
            [a[2] for a in accepted])


#: a missing keypoint row (x, y, confidence) as the store writes it
_MISSING = np.array([np.nan, np.nan, 0.0], dtype=np.float32)


def read_openpose_folder(
    folder: str | Path,
    session: Any = None,
    config: OpenPoseJsonConfig = OpenPoseJsonConfig(),
    calibration: Any = None,
    allocate: Any = None,
) -> OpenPoseFolderResult:
    """Read a folder of OpenPose files into rows for every frame of ``session``.

    Args:
        folder: the ``--write_json`` output folder.
        session: a ``Session`` or session folder; None reads the files alone (positions = file
            numbers, a 512x424 image assumed for the bounds check, no colour mapping).
        config: see :class:`OpenPoseJsonConfig`.
        calibration: a :class:`~handtraj.tensorpipe.keypoints.color_mapping.ColorCalibration` for
            ``coordinates: color`` (default: the one the session's manifest names).
        allocate: ``(name, shape, dtype, fill) -> array`` for the keypoints (``tensorpipe process``
            passes ``spool.WorkSpool.allocator()``: a file written a block of files at a time, so a
            long session's keypoints are not held in memory); None = a numpy array. Colour
            coordinates are mapped in memory (an array either way).

    Returns:
        An :class:`OpenPoseFolderResult`; frames without a usable hand are missing (NaN, conf 0)
        with their reason.
    """
    folder = Path(folder)
    if session is not None and not hasattr(session, "frame_indices"):
        session = Session.open(session)
    file_numbers, file_names = _list_files(folder, config.recursive)
    mode = _coordinates_mode(config, session)
    if mode == "color" and session is None:
        raise KeypointStoreError(f"{folder}: colour coordinates need the session (depth and calibration) to map them")

    if session is not None:
        positions = np.arange(len(session), dtype=np.int64)
        numbers = session.frame_indices if config.match_by == "index" else positions
        width, height = session.camera.width, session.camera.height
    else:
        numbers = np.sort(file_numbers)
        positions = numbers.copy()
        width, height = 512, 424
    if mode == "color":
        calibration = calibration or ColorCalibration.from_session(session)
        image_w, image_h = calibration.color_camera.width, calibration.color_camera.height
    else:
        image_w, image_h = width, height

    # frame number -> session position by a sorted lookup (frame indices and positions increase)
    numbers = np.asarray(numbers, dtype=np.int64)
    lookup = np.argsort(numbers, kind="stable")
    at = np.searchsorted(numbers[lookup], file_numbers).clip(0, max(numbers.size - 1, 0))
    matched = (numbers[lookup][at] == file_numbers) if numbers.size else np.zeros(file_numbers.size, dtype=bool)
    file_positions = np.where(matched, positions[lookup][at] if numbers.size else -1, -1)
    del lookup, at
    if allocate is None:
        keypoints = empty_keypoints(len(positions))
    else:
        keypoints = allocate("openpose_keypoints", (len(positions), 2, NUM_KEYPOINTS, 3), np.float32, _MISSING)
    reasons: dict[int, list[str]] = {}
    kinds: Counter[str] = Counter()
    people_counts: Counter[str] = Counter()

    def refuse(position: int, hand: str, why: str, kind: str) -> None:
        reasons.setdefault(position, []).append(f"{hand}: {why}")
        kinds[kind] += 1

    # Parse a block of files, then check all its hands in one vectorised pass (check_hands), then go
    # through the block's files again in their order, so reasons and log lines come out as file by
    # file; block by block, the parsed hands in memory are a block's, not the session's
    for start in range(0, len(file_names), _FILE_BLOCK):
        items = [(int(file_positions[k]), folder / file_names[k])
                 for k in range(start, min(start + _FILE_BLOCK, len(file_names))) if file_positions[k] >= 0]
        _read_block(items, config, image_w, image_h, keypoints, reasons, kinds, people_counts, refuse)

    if mode == "color":
        if allocate is not None:
            keypoints = keypoints.numpy()
        keypoints, map_reasons, map_counts = map_color_keypoints(keypoints, session, calibration)
        for position, texts in map_reasons.items():
            reasons.setdefault(position, []).extend(texts)
        kinds.update(map_counts)

    if mode == "registered" and kinds["outside_image"] > 0 and kinds["outside_image"] >= 0.5 * sum(people_counts.values()):
        log.warning("%s: most hands lie outside the %dx%d registered frame; if OpenPose ran on the 1920x1080 "
                    "colour images, use --coordinates color", folder, width, height)
    frames_without_file = np.sort(numbers[~np.isin(numbers, file_numbers)]).tolist()
    unmatched = np.flatnonzero(~matched)
    files_without_frame = [folder / file_names[k] for k in unmatched[np.argsort(file_numbers[unmatched], kind="stable")]]
    total_files = len(file_names)
    del file_names, file_numbers, file_positions, matched, unmatched
    if frames_without_file:
        log.warning("%s: %d session frames have no OpenPose file (first: %s)", folder, len(frames_without_file),
                    frames_without_file[:5])
    if files_without_frame:
        log.warning("%s: %d files match no session frame (first: %s)", folder, len(files_without_frame),
                    [p.name for p in files_without_frame[:5]])
    counts = {
        "files": total_files,
        "files_matched": total_files - len(files_without_frame),
        "frames_without_file": len(frames_without_file),
        "files_without_frame": len(files_without_frame),
        "files_by_people": dict(people_counts),
        "missing_by_reason": dict(kinds),
    }
    settings = {
        "folder": str(folder.resolve()),
        "coordinates": mode,
        "match_by": config.match_by,
        "person_rule": config.person_rule,
        "outside_margin_px": config.outside_margin_px,
        "frames_without_file_first": frames_without_file[:20],
        "files_without_frame_first": [p.name for p in files_without_frame[:20]],
    }
    return OpenPoseFolderResult(keypoints, positions, reasons, counts, settings, frames_without_file,
                                files_without_frame, folder)


# ---------------------------------------------------------------------------- writer
def _format_number(value: float) -> str:
    """A float as C++ ``std::ostream << float`` prints it by default (6 significant digits, %g)."""
    value = float(np.float32(value))
    if value == 0.0 or not math.isfinite(value):
        return "0"
    return format(value, ".6g")


def _flat(points: Optional[np.ndarray], count: int, name: str) -> list[str]:
    if points is None:
        return ["0"] * (count * 3)
    points = np.asarray(points, dtype=np.float64)
    if points.shape != (count, 3):
        raise ValueError(f"{name} must have shape ({count}, 3), got {points.shape}")
    out = []
    for x, y, c in points:
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(c)) or c <= 0:
            out += ["0", "0", "0"]  # OpenPose's "not found"
        else:
            out += [_format_number(x), _format_number(y), _format_number(c)]
    return out


def openpose_file_name(frame_number: int, prefix: str = "", digits: int = 12) -> str:
    """``<prefix>_<frame number, zero-padded>_keypoints.json`` (OpenPose's video naming)."""
    number = f"{int(frame_number):0{digits}d}"
    return f"{prefix}_{number}{FILE_SUFFIX}" if prefix else f"{number}{FILE_SUFFIX}"


def format_openpose_json(
    people: Iterable[dict[str, Optional[np.ndarray]]],
    version: str = "1.3",
    person_id: bool = True,
) -> str:
    """The text of one OpenPose file.

    Args:
        people: one mapping per person with optional ``left``/``right`` ``(21, 3)`` and ``pose``
            ``(25, 3)`` (BODY_25) arrays; a missing mapping entry writes an empty array, a hand given
            as None while the other hand is given writes 63 zeros (the hand model ran, found nothing).
        version: ``"1.3"`` (with ``person_id``, as 1.3-1.7 write) or ``"1.2"`` (without).
    """
    entries = []
    for person in people:
        fields = []
        if person_id and version != "1.2":
            fields.append('"person_id":[-1]')
        hand_model_ran = "left" in person or "right" in person
        arrays = {name: [] for name in _ARRAY_NAMES}
        if person.get("pose") is not None:
            arrays["pose_keypoints_2d"] = _flat(person["pose"], len(np.asarray(person["pose"])), "pose")
        if hand_model_ran:
            arrays["hand_left_keypoints_2d"] = _flat(person.get("left"), NUM_KEYPOINTS, "left")
            arrays["hand_right_keypoints_2d"] = _flat(person.get("right"), NUM_KEYPOINTS, "right")
        for name in _ARRAY_NAMES:
            fields.append(f'"{name}":[' + ",".join(arrays[name]) + "]")
        entries.append("{" + ",".join(fields) + "}")
    return '{"version":' + version + ',"people":[' + ",".join(entries) + "]}"


def write_openpose_json(
    folder: str | Path,
    frame_number: int,
    left: Optional[np.ndarray],
    right: Optional[np.ndarray],
    *,
    prefix: str = "",
    pose: Optional[np.ndarray] = None,
    version: str = "1.3",
    digits: int = 12,
    overwrite: bool = False,
) -> Path:
    """Write one frame the way OpenPose 1.3+ ``--write_json`` does.

    Args:
        folder: output folder (created).
        frame_number: the number in the file name (the session's frame index for ``match_by: index``).
        left, right: ``(21, 3)`` x, y pixels and confidence of the person's left/right hand, or None
            when not found (written as 63 zeros); NaN or confidence <= 0 points are written 0,0,0.
            Both None and no ``pose`` writes ``"people":[]`` (nobody detected).
        prefix: file-name prefix (OpenPose uses the video's name); ``""`` gives ``000000000042_keypoints.json``.
        pose: optional ``(25, 3)`` BODY_25 keypoints; empty array when None (``--body 0`` runs).
        version: ``"1.3"`` (``person_id`` present) or ``"1.2"``.
        overwrite: refuse to replace an existing file unless True.

    Returns:
        The written file's path.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / openpose_file_name(frame_number, prefix, digits)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    if left is None and right is None and pose is None:
        people: list[dict] = []
    else:
        people = [{"left": left, "right": right, "pose": pose}]
    path.write_text(format_openpose_json(people, version=version), encoding="utf-8")
    return path
