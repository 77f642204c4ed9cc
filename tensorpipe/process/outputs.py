"""The files ``tensorpipe process`` writes into OUT/, and the readers every later stage uses.

Layout (docs/architecture.md, "Processing outputs")::

    OUT/trajectory_left.csv    one row per sample of the output clock (default 100 Hz)
    OUT/trajectory_right.csv
    OUT/keypoints3d.npz        per session frame: 3D keypoints, masks, raw position / rotation
    OUT/metadata.json          what was run on what, with which settings; counts; frame of reference

Trajectory CSV. Header ``t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid,aperture,grasp``: ``t`` seconds on
the session's clock (the ``timestamp_s`` of frames.csv), ``x y z`` metres, ``qw qx qy qz`` a unit
quaternion w first, ``roll pitch yaw`` radians by thesis eq. 3.6 (``R = Rz(yaw) Ry(pitch)
Rx(roll)``), ``valid`` 0/1, ``aperture`` the thumb-tip to index-tip distance in metres (the
gripper opening), ``grasp`` 0/1 the grasp state with hysteresis (``gripper`` settings); the two
gripper cells are empty where the aperture is unknown (a tip not seen) even on a valid row. Files
with the first twelve columns only (earlier versions) are still read, with no aperture. The numbers are in the frame that ``metadata.json["frame"]`` names (``camera``: OpenCV camera
frame, x right, y down, z forward; otherwise the target of ``output.camera_to_target``).

**Invalid rows** keep their ``t`` and ``valid = 0``, and leave every other cell *empty*: no NaN and
no placeholder number is ever written, so a robot controller that ignores the flag fails loudly
instead of driving to ``(0, 0, 0)``. :func:`read_trajectory_csv` (and ``pandas.read_csv``,
``numpy.genfromtxt``) read empty cells as NaN. A row with ``valid = 1`` always has all pose cells.

keypoints3d.npz (``F`` = session frames in time order, hands ``(left, right)``):

==================  ===================  ==================================================
``t``               ``(F,)`` float64     frame timestamps, seconds
``positions``       ``(F,)`` int64       session positions (rows of frames.csv)
``keypoints``       ``(F, 2, 21, 3)``    metres, camera frame, NaN where invalid
``valid``           ``(F, 2, 21)`` bool
``source``          ``(F, 2, 21)`` int8  ``kernels.itp`` SOURCE_* codes (0 missing, 1 measured, ...)
``uv``              ``(F, 2, 21, 3)``    the 2D input: x, y pixels, confidence (NaN, NaN, 0 missing)
``measured_depth``  ``(F, 2, 21)``       joint-centre depth sampled at each keypoint, metres, NaN
``raw_position``    ``(F, 2, 3)``        unfiltered position keypoint, metres, camera frame, NaN
``raw_rotation``    ``(F, 2, 3, 3)``     unfiltered hand frame ``[x y z]``, camera frame, NaN
``raw_valid``       ``(F, 2)`` bool      position and orientation both defined (and the
                                         orientation no outlier)
==================  ===================  ==================================================

Written too, not required by the readers: ``orientation_outlier`` ``(F, 2)`` bool (frames whose
orientation disagreed with their neighbours and were dropped), ``frame_index``, ``gap_filled``,
``raw_aperture`` ``(F, 2)`` metres (thumb-index tip distance per frame), ``raw_position_sigma`` /
``raw_rotation_sigma`` ``(F, 2)`` the measurement sigmas the filter used (metres / radians per
axis), ``palm_template`` ``(2, 6, 3)`` metres (the person's palm, keypoints 0, 1, 5, 9, 13, 17,
centred; NaN where not estimated).
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import shutil
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.kernels.orientation import rotation_to_quaternion, rotation_to_rpy
from handtraj.tensorpipe.output_guard import OutputFolder, OutputGuardError, read_manifest, verify_outputs

#: the pose columns, then the gripper columns appended after ``valid``
POSE_COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "roll", "pitch", "yaw", "valid")
GRIPPER_COLUMNS = ("aperture", "grasp")
TRAJECTORY_COLUMNS = POSE_COLUMNS + GRIPPER_COLUMNS
#: digits after the point: microseconds, micrometres, ~1e-8 rad
_DECIMALS = {"t": 6, "x": 6, "y": 6, "z": 6, "qw": 8, "qx": 8, "qy": 8, "qz": 8, "roll": 8, "pitch": 8, "yaw": 8}
METADATA_NAME = "metadata.json"
KEYPOINTS_NAME = "keypoints3d.npz"
#: ``metadata.json["tool"]``: how an OUT folder is recognised as a previous process output
TOOL_NAME = "tensorpipe process"
OUTPUT_FORMAT_VERSION = 1
#: the files one process run writes (the manifest of output_guard records them)
PROCESS_FILES = ("metadata.json", "trajectory_left.csv", "trajectory_right.csv", "keypoints3d.npz")
KEYPOINTS_KEYS = (
    "t", "positions", "keypoints", "valid", "source", "uv", "measured_depth",
    "raw_position", "raw_rotation", "raw_valid",
)


class OutputError(ValueError):
    """A process output folder or file that cannot be written or read; names the file."""


def trajectory_path(out_dir: str | Path, hand: str) -> Path:
    if hand not in HAND_NAMES:
        raise ValueError(f"hand must be one of {HAND_NAMES}, got {hand!r}")
    return Path(out_dir) / f"trajectory_{hand}.csv"


@dataclass
class Trajectory:
    """One hand's trajectory as the CSV holds it (numpy, NaN where ``valid`` is False); the one type
    every stage reads a process output into.

    Attributes:
        t: ``(N,)`` seconds, strictly increasing. position: ``(N, 3)`` metres in ``frame``.
        quaternion: ``(N, 4)`` unit quaternions ``(w, x, y, z)``, the hand frame in ``frame``.
        rpy: ``(N, 3)`` radians (roll, pitch, yaw, thesis eq. 3.6). valid: ``(N,)`` bool.
        aperture: ``(N,)`` metres, thumb-tip to index-tip, NaN where unknown (or an old file).
        grasp: ``(N,)`` bool grasp state, False where ``aperture`` is NaN (see :attr:`gripper_valid`).
        hand: ``left`` or ``right``. frame: the frame's name (``metadata.json["frame"]["name"]``).
        path: the file read (None when built in memory).
        bad_rows: 1-based line numbers skipped by a lenient read (header = line 1).
        has_gripper: the file has the gripper columns (built in memory: an ``aperture`` was given).
    """

    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    rpy: np.ndarray
    valid: np.ndarray
    path: Path | None = None
    bad_rows: list[int] = field(default_factory=list)
    aperture: np.ndarray | None = None
    grasp: np.ndarray | None = None
    hand: str = "right"
    frame: str = "camera"
    has_gripper: bool | None = None

    def __post_init__(self) -> None:
        if self.has_gripper is None:
            self.has_gripper = self.aperture is not None
        n = len(self.t)
        if self.position.shape != (n, 3) or self.quaternion.shape != (n, 4) or self.valid.shape != (n,):
            raise ValueError(f"trajectory arrays disagree: t {self.t.shape}, position {self.position.shape}, "
                             f"quaternion {self.quaternion.shape}, valid {self.valid.shape}")
        self.valid = self.valid & np.isfinite(self.position).all(axis=1) & np.isfinite(self.quaternion).all(axis=1)
        if self.aperture is None:
            self.aperture = np.full(self.t.shape, np.nan)
        if self.grasp is None:
            self.grasp = np.zeros(self.t.shape, dtype=bool)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def gripper_valid(self) -> np.ndarray:
        """``(N,)`` bool: rows with an aperture and grasp state."""
        return np.isfinite(self.aperture)

    def rotation_matrices(self) -> np.ndarray:
        """``(N, 3, 3)`` hand-to-frame rotations (columns: the hand frame's x, y, z axes); NaN where invalid."""
        out = np.full((len(self), 3, 3), np.nan)
        if self.valid.any():
            wxyz = self.quaternion[self.valid]
            out[self.valid] = Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]).as_matrix()  # scipy: x, y, z, w
        return out

    def matrices(self) -> np.ndarray:
        """``(N, 4, 4)`` hand poses in ``frame``; identity rows where the sample is invalid."""
        out = np.tile(np.eye(4), (len(self), 1, 1))
        out[self.valid, :3, :3] = self.rotation_matrices()[self.valid]
        out[self.valid, :3, 3] = self.position[self.valid]
        return out

    @classmethod
    def from_matrices(cls, t, matrices, valid=None, frame: str = "camera", hand: str = "right") -> "Trajectory":
        """From ``(N,)`` seconds and ``(N, 4, 4)`` poses (synthetic trajectories, tests)."""
        matrices = np.asarray(matrices, dtype=float)
        rotation = Rotation.from_matrix(matrices[:, :3, :3])
        valid = np.ones(len(matrices), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        rpy = rotation.as_euler("ZYX")[:, ::-1].copy()  # thesis eq. 3.6: R = Rz(yaw) Ry(pitch) Rx(roll)
        return cls(np.asarray(t, dtype=float), matrices[:, :3, 3].copy(), rotation.as_quat()[:, [3, 0, 1, 2]], rpy,
                   valid, hand=hand, frame=frame)

    def sample_at(self, times: np.ndarray) -> np.ndarray:
        """Index of the nearest sample for each of ``times`` ``(M,)`` seconds; ``(M,)`` int, -1 when farther
        than one sample spacing from every sample."""
        if len(self.t) == 0:
            return np.full(len(times), -1)
        index = np.clip(np.searchsorted(self.t, times), 1, max(len(self.t) - 1, 1))
        before = np.clip(index - 1, 0, len(self.t) - 1)
        after = np.clip(index, 0, len(self.t) - 1)
        nearest = np.where(np.abs(self.t[before] - times) <= np.abs(self.t[after] - times), before, after)
        spacing = float(np.median(np.diff(self.t))) if len(self.t) > 1 else math.inf
        return np.where(np.abs(self.t[nearest] - times) <= spacing, nearest, -1)


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8", newline="")
        os.replace(tmp, path)
    except OSError:
        _remove_quietly(tmp)  # disk full: leave no half-written temporary file behind
        raise


def _remove_quietly(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


#: rows formatted at a time by the CSV writers (a few MB of text and Python floats per block)
CSV_BLOCK_ROWS = 32768


def _csv_rows(
    t: np.ndarray, position: np.ndarray, quaternion: np.ndarray, rpy: np.ndarray, valid: np.ndarray,
    aperture: np.ndarray | None = None, grasp: np.ndarray | None = None,
) -> str:
    """The data rows of one hand's trajectory CSV (no header), each ending in a newline."""
    t = np.asarray(t, dtype=np.float64)
    columns = np.concatenate(
        [np.asarray(position, np.float64), np.asarray(quaternion, np.float64), np.asarray(rpy, np.float64)], axis=1
    )
    if columns.shape != (t.shape[0], 10):
        raise ValueError(f"trajectory arrays do not line up: t {t.shape}, values {columns.shape}")
    if not np.isfinite(t).all():
        raise ValueError("trajectory times must be finite")
    valid = np.asarray(valid, dtype=bool) & np.isfinite(columns).all(axis=1)
    aperture = np.full(t.shape, np.nan) if aperture is None else np.asarray(aperture, dtype=np.float64).reshape(-1)
    grasp = np.zeros(t.shape, dtype=bool) if grasp is None else np.asarray(grasp, dtype=bool).reshape(-1)
    if aperture.shape != t.shape or grasp.shape != t.shape:
        raise ValueError(f"gripper arrays do not line up: t {t.shape}, aperture {aperture.shape}, grasp {grasp.shape}")
    gripper = valid & np.isfinite(aperture)
    names = POSE_COLUMNS[1:-1]
    pose_row = ",".join(["%.6f"] + [f"%.{_DECIMALS[n]}f" for n in names] + ["1"])
    gripper_row = pose_row + ",%.6f,%d\n"
    pose_only_row = pose_row + ",,\n"
    invalid_row = "%.6f" + "," * len(names) + ",0,,\n"
    # one %-format per row from plain Python floats: the hot loop of an hour-long recording
    times, values, flags = t.tolist(), columns.tolist(), valid.tolist()
    openings, states, known = aperture.tolist(), grasp.astype(int).tolist(), gripper.tolist()
    return "".join(
        (gripper_row % (time, *row, opening, state) if has else pose_only_row % (time, *row)) if ok else invalid_row % time
        for time, row, ok, opening, state, has in zip(times, values, flags, openings, states, known)
    )


def _blocks(t, arrays, rows: int) -> Iterator[tuple]:
    """``(t, *arrays)`` in slices of ``rows`` samples (None stays None)."""
    count = len(t)
    for start in range(0, max(count, 1), rows):
        stop = start + rows
        yield (t[start:stop], *(None if a is None else a[start:stop] for a in arrays))


def format_trajectory_csv(
    t: np.ndarray, position: np.ndarray, quaternion: np.ndarray, rpy: np.ndarray, valid: np.ndarray,
    aperture: np.ndarray | None = None, grasp: np.ndarray | None = None,
) -> str:
    """CSV text of one hand's trajectory; invalid rows get empty cells (see the module notes).

    Args:
        t: ``(N,)`` seconds; position ``(N, 3)`` m; quaternion ``(N, 4)`` w first; rpy ``(N, 3)``
        rad; valid ``(N,)`` bool. A row marked valid with a non-finite value is written invalid.
        aperture: ``(N,)`` metres (NaN = unknown; None = unknown everywhere); grasp: ``(N,)`` bool.
    """
    return CSV_HEADER + _csv_rows(t, position, quaternion, rpy, valid, aperture, grasp)


#: the first line of every trajectory CSV
CSV_HEADER = ",".join(TRAJECTORY_COLUMNS) + "\n"


class TrajectoryCsvWriter:
    """One hand's trajectory CSV written block by block as the samples are produced, atomically.

    The rows go to a temporary file beside ``path``; :meth:`close` renames it into place, so a run
    that fails half-way (disk full) leaves no partial CSV. The bytes equal
    :func:`format_trajectory_csv` of all blocks together. Use as a context manager.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        self._file = open(self._tmp, "w", encoding="utf-8", newline="")
        self.rows = 0
        try:
            self._file.write(CSV_HEADER)
        except OSError:
            self._abandon()
            raise

    def write(self, t, position, quaternion, rpy, valid, aperture=None, grasp=None) -> None:
        """Append rows; arguments as :func:`format_trajectory_csv` (any number of samples)."""
        try:
            for block in _blocks(t, (position, quaternion, rpy, valid, aperture, grasp), CSV_BLOCK_ROWS):
                self._file.write(_csv_rows(*block))
            self.rows += len(t)
        except BaseException:
            self._abandon()
            raise

    def close(self) -> Path:
        """Finish the file and rename it into place."""
        try:
            self._file.close()
            os.replace(self._tmp, self.path)
        except OSError:
            self._abandon()
            raise
        return self.path

    def _abandon(self) -> None:
        with contextlib.suppress(OSError):
            self._file.close()
        _remove_quietly(self._tmp)

    def __enter__(self) -> "TrajectoryCsvWriter":
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self._abandon()


def write_trajectory_csv(path: str | Path, t, position, quaternion, rpy, valid, aperture=None, grasp=None) -> Path:
    """Write one hand's CSV atomically (temporary file + rename), ``CSV_BLOCK_ROWS`` rows formatted
    at a time; arguments as :func:`format_trajectory_csv`."""
    with TrajectoryCsvWriter(path) as writer:
        writer.write(t, position, quaternion, rpy, valid, aperture, grasp)
    return writer.path


def write_rotation_trajectory_csv(path: str | Path, t, position, rotation, valid) -> Path:
    """Write a trajectory CSV from rotation matrices (the evaluation's leather-surface orientation).

    Args:
        t: ``(N,)`` s; position: ``(N, 3)`` m; rotation: ``(N, 3, 3)`` hand-to-frame; valid: ``(N,)`` bool.
        Invalid rows keep their time, empty cells and ``valid=0``.
    """
    ok = np.asarray(valid, bool)[:, None, None]
    rot = torch.from_numpy(np.where(ok, rotation, np.nan).astype(np.float64))
    quaternion, rpy = rotation_to_quaternion(rot).numpy(), rotation_to_rpy(rot).numpy()
    return write_trajectory_csv(path, t, position, quaternion, rpy, valid)


def read_trajectory_csv(path: str | Path, *, lenient: bool = False, hand: str | None = None,
                        frame: str = "camera") -> Trajectory:
    """Read a trajectory CSV written by :func:`write_trajectory_csv` (or by hand with the same header).

    Empty cells become NaN. A row is valid only when ``valid`` is 1 *and* all its cells are numbers.
    Quaternions of valid rows are normalised (they are written to 8 decimals).

    Args:
        lenient: skip malformed rows (listed in ``bad_rows``) instead of raising, so the rest of a
            damaged file is still used; a file with no readable row still raises.
        hand: the hand it holds (default: from the name ``trajectory_<hand>.csv``).
        frame: the name of the frame the numbers are in (:func:`read_trajectories` reads it from
            metadata.json).

    Raises:
        OutputError: missing file, wrong header, a malformed row, times that do not increase or a
            valid row whose quaternion is not unit length (the message names the line).
    """
    path = Path(path)
    try:
        handle = open(path, encoding="utf-8", newline="")
    except FileNotFoundError:
        raise OutputError(f"{path} does not exist") from None
    except OSError as exc:
        raise OutputError(f"cannot read {path}: {exc.strerror or exc}") from None
    with handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        names = None if header is None else tuple(h.strip() for h in header)
        if names not in (TRAJECTORY_COLUMNS, POSE_COLUMNS):
            raise OutputError(f"{path}: header must be {','.join(TRAJECTORY_COLUMNS)}, got {header}")
        rows, row_lines, bad_rows = [], [], []
        for line_number, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                rows.append(_trajectory_row(path, line_number, row, len(names)))
                row_lines.append(line_number)
            except OutputError:
                if not lenient:
                    raise
                bad_rows.append(line_number)
    if lenient and bad_rows and not rows:
        raise OutputError(f"{path}: no readable row (first bad line {bad_rows[0]})")
    data = np.array(rows, dtype=np.float64).reshape(-1, len(names))
    flag = len(POSE_COLUMNS) - 1
    valid = (data[:, flag] == 1.0) & np.isfinite(data[:, 1:flag]).all(axis=1)
    values = np.where(valid[:, None], data[:, 1:flag], np.nan)
    aperture = grasp = None
    if len(names) == len(TRAJECTORY_COLUMNS):
        known = valid & np.isfinite(data[:, flag + 1:]).all(axis=1)
        aperture = np.where(known, data[:, flag + 1], np.nan)
        grasp = known & (data[:, flag + 2] == 1.0)
    t = data[:, 0]
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        line = row_lines[int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1]
        raise OutputError(f"{path}, line {line}: the time does not increase")
    quaternion = values[:, 3:7]
    norm = np.linalg.norm(quaternion, axis=1)
    off_unit = valid & (np.abs(norm - 1.0) >= 1e-3)
    if off_unit.any():
        line = row_lines[int(np.flatnonzero(off_unit)[0])]
        raise OutputError(f"{path}, line {line}: quaternion (qw,qx,qy,qz) is not unit length")
    quaternion = np.where(valid[:, None], quaternion / np.where(norm > 0, norm, 1.0)[:, None], np.nan)
    hand = hand or path.stem.removeprefix("trajectory_")
    return Trajectory(
        t=t, position=values[:, 0:3], quaternion=quaternion, rpy=values[:, 7:10], valid=valid, path=path,
        bad_rows=bad_rows, aperture=aperture, grasp=grasp, hand=hand, frame=frame,
        has_gripper=len(names) == len(TRAJECTORY_COLUMNS),
    )


def _trajectory_row(path: Path, line_number: int, row: list[str], width: int = len(TRAJECTORY_COLUMNS)) -> list[float]:
    """One CSV row as numbers (empty cells NaN); OutputError naming the line when malformed."""
    if len(row) != width:
        raise OutputError(f"{path}, line {line_number}: expected {width} cells, got {len(row)}")
    try:
        values = [float(cell) if cell.strip() else math.nan for cell in row]
    except ValueError:
        raise OutputError(f"{path}, line {line_number}: not a number in {row}") from None
    if math.isnan(values[0]):
        raise OutputError(f"{path}, line {line_number}: empty time")
    flag = len(POSE_COLUMNS) - 1
    if values[flag] not in (0.0, 1.0):
        raise OutputError(f"{path}, line {line_number}: valid must be 0 or 1, got {row[flag]!r}")
    if width > len(POSE_COLUMNS) and not (math.isnan(values[-1]) or values[-1] in (0.0, 1.0)):
        raise OutputError(f"{path}, line {line_number}: grasp must be 0, 1 or empty, got {row[-1]!r}")
    return values


class FrameArrays:
    """The per-frame arrays of one process run, on disk as they are produced (``.npy`` files).

    ``tensorpipe process`` keeps no whole-session copy of what it writes into keypoints3d.npz:
    each stage appends its frames' rows here chunk by chunk (:meth:`append`, time order) and
    forgets them; :func:`write_keypoints3d` then streams the files into the archive. A file's
    bytes are exactly the ``.npy`` member ``numpy.savez`` writes for the same array.

    Args:
        folder: an empty folder for the files (the run's staging folder holds it).
        frames: ``F``, the rows every appended array gets.
    """

    def __init__(self, folder: str | Path, frames: int):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.frames = int(frames)
        self._files: dict[str, Any] = {}
        self._rows: dict[str, int] = {}
        self._layout: dict[str, tuple[np.dtype, tuple[int, ...]]] = {}

    def path(self, name: str) -> Path:
        return self.folder / f"{name}.npy"

    def append(self, name: str, rows: np.ndarray | torch.Tensor, dtype: Any = None) -> None:
        """Append the next rows ``(n, *tail)`` of array ``name`` (converted to ``dtype``; the first
        call fixes dtype and tail, and writes the header of the whole ``(F, *tail)`` array)."""
        if isinstance(rows, torch.Tensor):
            rows = rows.detach().cpu().numpy()
        rows = np.ascontiguousarray(rows, dtype=dtype)
        if name not in self._files:
            self._layout[name] = (rows.dtype, rows.shape[1:])
            handle = open(self.path(name), "wb")
            self._files[name], self._rows[name] = handle, 0
            np.lib.format.write_array_header_1_0(handle, {
                "descr": np.lib.format.dtype_to_descr(rows.dtype), "fortran_order": False,
                "shape": (self.frames, *rows.shape[1:])})
        kind, tail = self._layout[name]
        if rows.dtype != kind or rows.shape[1:] != tail:
            raise ValueError(f"{name}: rows {rows.dtype} {rows.shape[1:]} after {kind} {tail}")
        if self._rows[name] + rows.shape[0] > self.frames:
            raise ValueError(f"{name}: more than {self.frames} rows")
        self._files[name].write(rows.tobytes())
        self._rows[name] += rows.shape[0]

    def put(self, name: str, array: np.ndarray | torch.Tensor, dtype: Any = None) -> None:
        """Write a whole array at once (per-frame or not, e.g. the palm template), in its own memory
        order (a Fortran-ordered array is written so, as ``numpy.savez`` does)."""
        if isinstance(array, torch.Tensor):
            array = array.detach().cpu().numpy()
        array = np.asarray(array) if dtype is None else np.asarray(array).astype(dtype)
        with open(self.path(name), "wb") as handle:
            np.lib.format.write_array(handle, array, allow_pickle=False)
        self._rows[name] = -1  # complete

    def close(self) -> dict[str, Path]:
        """Close the files; returns name -> file. Raises ValueError for an array left short."""
        for handle in self._files.values():
            handle.close()
        short = {n: r for n, r in self._rows.items() if 0 <= r != self.frames}
        if short:
            raise ValueError(f"per-frame arrays left short of {self.frames} rows: {short}")
        return {name: self.path(name) for name in self._rows}

    def discard(self) -> None:
        for handle in self._files.values():
            with contextlib.suppress(OSError):
                handle.close()
        shutil.rmtree(self.folder, ignore_errors=True)


#: bytes copied at a time from a spooled ``.npy`` file into the archive
_COPY_BLOCK = 1 << 20


def write_keypoints3d(path: str | Path, arrays: Mapping[str, np.ndarray | Path]) -> Path:
    """Write keypoints3d.npz (compressed, atomically); ``arrays`` needs every :data:`KEYPOINTS_KEYS`.

    A value is an array or the path of a ``.npy`` file (:class:`FrameArrays`), streamed into the
    archive a block at a time; the members come in ``arrays``' order and are the bytes
    ``numpy.savez_compressed`` writes.
    """
    missing = [k for k in KEYPOINTS_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"keypoints3d arrays lack {missing}")
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    try:
        # numpy.savez_compressed's archive: deflate, zip64 members named NAME.npy
        with zipfile.ZipFile(tmp, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as archive:
            for name, value in arrays.items():
                with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                    if isinstance(value, (str, Path)):
                        with open(value, "rb") as source:
                            shutil.copyfileobj(source, member, _COPY_BLOCK)
                    else:
                        np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=True)
        os.replace(tmp, path)
    except OSError:
        _remove_quietly(tmp)
        raise
    return path


def read_keypoints3d(path: str | Path) -> dict[str, np.ndarray]:
    """Read keypoints3d.npz into a dict of arrays (the keys of the module table).

    Raises:
        OutputError: missing/unreadable file or a missing key.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except FileNotFoundError:
        raise OutputError(f"{path} does not exist") from None
    except (OSError, ValueError) as exc:
        raise OutputError(f"{path}: not a readable .npz file ({exc})") from None
    missing = [k for k in KEYPOINTS_KEYS if k not in arrays]
    if missing:
        raise OutputError(f"{path}: lacks the arrays {missing}")
    return arrays


def _jsonable(value: Any) -> Any:
    """Plain JSON types; non-finite floats become None (JSON has no NaN)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_metadata(path: str | Path, metadata: Mapping[str, Any]) -> Path:
    """Write metadata.json atomically; NaN values are written as null."""
    path = Path(path)
    _atomic_text(path, json.dumps(_jsonable(metadata), indent=2, allow_nan=False) + "\n")
    return path


def read_metadata(path: str | Path) -> dict[str, Any]:
    """Read metadata.json (a file or an OUT folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / METADATA_NAME
    try:
        metadata = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise OutputError(f"{path} does not exist; is this a `tensorpipe process` output folder?") from None
    except (OSError, ValueError, RecursionError) as exc:
        raise OutputError(f"{path}: not readable JSON ({str(exc)[:200]})") from None
    if not isinstance(metadata, dict):
        raise OutputError(f"{path}: metadata must be a JSON object")
    return metadata


def is_process_output(folder: str | Path) -> bool:
    """True when ``folder`` holds a metadata.json written by ``tensorpipe process``."""
    try:
        return read_metadata(Path(folder)).get("tool") == TOOL_NAME
    except OutputError:
        return False


@dataclass
class ProcessOutput:
    """An OUT folder read back: both trajectories, the metadata, the 3D keypoints on demand.

    Attributes:
        path: the folder. metadata: metadata.json. trajectories: ``{"left": Trajectory, ...}``.
        frame: the frame of reference the trajectories are in (``metadata["frame"]["name"]``).
    """

    path: Path
    metadata: dict[str, Any]
    trajectories: dict[str, Trajectory]

    @property
    def frame(self) -> str:
        return frame_name(self.metadata, self.path / METADATA_NAME)

    def keypoints3d(self) -> dict[str, np.ndarray]:
        return read_keypoints3d(self.path / KEYPOINTS_NAME)


def read_process_output(folder: str | Path) -> ProcessOutput:
    """Read an OUT folder written by ``tensorpipe process`` (for evaluate, robot, viz).

    Raises:
        OutputError: not a process output, or a file in it is damaged (named in the message).
    """
    folder = Path(folder)
    try:
        # One run or a refusal: never new trajectories beside the metadata of an older run.
        verify_outputs(folder, "process", PROCESS_FILES[:3])
    except OutputGuardError as exc:
        raise OutputError(str(exc)) from None
    metadata = read_metadata(folder)
    if metadata.get("tool") != TOOL_NAME:
        raise OutputError(f"{folder / METADATA_NAME} was not written by `{TOOL_NAME}`")
    frame = frame_name(metadata, folder / METADATA_NAME)
    trajectories = {hand: read_trajectory_csv(trajectory_path(folder, hand), hand=hand, frame=frame)
                    for hand in HAND_NAMES}
    return ProcessOutput(path=folder, metadata=metadata, trajectories=trajectories)


def frame_name(metadata: Mapping[str, Any], where: Path | str = METADATA_NAME) -> str:
    """The name of the frame the trajectories are in: ``metadata["frame"]["name"]`` as ``process``
    writes it (``camera`` when the metadata has no ``frame``).

    Raises:
        OutputError: a ``frame`` that is not a mapping with a string ``name``.
    """
    frame = metadata.get("frame")
    if frame is None:
        return "camera"
    if not isinstance(frame, Mapping) or not isinstance(frame.get("name", "camera"), str):
        raise OutputError(f"{where}: frame must be a mapping with a name ({{\"name\": ...}}), got {frame!r}")
    return frame.get("name", "camera")


def camera_to_target(metadata: Mapping[str, Any], where: Path | str = METADATA_NAME) -> np.ndarray | None:
    """``(4, 4)`` camera -> output frame transform (``metadata["frame"]["camera_to_target"]``), or
    None when the trajectories are in the camera frame.

    Raises:
        OutputError: a frame that is not a mapping, or a transform that is not a finite 4x4 matrix.
    """
    frame_name(metadata, where)
    matrix = (metadata.get("frame") or {}).get("camera_to_target")
    if matrix is None:
        return None
    try:
        matrix = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        matrix = np.zeros(0)
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise OutputError(f"{where}: frame.camera_to_target must be a finite 4x4 matrix")
    return matrix


def read_trajectories(folder: str | Path, *, lenient: bool = False) -> dict[str, Trajectory]:
    """The trajectory CSVs of ``folder`` that exist, keyed ``left`` / ``right``, in the frame its
    metadata.json names (``camera`` without one). For stages that also take a folder holding only
    one hand's CSV (e.g. written by hand); :func:`read_process_output` reads a whole process output.

    Raises:
        OutputError: not a folder, no trajectory CSV, a damaged metadata.json or CSV (named).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise OutputError(f"{folder} is not a folder (expected the output of `{TOOL_NAME}`)")
    frame = "camera"
    if (folder / METADATA_NAME).exists():
        frame = frame_name(read_metadata(folder), folder / METADATA_NAME)
    trajectories = {hand: read_trajectory_csv(trajectory_path(folder, hand), lenient=lenient, hand=hand, frame=frame)
                    for hand in HAND_NAMES if trajectory_path(folder, hand).is_file()}
    if not trajectories:
        raise OutputError(f"{folder}: no trajectory_left.csv or trajectory_right.csv")
    return trajectories


#: what later commands write into a process output, from its trajectories
DERIVED_RESULTS = ("evaluation", "robot", "report.html", "recording.rrd", "render")


def prepare_output_folder(out_dir: str | Path, session_dir: str | Path, force: bool = False) -> Path:
    """Check that ``out_dir`` may receive a process output, and create it.

    Ownership is :mod:`~handtraj.tensorpipe.output_guard`'s: the process files
    (:data:`PROCESS_FILES`) of a previous run are replaced only with ``force``, whichever session
    they came from; a user's file of one of those names is never replaced; other files in the
    folder (``evaluation/``, the user's own) are left alone. Never allowed, even with ``force``:
    the session folder itself, a folder that is a session, or a folder the session lies inside.

    Raises:
        OutputError: with the reason and what to do.
    """
    out = Path(out_dir).expanduser().resolve()
    session = Path(session_dir).expanduser().resolve()
    if out == session or session.is_relative_to(out):
        raise OutputError(f"--out {out_dir} would write over the session {session_dir}; choose another folder")
    if (out / "session.json").exists() or (out / "frames.csv").exists():
        raise OutputError(f"--out {out_dir} is a recorded session; refusing to write into it")
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out_dir} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not is_process_output(out) and read_manifest(out) is None and not force:
        raise OutputError(
            f"--out {out_dir} is not empty and is not a previous `tensorpipe process` output; "
            "choose an empty folder or pass --force to write beside its files (they are never replaced)"
        )
    try:
        guard = OutputFolder(out, "process", force=force, source=session)
        _adopt_unlisted_process_output(guard)
        guard.check(PROCESS_FILES)
    except OutputGuardError as exc:
        raise OutputError(f"--out {out_dir}: {exc}") from None
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create --out {out_dir}: {exc.strerror or exc}") from None
    derived = [name for name in DERIVED_RESULTS if (out / name).exists()]
    if derived:
        # Left in place (they are the user's results too), but they describe the old trajectories.
        logging.getLogger(__name__).warning(
            "%s: the results here (%s) were computed from the previous trajectories and are now stale; rerun "
            "`tensorpipe evaluate` / `robot` / `report` / `view` / `render`", out_dir, ", ".join(derived))
    return out


def _adopt_unlisted_process_output(guard: OutputFolder) -> None:
    """A process output without a manifest (an older version wrote it): its metadata.json says
    `process` wrote it, so its process files count as tensorpipe's (replaceable with --force)."""
    if read_manifest(guard.folder) is not None or not is_process_output(guard.folder):
        return
    source = read_metadata(guard.folder).get("session")
    for name in PROCESS_FILES:
        if (guard.folder / name).is_file():
            guard.manifest["files"][name] = {"command": "process", "source": str(source), "size": None, "sha256": None}


@contextlib.contextmanager
def staged_process_output(out_dir: str | Path, source: Any = None) -> Iterator[Path]:
    """A staging folder for one process run's files, moved into ``out_dir`` as a whole.

    :func:`prepare_output_folder` has checked the user's ``--force`` before the run, so the commit
    replaces the previous run's process files; a user's file is still never replaced.

    Raises:
        OutputError: a full disk (naming the file) or a file that must not be replaced; ``out_dir``
            then holds the previous run unchanged.
    """
    try:
        guard = OutputFolder(out_dir, "process", force=True, source=None if source is None else str(source))
        _adopt_unlisted_process_output(guard)
        with guard.staged() as staging:
            yield staging
    except OutputGuardError as exc:
        raise OutputError(str(exc)) from None
