"""Generic pose-trajectory text files (TUM RGB-D benchmark style) for mocap systems other than Vicon.

One pose per line: ``t x y z qx qy qz qw`` (seconds, metres, unit quaternion **x, y, z, w last**
as in the TUM benchmark and ROS), separated by spaces or commas. Lines starting with ``#`` are
comments; a first line of column names (``t,x,y,z,qx,qy,qz,qw`` or ``timestamp tx ty tz ...``)
is a header. ``t x y z`` alone (4 columns) is a position-only trajectory. Empty fields or
``nan`` mean a missing sample. Inside the project quaternions are ``(w, x, y, z)``; this module
converts at the boundary.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handtraj.tensorpipe.session import read_regular_file


class TumFormatError(ValueError):
    """A trajectory text file that cannot be read; the message names the file and line."""


@dataclass
class PoseTrack:
    """A ground-truth pose trajectory.

    Attributes:
        path: the file read.
        times: ``(N,)`` float64 seconds, strictly increasing.
        positions: ``(N, 3)`` float64 metres, NaN where missing.
        quaternions_wxyz: ``(N, 4)`` unit quaternions, **w first**, NaN where missing or absent.
    """

    path: Path
    times: np.ndarray
    positions: np.ndarray
    quaternions_wxyz: np.ndarray

    @property
    def has_orientation(self) -> bool:
        return bool(np.isfinite(self.quaternions_wxyz).all(axis=1).any())


_SPLIT = re.compile(r"[,\s;]+")


def _cells(line: str) -> list[str]:
    # Keep empty fields between commas (missing values); whitespace-separated files have none.
    if "," in line:
        return [c.strip() for c in line.split(",")]
    return [c for c in _SPLIT.split(line.strip()) if c]


def read_tum(path: str | Path) -> PoseTrack:
    """Read a ``t x y z [qx qy qz qw]`` file.

    Raises:
        TumFormatError: wrong column count, text where a number belongs, times not increasing;
            the message names the file and the 1-based line.
    """
    path = Path(path)
    try:
        lines = read_regular_file(path).decode("utf-8-sig").splitlines()
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise TumFormatError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise TumFormatError(f"{path}: not a text file ({exc})") from None
    rows: list[tuple[int, list[float]]] = []
    width = None
    for number, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        cells = _cells(stripped)
        if not cells:
            raise TumFormatError(f"{path}, line {number}: only separators in {stripped[:80]!r}")
        if not rows and width is None and not _is_number(cells[0]):
            width = len(cells)  # header row
            if width not in (4, 8):
                raise TumFormatError(f"{path}, line {number}: header has {width} columns, expected t x y z [qx qy qz qw]")
            continue
        if width is None:
            width = len(cells)
            if width not in (4, 8):
                raise TumFormatError(f"{path}, line {number}: {width} columns, expected 4 (t x y z) or 8 (t x y z qx qy qz qw)")
        if len(cells) != width:
            raise TumFormatError(f"{path}, line {number}: {len(cells)} columns, expected {width}")
        try:
            values = [math.nan if c == "" else _number(c) for c in cells]
        except ValueError:
            raise TumFormatError(f"{path}, line {number}: non-numeric or infinite value in {stripped[:200]!r}") from None
        if not math.isfinite(values[0]):
            raise TumFormatError(f"{path}, line {number}: the time must be a number")
        rows.append((number, values))
    if not rows:
        raise TumFormatError(f"{path}: no samples")
    data = np.array([values for _, values in rows], dtype=np.float64)
    steps = np.diff(data[:, 0])
    if np.any(steps <= 0):
        bad = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise TumFormatError(f"{path}, line {rows[bad][0]}: time {data[bad, 0]} does not increase")
    positions = data[:, 1:4].copy()
    positions[~np.isfinite(positions).all(axis=1)] = np.nan
    quaternions = np.full((len(data), 4), np.nan)
    if width == 8:
        xyzw = data[:, 4:8]
        norm = np.linalg.norm(xyzw, axis=1)
        ok = np.isfinite(norm) & (norm > 1e-9)
        bad = np.flatnonzero(ok & (np.abs(norm - 1) > 1e-3))
        if len(bad):
            raise TumFormatError(f"{path}, line {rows[bad[0]][0]}: quaternion norm {norm[bad[0]]:.4f}, expected a unit quaternion")
        quaternions[ok] = np.concatenate([xyzw[ok, 3:4], xyzw[ok, :3]], axis=1) / norm[ok, None]
    return PoseTrack(path, data[:, 0], positions, quaternions)


def _number(cell: str) -> float:
    """A cell as a float: ``nan`` marks a missing value; ``inf`` and ``1_000`` are refused."""
    value = float(cell)
    if math.isinf(value) or "_" in cell:
        raise ValueError(f"{cell!r} is not a finite number")
    return value


def _is_number(cell: str) -> bool:
    try:
        _number(cell)
        return True
    except ValueError:
        return cell == ""


def write_tum(path: str | Path, times: np.ndarray, positions: np.ndarray, quaternions_wxyz: np.ndarray | None = None,
              overwrite: bool = False) -> Path:
    """Write ``t x y z qx qy qz qw`` (space separated, TUM order with w last).

    Args:
        times: ``(N,)`` seconds; positions: ``(N, 3)`` metres; quaternions_wxyz: ``(N, 4)`` w first or None.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    times = np.asarray(times, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape != (len(times), 3):
        raise ValueError(f"positions must have shape ({len(times)}, 3), got {positions.shape}")
    columns = [times[:, None], positions]
    header = "# t x y z"
    if quaternions_wxyz is not None:
        q = np.asarray(quaternions_wxyz, dtype=np.float64)
        if q.shape != (len(times), 4):
            raise ValueError(f"quaternions must have shape ({len(times)}, 4), got {q.shape}")
        columns.append(q[:, [1, 2, 3, 0]])
        header += " qx qy qz qw"
    np.savetxt(path, np.concatenate(columns, axis=1), fmt="%.9g", header=header[2:], comments="# ")
    return path


def rotation_to_quaternion_wxyz(rotations: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotation matrices (NaN rows allowed) -> ``(N, 4)`` unit quaternions w first
    (NaN where the matrix is NaN)."""
    from scipy.spatial.transform import Rotation

    rotations = np.asarray(rotations, dtype=np.float64)
    out = np.full((len(rotations), 4), np.nan)
    ok = np.isfinite(rotations).all(axis=(1, 2))
    if ok.any():
        out[ok] = Rotation.from_matrix(rotations[ok]).as_quat()[:, [3, 0, 1, 2]]
    return out


def export_tum(path: str | Path, times: np.ndarray, positions: np.ndarray, quaternions_wxyz: np.ndarray | None,
               comment: str = "") -> Path:
    """A TUM file that ``evo`` reads (``timestamp tx ty tz qx qy qz qw``, 8 columns on every line):
    rows with a missing position are left out (evo has no notion of a gap); a missing orientation
    (none in the truth, or NaN) is written as the identity and ``comment`` should say so, since
    only evo's translation error (``evo_ape -r trans_part``, the default) is then meaningful.

    Args:
        times: ``(N,)`` seconds; positions: ``(N, 3)`` metres; quaternions_wxyz: ``(N, 4)`` or None.
    """
    path = Path(path)
    times = np.asarray(times, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(times), 1)) if quaternions_wxyz is None else np.array(quaternions_wxyz, dtype=np.float64)
    q[~np.isfinite(q).all(axis=1)] = [1.0, 0.0, 0.0, 0.0]
    keep = np.isfinite(positions).all(axis=1) & np.isfinite(times)
    table = np.c_[times[keep], positions[keep], q[keep][:, [1, 2, 3, 0]]]
    header = "timestamp tx ty tz qx qy qz qw" + (f"\n{comment}" if comment else "")
    np.savetxt(path, table, fmt="%.9f", header=header, comments="# ")
    return path
