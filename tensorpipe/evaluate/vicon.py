"""Vicon Nexus CSV exports: reader and writer.

Layout (what Nexus 2.x writes with *File > Export > CSV*; confirmed against published exports,
e.g. the Konstanz CCU wiki's sample ``Trajectories;...;100;...;Frame;Sub Frame;X;Y;Z;...;mm;mm;mm``
at https://ccu.uni-konstanz.de/wiki/ and the readers in PaulT95/Import_Vicon_Data, which parse
the ``Trajectories`` / ``Model Outputs`` blocks the same way). The file is a sequence of blocks
separated by one blank line; every block is::

    Trajectories                           <- block title: Trajectories, Model Outputs, Segments, Devices, ...
    100                                    <- capture rate of this block in Hz
    ,,Subject:LFIN,,,Subject:RFIN,,        <- channel names, each above its first (X) column
    Frame,Sub Frame,X,Y,Z,X,Y,Z            <- component header
    ,,mm,mm,mm,mm,mm,mm                    <- units (mm, deg, ...)
    1,0,-391.888,-6180.01,1734.43,,,       <- data; empty cells = occluded / not computed
    ...

``Segments`` blocks have six components per segment, ``RX,RY,RZ`` (helical axis-angle vector in
degrees: direction = axis, length = angle) and ``TX,TY,TZ`` (mm), both expressed in the Vicon
world frame. ``Model Outputs`` carry whatever the model computes (angles in deg, positions in mm).
Blocks this module does not interpret (``Devices``, ``Joints``, ...) are parsed and kept as raw
channels.

Writer (used by the simulator to emit ground truth)::

    write_nexus_csv(path, rate_hz, markers={"RFIN": xyz_mm, ...}, subject="Subject",
                    segments={"RHand": (rotation_deg, translation_mm)}, first_frame=1)

``xyz_mm``, ``rotation_deg`` and ``translation_mm`` are ``(N, 3)`` arrays; NaN rows (or any NaN in
a row) are written as empty cells, which is how Nexus marks an occluded marker. The file is
written with CRLF line ends like Nexus on Windows; an existing file is never overwritten unless
``overwrite=True``.

Reader::

    capture = read_nexus_csv(path)          # ViconCapture
    capture.rate_hz, capture.frames, capture.times      # (N,) int64 frame numbers, (N,) s from first frame
    capture.marker("RFIN")                  # (N, 3) mm, NaN where occluded (subject prefix optional)
    capture.marker_m("RFIN")                # same in metres
    capture.segments["Subject:RHand"]       # SegmentTrack(rotation_deg (N,3), translation_mm (N,3))

Malformed files raise :class:`ViconFormatError` naming the file and the 1-based line number;
with ``strict=False`` bad data rows become missing samples and are listed in
``capture.problems`` instead.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from handtraj.tensorpipe.session import read_regular_file

#: Block titles this module interprets; others are kept as raw channels.
TRAJECTORIES = "Trajectories"
MODEL_OUTPUTS = "Model Outputs"
SEGMENTS = "Segments"
SEGMENT_COMPONENTS = ("RX", "RY", "RZ", "TX", "TY", "TZ")
SEGMENT_UNITS = ("deg", "deg", "deg", "mm", "mm", "mm")


class ViconFormatError(ValueError):
    """A Nexus CSV file that cannot be read; the message names the file and line."""


@dataclass
class NexusBlock:
    """One block of a Nexus CSV export, as written.

    Attributes:
        title: block title (``Trajectories``, ``Segments``, ...).
        rate_hz: capture rate from the block's second row.
        frames: ``(N,)`` int64 frame numbers.
        sub_frames: ``(N,)`` int64 sub-frame numbers (0 except in device blocks).
        channels: channel name (``Subject:RFIN``) -> ``(N, C)`` float64 values, NaN = empty cell.
        components: channel name -> component headers (``("X", "Y", "Z")``).
        units: channel name -> units per component (``("mm", "mm", "mm")``).
        line: 1-based line number of the block title in the file.
    """

    title: str
    rate_hz: float
    frames: np.ndarray
    sub_frames: np.ndarray
    channels: dict[str, np.ndarray]
    components: dict[str, tuple[str, ...]]
    units: dict[str, tuple[str, ...]]
    line: int


@dataclass
class SegmentTrack:
    """A segment's pose over time in the Vicon world frame.

    Attributes:
        rotation_deg: ``(N, 3)`` helical axis-angle vector in degrees (Nexus ``RX RY RZ``).
        translation_mm: ``(N, 3)`` segment origin in millimetres (Nexus ``TX TY TZ``).
    """

    rotation_deg: np.ndarray
    translation_mm: np.ndarray

    def matrices(self) -> np.ndarray:
        """``(N, 3, 3)`` rotation matrices (segment to world), NaN where the sample is missing."""
        from scipy.spatial.transform import Rotation

        out = np.full((len(self.rotation_deg), 3, 3), np.nan)
        ok = np.isfinite(self.rotation_deg).all(axis=1)
        if ok.any():
            out[ok] = Rotation.from_rotvec(np.deg2rad(self.rotation_deg[ok])).as_matrix()
        return out


@dataclass
class ViconCapture:
    """Everything read from one Nexus CSV export, on the frames of its Trajectories block.

    Attributes:
        path: the file read.
        rate_hz: marker capture rate (Hz).
        frames: ``(N,)`` int64 Nexus frame numbers.
        times: ``(N,)`` float64 seconds, ``(frame - frames[0]) / rate_hz``.
        markers: ``Subject:Marker`` -> ``(N, 3)`` float64 millimetres, NaN where occluded.
        segments: ``Subject:Segment`` -> :class:`SegmentTrack` on the same frames (NaN where absent).
        model_outputs: ``Subject:Output`` -> ``(N, C)`` on the same frames.
        blocks: every block as written (including ones not interpreted).
        problems: human-readable notes on rows read as missing (``strict=False``).
    """

    path: Path
    rate_hz: float
    frames: np.ndarray
    times: np.ndarray
    markers: dict[str, np.ndarray]
    segments: dict[str, SegmentTrack] = field(default_factory=dict)
    model_outputs: dict[str, np.ndarray] = field(default_factory=dict)
    blocks: list[NexusBlock] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.frames)

    def _find(self, table: Mapping[str, object], name: str, kind: str) -> str:
        if name in table:
            return name
        bare = [key for key in table if key.split(":")[-1] == name]
        if len(bare) == 1:
            return bare[0]
        if len(bare) > 1:
            raise KeyError(f"{self.path}: {kind} {name!r} is ambiguous, found {bare}; give Subject:{name}")
        raise KeyError(f"{self.path}: no {kind} {name!r}; the file has {sorted(table)}")

    def has_marker(self, name: str) -> bool:
        try:
            self._find(self.markers, name, "marker")
            return True
        except KeyError:
            return False

    def marker(self, name: str) -> np.ndarray:
        """``(N, 3)`` millimetres of marker ``name`` (``RFIN`` or ``Subject:RFIN``), NaN where occluded."""
        return self.markers[self._find(self.markers, name, "marker")]

    def marker_m(self, name: str) -> np.ndarray:
        """``(N, 3)`` metres of marker ``name``, NaN where occluded."""
        return self.marker(name) / 1000.0

    def markers_m(self) -> dict[str, np.ndarray]:
        """All markers in metres: name -> ``(N, 3)``."""
        return {name: xyz / 1000.0 for name, xyz in self.markers.items()}

    def segment(self, name: str) -> SegmentTrack:
        return self.segments[self._find(self.segments, name, "segment")]


# ---------------------------------------------------------------------------- reading
def _blank(row: list[str]) -> bool:
    return all(cell.strip() == "" for cell in row)


def _parse_number(cell: str) -> float:
    """A data cell: empty = not measured (NaN); otherwise a finite decimal number.

    ``inf``/``nan`` text and numbers that overflow a float are refused (ValueError): Nexus never
    writes them, and taken as values they would pass every later check.
    """
    cell = cell.strip()
    if cell == "":
        return math.nan
    value = float(cell)
    if not math.isfinite(value):
        raise ValueError(f"{cell!r} is not a finite number")
    return value


def _parse_block(path: Path, rows: list[tuple[int, list[str]]], strict: bool, problems: list[str]) -> NexusBlock:
    """``rows``: (1-based line, cells) from the title row to the last data row of one block."""
    title_line, title_row = rows[0]
    title = title_row[0].strip()
    if len(rows) < 5:
        raise ViconFormatError(
            f"{path}, line {title_line}: block {title!r} is truncated; expected title, rate, names, "
            f"'Frame,Sub Frame,...' and units rows before the data")
    rate_line, rate_row = rows[1]
    try:
        rate_hz = float(rate_row[0])
    except (ValueError, IndexError):
        raise ViconFormatError(f"{path}, line {rate_line}: expected the capture rate of block {title!r}, got {rate_row[:3]}") from None
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ViconFormatError(f"{path}, line {rate_line}: capture rate must be positive, got {rate_hz}")
    names_line, names_row = rows[2]
    header_line, header_row = rows[3]
    units_line, units_row = rows[4]
    if len(header_row) < 2 or header_row[0].strip() != "Frame" or header_row[1].strip() != "Sub Frame":
        raise ViconFormatError(
            f"{path}, line {header_line}: expected the header 'Frame,Sub Frame,...' of block {title!r}, got {header_row[:4]}")
    width = len(header_row)
    while width > 2 and header_row[width - 1].strip() == "":
        width -= 1  # trailing separators
    header = [cell.strip() for cell in header_row[:width]]

    # Channel names sit above their first component column; the channel spans until the next name.
    starts = [(col, names_row[col].strip()) for col in range(2, min(width, len(names_row))) if names_row[col].strip()]
    if not starts:
        raise ViconFormatError(f"{path}, line {names_line}: block {title!r} names no channels (e.g. 'Subject:RFIN' above its X column)")
    if starts[0][0] != 2:
        raise ViconFormatError(f"{path}, line {names_line}: columns 3..{starts[0][0]} of block {title!r} have no channel name")
    spans = []
    for k, (col, name) in enumerate(starts):
        end = starts[k + 1][0] if k + 1 < len(starts) else width
        if any(name == other for _, other, _ in spans):
            if title == TRAJECTORIES:
                raise ViconFormatError(f"{path}, line {names_line}: marker {name!r} appears twice")
            name = f"{name}#{sum(other.split('#')[0] == name for _, other, _ in spans) + 1}"  # e.g. device channels
        spans.append((col, name, end))
    units = [(units_row[c].strip() if c < len(units_row) else "") for c in range(width)]

    data_rows = rows[5:]
    n = len(data_rows)
    frames = np.zeros(n, dtype=np.int64)
    sub_frames = np.zeros(n, dtype=np.int64)
    values = np.full((n, width - 2), np.nan)
    keep = np.ones(n, dtype=bool)
    for i, (line, row) in enumerate(data_rows):
        if len(row) > width and not _blank(row[width:]):
            message = f"{path}, line {line}: {len(row)} cells but block {title!r} has {width} columns"
            if strict:
                raise ViconFormatError(message)
            problems.append(message + "; row ignored")
            keep[i] = False
            continue
        cells = row[:width] + [""] * max(0, width - len(row))  # short rows: trailing cells empty
        try:
            frames[i] = int(cells[0])
            sub_frames[i] = int(cells[1]) if cells[1].strip() else 0
        except (ValueError, OverflowError):  # OverflowError: beyond int64
            message = f"{path}, line {line}: frame number {cells[0]!r} / sub frame {cells[1]!r} are not integers"
            if strict:
                raise ViconFormatError(message) from None
            problems.append(message + "; row ignored")
            keep[i] = False
            continue
        for c in range(2, width):
            try:
                values[i, c - 2] = _parse_number(cells[c])
            except ValueError:
                message = f"{path}, line {line}, column {c + 1} ({header[c]}): {cells[c]!r} is not a number"
                if strict:
                    raise ViconFormatError(message) from None
                problems.append(message + "; read as missing")
    frames, sub_frames, values = frames[keep], sub_frames[keep], values[keep]
    if len(frames) > 1 and np.any(np.diff(frames + sub_frames / 1e6) <= 0):
        bad = int(np.flatnonzero(np.diff(frames + sub_frames / 1e6) <= 0)[0]) + 1
        raise ViconFormatError(f"{path}: block {title!r}: frame numbers do not increase at frame {frames[bad]}")

    channels, components, channel_units = {}, {}, {}
    for col, name, end in spans:
        block_values = values[:, col - 2:end - 2].copy()
        # A sample with some components empty is not a measurement: drop the whole sample.
        partial = np.isnan(block_values).any(axis=1) & ~np.isnan(block_values).all(axis=1)
        if partial.any():
            problems.append(f"{path}: block {title!r}, channel {name!r}: {int(partial.sum())} sample(s) with only "
                            f"some components (first at frame {frames[partial][0]}) read as missing")
            block_values[partial] = np.nan
        channels[name] = block_values
        components[name] = tuple(header[col:end])
        channel_units[name] = tuple(units[col:end])
    return NexusBlock(title, rate_hz, frames, sub_frames, channels, components, channel_units, title_line)


def _on_frames(block: NexusBlock, frames: np.ndarray, channel: str) -> np.ndarray:
    """A block's channel placed on other frame numbers (NaN where the block has no row)."""
    values = block.channels[channel]
    out = np.full((len(frames), values.shape[1]), np.nan)
    main = block.sub_frames == 0
    own_frames, own_values = block.frames[main], values[main]
    if len(own_frames) == 0:
        return out
    index = np.clip(np.searchsorted(own_frames, frames), 0, len(own_frames) - 1)
    hit = own_frames[index] == frames
    out[hit] = own_values[index[hit]]
    return out


def read_nexus_csv(path: str | Path, strict: bool = True) -> ViconCapture:
    """Read a Vicon Nexus CSV export (see the module docstring for the layout).

    Args:
        path: the ``.csv`` file.
        strict: raise on malformed data rows; ``False`` reads them as missing samples and lists
            them in ``capture.problems``. Structural damage (missing header rows) always raises.

    Returns:
        :class:`ViconCapture` on the frames of the ``Trajectories`` block (or of the first block
        when there is none).

    Raises:
        ViconFormatError: naming the file and 1-based line.
        FileNotFoundError: the file does not exist.
    """
    path = Path(path)
    try:
        raw = read_regular_file(path)
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise ViconFormatError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if b"\x00" in raw:
        raise ViconFormatError(f"{path}: a binary file, not a Nexus CSV export (a .c3d needs exporting to CSV first)")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("cp1252", errors="replace")  # Nexus on Windows writes subject names in the ANSI code page
    sample = text[:4096]
    delimiter = ";" if sample.count(";") > sample.count(",") else ","
    try:
        rows = list(csv.reader(io.StringIO(text, newline=""), delimiter=delimiter))
    except csv.Error as exc:  # a cell beyond csv's field size limit, a stray quote at the end
        raise ViconFormatError(f"{path}: not a readable CSV ({exc})") from None
    if rows and text and not text.endswith(("\n", "\r")):
        # Nexus ends every line, the last included; a last line without its end was cut off while
        # written, and its last cell may be a number cut short (11 for 1104.2).
        message = f"{path}, line {len(rows)}: the last line has no line end (file cut off mid-row)"
        if strict:
            raise ViconFormatError(message + "; read with strict=False to ignore that row")
        problems_cut = [message + "; row ignored"]
        rows = rows[:-1]
    else:
        problems_cut = []

    groups: list[list[tuple[int, list[str]]]] = []
    current: list[tuple[int, list[str]]] = []
    for number, row in enumerate(rows, start=1):
        if _blank(row):
            if current:
                groups.append(current)
                current = []
            continue
        current.append((number, row))
    if current:
        groups.append(current)
    if not groups:
        raise ViconFormatError(f"{path}: the file is empty")

    problems: list[str] = problems_cut
    blocks = [_parse_block(path, group, strict, problems) for group in groups]
    trajectories = [b for b in blocks if b.title == TRAJECTORIES]
    if len(trajectories) > 1:
        raise ViconFormatError(f"{path}, line {trajectories[1].line}: a second 'Trajectories' block")
    base = trajectories[0] if trajectories else blocks[0]
    main = base.sub_frames == 0
    frames = base.frames[main]
    rate_hz = base.rate_hz
    times = (frames - frames[0]).astype(np.float64) / rate_hz if len(frames) else np.zeros(0)

    markers: dict[str, np.ndarray] = {}
    if trajectories:
        for name, values in base.channels.items():
            if values.shape[1] != 3 or base.components[name] != ("X", "Y", "Z"):
                raise ViconFormatError(f"{path}, line {base.line + 3}: marker {name!r} has columns "
                                       f"{base.components[name]}, expected X,Y,Z")
            if any(u not in ("mm", "") for u in base.units[name]):
                raise ViconFormatError(f"{path}, line {base.line + 4}: marker {name!r} in {base.units[name]}, expected mm")
            markers[name] = values[main]

    segments: dict[str, SegmentTrack] = {}
    model_outputs: dict[str, np.ndarray] = {}
    for block in blocks:
        if block is base and trajectories:
            continue
        if block.title == SEGMENTS:
            for name in block.channels:
                comps = block.components[name]
                if set(SEGMENT_COMPONENTS) - set(comps):
                    raise ViconFormatError(f"{path}, line {block.line + 3}: segment {name!r} has columns {comps}, "
                                           f"expected {','.join(SEGMENT_COMPONENTS)}")
                values = _on_frames(block, frames, name)
                order = [comps.index(c) for c in SEGMENT_COMPONENTS]
                values = values[:, order]
                rotation_units = [block.units[name][comps.index(c)] for c in SEGMENT_COMPONENTS[:3]]
                if "rad" in rotation_units:
                    values[:, :3] = np.rad2deg(values[:, :3])
                segments[name] = SegmentTrack(values[:, :3], values[:, 3:])
        elif block.title == MODEL_OUTPUTS:
            for name in block.channels:
                model_outputs[name] = _on_frames(block, frames, name)
    return ViconCapture(path, rate_hz, frames, times, markers, segments, model_outputs, blocks, problems)


# ---------------------------------------------------------------------------- writing
def _write_block(handle, title: str, rate_hz: float, channels: list[tuple[str, np.ndarray]],
                 components: tuple[str, ...], units: tuple[str, ...], frames: np.ndarray) -> None:
    width = len(components)
    names = ["", ""]
    for name, _ in channels:
        names += [name] + [""] * (width - 1)
    header = [title, format(rate_hz, "g"), ",".join(names),
              ",".join(["Frame", "Sub Frame"] + list(components) * len(channels)),
              ",".join(["", ""] + list(units) * len(channels))]
    handle.write("\r\n".join(header) + "\r\n")
    columns = [frames.astype(np.float64)[:, None], np.zeros((len(frames), 1))]
    for _, values in channels:
        sample = np.array(values, dtype=np.float64)
        sample[~np.isfinite(sample).all(axis=1)] = np.nan  # Nexus leaves occluded samples empty
        columns.append(sample)
    text = io.StringIO()
    np.savetxt(text, np.concatenate(columns, axis=1), fmt=["%d", "%d"] + ["%.9g"] * (width * len(channels)),
               delimiter=",", newline="\r\n")
    # numbers never contain "nan": an empty cell is what Nexus writes for a missing sample
    handle.write(text.getvalue().replace("nan", ""))


def _check_series(name: str, values: np.ndarray, n: int, what: str) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (n, 3):
        raise ValueError(f"{what} {name!r} must have shape ({n}, 3), got {values.shape}")
    return values


def write_nexus_csv(path: str | Path, rate_hz: float, markers: Mapping[str, np.ndarray], subject: str = "Subject",
                    segments: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None, first_frame: int = 1,
                    overwrite: bool = False) -> Path:
    """Write a Nexus-layout CSV export (``Trajectories`` block, then ``Segments`` if given).

    Args:
        path: the ``.csv`` file to create.
        rate_hz: capture rate in Hz (Vicon in the thesis: 60).
        markers: marker name (without subject) -> ``(N, 3)`` millimetres in the Vicon frame,
            NaN where occluded (written as empty cells).
        subject: Nexus subject name; channels are written as ``subject:name``.
        segments: segment name -> ``(rotation_deg, translation_mm)``, each ``(N, 3)``: helical
            axis-angle in degrees and origin in mm, segment-to-world.
        first_frame: Nexus frame number of the first row.
        overwrite: replace an existing file (default refuses).

    Returns:
        ``path``.
    """
    path = Path(path)
    if not markers:
        raise ValueError("write_nexus_csv needs at least one marker")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    n = len(next(iter(markers.values())))
    marker_channels = [(f"{subject}:{name}", _check_series(name, xyz, n, "marker")) for name, xyz in markers.items()]
    frames = np.arange(first_frame, first_frame + n)
    path.parent.mkdir(parents=True, exist_ok=True)
    for name, _ in marker_channels:
        if "," in name or "\n" in name:
            raise ValueError(f"marker name {name!r} cannot be written to a CSV header")
    with path.open("w", newline="", encoding="utf-8") as handle:
        _write_block(handle, TRAJECTORIES, rate_hz, marker_channels, ("X", "Y", "Z"), ("mm", "mm", "mm"), frames)
        if segments:
            handle.write("\r\n")
            channels = []
            for name, (rotation_deg, translation_mm) in segments.items():
                rotation = _check_series(name, rotation_deg, n, "segment rotation")
                translation = _check_series(name, translation_mm, n, "segment translation")
                channels.append((f"{subject}:{name}", np.concatenate([rotation, translation], axis=1)))
            _write_block(handle, SEGMENTS, rate_hz, channels, SEGMENT_COMPONENTS, SEGMENT_UNITS, frames)
    return path
