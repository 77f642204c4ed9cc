"""The session folder: what ``record``, ``import`` and ``simulate`` write and every later stage reads.

Layout (``format_version`` 1)::

    SESSION/
      session.json      manifest (see :data:`MANIFEST_KEYS`), rewritten atomically (temp + os.replace)
      frames.csv        index,timestamp_s,rgb,depth[,<stream>...]   one row per frame, appended and
                        flushed after the frame's files are complete; paths relative to SESSION
      frames/000000/    at most ``frames_per_folder`` (500) frames: 000000.jpg + 000000.npy, ...
      parts/001/        a resumed recording (``record --resume``): a complete session folder of its own

Crash safety. Every frame file is written under a temporary name (``.NAME.tmp``) and renamed into
place, and its row is appended to ``frames.csv`` only after both files are in place, so a row always
names complete files. A recording cut off mid-write (SIGKILL, power loss) leaves at worst a partial
last line in ``frames.csv``, orphan ``.tmp`` files and a stale manifest (``ended_cleanly: false``,
``frame_count`` behind): :meth:`Session.open` reads every complete row and ignores the rest.

Parts. An existing session is never overwritten. Recording again into it with ``resume=True`` writes
a new *part* ``SESSION/parts/NNN/`` (a session folder of its own, same camera required). The reader
concatenates the parts after the main folder: positions run on across parts, frame indices are those
of each part's rows offset so that they stay unique and increasing, and each part's timestamps are
shifted onto the first part's clock using the parts' ``start_time`` (host clock at the first frame),
because a device clock restarts with the device.

Confinement. Every path a session file names (``frames.csv``'s rgb, depth and stream columns, the
``parts/`` folders) must stay inside its session folder: absolute paths, ``..`` and symlinks that
resolve outside are refused with one message naming the ``frames.csv`` row, the same message
whether or not the target exists, and anything that is not a regular file (a named pipe, a device,
a folder) is refused before it is opened, so a FIFO cannot make a reader hang.

Depth. Stored as ``uint16`` millimetres (as the Kinect delivers it) or ``float32`` metres, stated in
``depth_unit``; the reader always returns ``float32`` metres with ``0`` where invalid (0, NaN, inf or
negative on disk).
"""

from __future__ import annotations

import collections.abc
import csv
import io
import json
import logging
import math
import os
import stat
import threading
import tokenize
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from handtraj.kernels.intrinsics import PinholeCamera
from handtraj.tensorpipe import __version__

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
MANIFEST_NAME = "session.json"
INDEX_NAME = "frames.csv"
FRAMES_DIR = "frames"
PARTS_DIR = "parts"
BASE_COLUMNS = ("index", "timestamp_s", "rgb", "depth")
DEPTH_UNITS = ("uint16_mm", "float32_m")
#: keys every manifest has (more may follow: frames_per_folder, streams, end_time)
MANIFEST_KEYS = (
    "format_version", "device", "camera", "depth_unit", "nominal_rate_hz", "frame_count",
    "start_time", "software_version", "ended_cleanly", "counters", "extra",
)
#: extra per-frame streams a writer may add: name -> file suffix
#: the message for a frame file that resolves outside its session folder
_OUTSIDE_SYMLINK = "resolves outside the session folder (symlink); refused"
#: Linux names every open descriptor's file under /proc/self/fd (used to confine what was opened)
_PROC_FD = os.path.isdir("/proc/self/fd")
#: bytes read to find a ``.npy`` header (numpy pads headers to 64-byte multiples; depth headers are 128)
_NPY_PREFIX = 512
STREAM_SUFFIXES = {"color": ".color.jpg", "bigdepth": ".bigdepth.npy"}
JPEG_QUALITY = 95
#: the highest nominal rate a manifest may state (a Kinect v2 runs at 30 Hz)
MAX_RATE_HZ = 10_000.0


def depth_to_metres(array: np.ndarray, unit: str) -> np.ndarray:
    """A depth image as stored (``unit``: ``"uint16_mm"`` or ``"float32_m"``) to float32 metres, 0 where invalid."""
    if unit == "uint16_mm":
        return array.astype(np.float32) * np.float32(0.001)
    metres = np.array(array, dtype=np.float32)
    metres[~(np.isfinite(metres) & (metres > 0))] = 0.0
    return metres


class SessionError(Exception):
    """A session folder that cannot be used; the message names the file."""


class SessionExistsError(SessionError, FileExistsError):
    """Writing would overwrite an existing session."""


class FrameError(SessionError):
    """One frame's file is missing or unreadable."""

    def __init__(self, frame: int, file: str | Path, why: str):
        self.frame, self.file, self.why = frame, Path(file), why
        super().__init__(f"frame {frame}: {file}: {why}")


# ---------------------------------------------------------------------------- small file helpers
def utc_now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


def _parse_iso(text: str | None) -> float | None:
    if not text:
        return None
    try:
        return datetime.fromisoformat(text).timestamp()
    except ValueError:
        return None


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp")


def read_regular_file(path: str | Path) -> bytes:
    """The bytes of ``path``, refusing anything that is not a regular file before reading it.

    Opened non-blocking and checked with ``fstat`` on the open descriptor, so a named pipe or a
    device returns at once (and no race lets one be swapped in between a check and the open).

    Raises:
        FileNotFoundError: ``path`` does not exist. OSError: unreadable, or not a regular file
            (``errno`` EINVAL, ``strerror`` "not a regular file").
    """
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise OSError(22, "not a regular file (a named pipe, device or folder)", str(path))
        # os.read straight into bytes: no buffered file object per call (OpenPose folders are
        # thousands of small files); read on until EOF in case the file grew since fstat
        chunks = [os.read(fd, info.st_size + 1)]
        while chunks[-1]:
            chunks.append(os.read(fd, 1 << 20))
        return b"".join(chunks)
    finally:
        os.close(fd)


def _write_atomic(path: Path, data: bytes, fsync: bool = False) -> None:
    """``data`` into ``path`` through a temporary file and a rename: readers see all or nothing."""
    tmp = _tmp_name(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        # Disk full and friends: leave no half-written temporary file behind (it frees the space, too).
        try:
            tmp.unlink()
        except OSError:
            pass
        # write() errors carry no file name; name the file for the one-line message.
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None


def write_json_atomic(path: Path, data: Mapping[str, Any], fsync: bool = True) -> None:
    _write_atomic(Path(path), (json.dumps(data, indent=2) + "\n").encode("utf-8"), fsync=fsync)


def encode_jpg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    import cv2

    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"OpenCV could not encode an image of shape {image.shape} as JPG")
    return buffer.tobytes()


def encode_npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def is_session(path: str | Path) -> bool:
    path = Path(path)
    return (path / MANIFEST_NAME).exists() or (path / INDEX_NAME).exists()


# ---------------------------------------------------------------------------- writer
class SessionWriter:
    """Writes one session folder, frame by frame; a context manager.

    Args:
        path: the session folder; must not exist or be empty. With ``resume=True`` an existing
            session gets a new part ``path/parts/NNN/`` instead (same camera required).
        camera: intrinsics of the registered frame the RGB and depth images share.
        nominal_rate_hz: the device's frame rate.
        depth_unit: ``"uint16_mm"`` (depth arrays uint16 millimetres) or ``"float32_m"``.
        device: ``{"model": ..., "serial": ...}`` and whatever else identifies the sensor.
        frames_per_folder: frames per ``frames/NNNNNN/`` sub-folder (the thesis used 500).
        extra: free-form mapping stored in the manifest (the simulator's parameters, ...).
        streams: extra per-frame files, names from :data:`STREAM_SUFFIXES` (``"color"``: the
            full-resolution colour JPG, ``"bigdepth"``: depth mapped onto it, float32 metres).
        fsync: fsync each frame file before its rename (power-loss safety at some speed cost).
        jpeg_quality: JPG quality 0..100.
        manifest_every_s: rewrite the manifest (frame count, counters) at most this often.

    Thread safety: :meth:`write_frame` may be called from several threads at once; files are
    written in parallel (JPG encoding and file writes release the GIL) and rows are appended
    under a lock, so rows may come out of index order; the reader sorts them.
    """

    def __init__(
        self,
        path: str | Path,
        camera: PinholeCamera,
        *,
        nominal_rate_hz: float,
        depth_unit: str = "uint16_mm",
        device: dict | None = None,
        frames_per_folder: int = 500,
        extra: dict | None = None,
        streams: Sequence[str] = (),
        resume: bool = False,
        fsync: bool = False,
        jpeg_quality: int = JPEG_QUALITY,
        manifest_every_s: float = 1.0,
    ):
        if depth_unit not in DEPTH_UNITS:
            raise ValueError(f"depth_unit must be one of {DEPTH_UNITS}, got {depth_unit!r}")
        if not (math.isfinite(nominal_rate_hz) and nominal_rate_hz > 0):
            raise ValueError(f"nominal_rate_hz must be positive, got {nominal_rate_hz!r}")
        if frames_per_folder < 1:
            raise ValueError(f"frames_per_folder must be >= 1, got {frames_per_folder}")
        unknown = [s for s in streams if s not in STREAM_SUFFIXES]
        if unknown:
            raise ValueError(f"unknown streams {unknown}; known are {sorted(STREAM_SUFFIXES)}")
        self.root = Path(path)
        self.camera = camera
        self.depth_unit = depth_unit
        self.frames_per_folder = int(frames_per_folder)
        self.streams = tuple(streams)
        self.fsync = fsync
        self.jpeg_quality = jpeg_quality
        self.manifest_every_s = manifest_every_s
        self.path = self._claim_folder(self.root, camera, resume)
        self.manifest: dict[str, Any] = {
            "format_version": FORMAT_VERSION,
            "device": dict(device or {"model": "unknown", "serial": None}),
            "camera": camera.to_dict(),
            "depth_unit": depth_unit,
            "nominal_rate_hz": float(nominal_rate_hz),
            "frame_count": 0,
            "start_time": None,  # set at the first frame: host clock when the recording began
            "software_version": __version__,
            "ended_cleanly": False,
            "counters": {"offered": 0, "written": 0, "dropped": 0},
            "extra": dict(extra or {}),
            "frames_per_folder": self.frames_per_folder,
            "streams": list(self.streams),
        }
        self._lock = threading.Lock()
        self._next_index = 0
        self._written = 0
        self._made_dirs: set[int] = set()
        self._closed = False
        self._index_error: OSError | None = None
        self._last_manifest = 0.0
        try:
            self._write_manifest()
            self._csv = open(self.path / INDEX_NAME, "x", encoding="utf-8", newline="")
        except OSError as exc:
            raise SessionError(f"cannot write the session {self.path}: {exc.strerror or exc}") from None
        self._csv.write(",".join(BASE_COLUMNS + self.streams) + "\n")
        self._csv.flush()

    # ------------------------------------------------------------------ folder
    @staticmethod
    def _claim_folder(root: Path, camera: PinholeCamera, resume: bool) -> Path:
        if root.exists() and not root.is_dir():
            raise SessionExistsError(f"{root} exists and is not a folder; refusing to overwrite it")
        existing = root.is_dir() and is_session(root)
        if root.is_dir() and not existing and any(root.iterdir()):
            raise SessionExistsError(f"{root} is not empty and not a session; refusing to write into it")
        if existing and not resume:
            raise SessionExistsError(
                f"{root} already holds a session; refusing to overwrite it (choose a new folder, "
                "or resume to add a new part under parts/)"
            )
        target = root
        if existing:
            try:
                first = json.loads((root / MANIFEST_NAME).read_text(encoding="utf-8"))
                old_camera = PinholeCamera.from_dict(first["camera"])
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise SessionError(f"{root / MANIFEST_NAME}: cannot resume, manifest unreadable: {exc}") from None
            if old_camera != camera:
                raise SessionError(
                    f"{root}: cannot resume with a different camera ({camera} vs the session's {old_camera})"
                )
            parts = root / PARTS_DIR
            numbers = [int(p.name) for p in parts.iterdir() if p.name.isdigit()] if parts.is_dir() else []
            target = parts / f"{max(numbers, default=0) + 1:03d}"
        try:
            target.mkdir(parents=True, exist_ok=target == root)
        except FileExistsError:
            raise SessionExistsError(f"{target} appeared while claiming it; refusing to overwrite") from None
        except OSError as exc:
            raise SessionError(f"cannot create the session folder {target}: {exc.strerror or exc}") from None
        if not os.access(target, os.W_OK | os.X_OK):
            raise SessionError(f"the session folder {target} is not writable")
        return target

    def _write_manifest(self) -> None:
        write_json_atomic(self.path / MANIFEST_NAME, self.manifest)

    # ------------------------------------------------------------------ frames
    def reserve_index(self) -> int:
        """The next frame index (for callers that number frames before writing them in parallel)."""
        with self._lock:
            index = self._next_index
            self._next_index += 1
            return index

    def relative_paths(self, index: int) -> dict[str, str]:
        folder = f"{FRAMES_DIR}/{index // self.frames_per_folder * self.frames_per_folder:06d}"
        names = {"rgb": f"{folder}/{index:06d}.jpg", "depth": f"{folder}/{index:06d}.npy"}
        names.update({s: f"{folder}/{index:06d}{STREAM_SUFFIXES[s]}" for s in self.streams})
        return names

    def write_frame(
        self,
        rgb_bgr: np.ndarray,
        depth: np.ndarray,
        timestamp_s: float,
        *,
        index: int | None = None,
        streams: Mapping[str, np.ndarray] | None = None,
    ) -> int:
        """Write one frame; returns its index.

        Args:
            rgb_bgr: ``(H, W, 3)`` uint8, BGR as OpenCV, registered onto the depth grid.
            depth: ``(H, W)`` uint16 millimetres or float32 metres (as ``depth_unit``), 0 = invalid.
            timestamp_s: seconds; device clock when there is one, else host clock.
            index: a number from :meth:`reserve_index`; the next one when omitted.
            streams: arrays for the writer's extra ``streams`` (colour ``(1080, 1920, 3)`` uint8,
                bigdepth ``(h, w)`` float32 metres).

        Raises:
            ValueError: wrong shape or dtype. SessionError: closed writer. OSError: disk full and
                other write failures (the files of earlier frames are untouched).
        """
        if self._closed:
            raise SessionError(f"{self.path}: the writer is closed")
        height, width = self.camera.height, self.camera.width
        if rgb_bgr.shape != (height, width, 3) or rgb_bgr.dtype != np.uint8:
            raise ValueError(f"rgb must be ({height}, {width}, 3) uint8, got {rgb_bgr.shape} {rgb_bgr.dtype}")
        want = np.uint16 if self.depth_unit == "uint16_mm" else np.float32
        if depth.shape != (height, width) or depth.dtype != want:
            raise ValueError(f"depth must be ({height}, {width}) {np.dtype(want)}, got {depth.shape} {depth.dtype}")
        if not math.isfinite(timestamp_s):
            raise ValueError(f"timestamp must be finite, got {timestamp_s!r}")
        streams = dict(streams or {})
        missing = set(self.streams) - set(streams)
        if missing:
            raise ValueError(f"missing stream arrays {sorted(missing)}")
        if index is None:
            index = self.reserve_index()
        names = self.relative_paths(index)
        self.ensure_folder(index)
        # The heavy part runs outside the lock: several writer threads overlap here.
        _write_atomic(self.path / names["rgb"], encode_jpg(rgb_bgr, self.jpeg_quality), self.fsync)
        _write_atomic(self.path / names["depth"], encode_npy(depth), self.fsync)
        for stream in self.streams:
            array = streams[stream]
            data = encode_jpg(array, self.jpeg_quality) if names[stream].endswith(".jpg") else encode_npy(array)
            _write_atomic(self.path / names[stream], data, self.fsync)
        self.append_row(index, timestamp_s, names)
        return index

    def append_row(self, index: int, timestamp_s: float, names: Mapping[str, str]) -> None:
        """Append a frame's row once its files (``names``, from :meth:`relative_paths`) are in place.

        For writers that put the files there themselves (the importer hard-links them).
        """
        row = [str(index), repr(float(timestamp_s)), names["rgb"], names["depth"]] + [names[s] for s in self.streams]
        with self._lock:
            if self._index_error is not None:
                raise OSError(f"{self.path / INDEX_NAME}: not appending after an earlier failure: {self._index_error}")
            if self.manifest["start_time"] is None:
                self.manifest["start_time"] = utc_now_iso()
            try:
                self._csv.write(",".join(row) + "\n")
                self._csv.flush()
            except OSError as exc:
                # The row may be torn now; appending more would glue the next row onto it.
                self._index_error = exc
                raise
            self._written += 1
            self.manifest["frame_count"] = self._written
            now = _monotonic()
            if now - self._last_manifest >= self.manifest_every_s:
                self._last_manifest = now
                self._write_manifest()

    def ensure_folder(self, index: int) -> None:
        """Create the ``frames/NNNNNN/`` sub-folder frame ``index`` goes into."""
        folder = index // self.frames_per_folder
        if folder in self._made_dirs:
            return
        (self.path / FRAMES_DIR / f"{folder * self.frames_per_folder:06d}").mkdir(parents=True, exist_ok=True)
        self._made_dirs.add(folder)

    @property
    def frame_count(self) -> int:
        return self._written

    def update_counters(self, counters: Mapping[str, int]) -> None:
        """Live counters (offered / written / dropped) for the next manifest rewrite."""
        with self._lock:
            self.manifest["counters"] = {k: int(v) for k, v in counters.items()}

    def close(self, clean: bool = True, counters: dict | None = None) -> None:
        """Finish the session: final manifest with ``frame_count``, ``ended_cleanly`` and counters.

        ``counters`` defaults to ``offered = written = frame_count, dropped = 0``.
        """
        if self._closed:
            return
        self._closed = True
        with self._lock:
            try:
                self._csv.close()
            except OSError as exc:
                log.error("%s: closing %s failed: %s", self.path, INDEX_NAME, exc)
                clean = False
            if counters is None:
                counters = {"offered": self._written, "written": self._written, "dropped": 0}
            self.manifest["counters"] = {k: int(v) for k, v in counters.items()}
            self.manifest["frame_count"] = self._written
            self.manifest["ended_cleanly"] = bool(clean)
            self.manifest["end_time"] = utc_now_iso()
            if self.manifest["start_time"] is None:
                self.manifest["start_time"] = self.manifest["end_time"]
            self._write_manifest()

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close(clean=exc_type is None)
        except OSError as close_exc:
            if exc_type is None:
                raise SessionError(f"{self.path}: could not write the final manifest: {close_exc}") from None
            log.error("%s: could not write the final manifest: %s", self.path, close_exc)


def _monotonic() -> float:
    import time

    return time.monotonic()


# ---------------------------------------------------------------------------- reader
@dataclass(frozen=True)
class Frame:
    """One frame as :meth:`Session.frames` yields it."""

    position: int  #: 0-based row of the session
    index: int  #: frame index (unique, increasing; may have gaps)
    timestamp_s: float
    rgb: np.ndarray  #: (H, W, 3) uint8 BGR
    depth: np.ndarray  #: (H, W) float32 metres, 0 where invalid


class _NameTable:
    """The file names of every frame of one part as ``frames.csv`` writes them: per stream column
    one UTF-8 blob and ``(F + 1,)`` int64 offsets (a long session's 45780 rows as a few arrays, not
    45780 dicts of strings). ``table[i]`` is row ``i``'s ``{column: name}``.

    Args:
        columns: the stream columns (``rgb``, ``depth``, ...); values: per column, the names in row order.
    """

    def __init__(self, columns: Sequence[str], values: Sequence[Sequence[str]]):
        self.columns = tuple(columns)
        self._blobs: list[bytes] = []
        self._offsets: list[np.ndarray] = []
        self._count = len(values[0]) if values else 0
        for names in values:
            encoded = [name.encode("utf-8", "surrogatepass") for name in names]
            offsets = np.zeros(len(encoded) + 1, dtype=np.int64)
            np.cumsum(np.fromiter(map(len, encoded), dtype=np.int64, count=len(encoded)), out=offsets[1:])
            self._blobs.append(b"".join(encoded))
            self._offsets.append(offsets)

    def __len__(self) -> int:
        return self._count

    def __getitem__(self, row: int) -> dict[str, str]:
        return {column: blob[offsets[row]:offsets[row + 1]].decode("utf-8", "surrogatepass")
                for column, blob, offsets in zip(self.columns, self._blobs, self._offsets)}


class _ByPart(collections.abc.Sequence):
    """Per-position values of a session made of parts: ``parts[k]`` (a sequence over that part's
    frames, or one value for all of them) from position ``starts[k]`` on."""

    def __init__(self, parts: list[Any], counts: list[int], constant: bool = False):
        self._parts, self._constant = parts, constant
        self._starts = np.concatenate(([0], np.cumsum(counts, dtype=np.int64)))

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getitem__(self, position: int) -> Any:
        position = int(position)
        if not 0 <= position < len(self):
            raise IndexError(position)
        k = int(np.searchsorted(self._starts, position, side="right")) - 1
        return self._parts[k] if self._constant else self._parts[k][position - int(self._starts[k])]


@dataclass(frozen=True)
class _Part:
    folder: Path
    manifest: dict
    indices: np.ndarray
    timestamps: np.ndarray
    files: _NameTable
    rows: np.ndarray  #: (F,) int64 each frame's line number in frames.csv
    problems: list[str]


def _is_number(value: Any) -> bool:
    """A JSON number (int or float), not a boolean and not a string holding digits."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _read_manifest(folder: Path) -> dict:
    path = folder / MANIFEST_NAME
    try:
        text = read_regular_file(path).decode("utf-8")
    except FileNotFoundError:
        raise SessionError(f"{path} does not exist: {folder} is not a session folder") from None
    except OSError as exc:
        raise SessionError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise SessionError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); not a session manifest") from None
    try:
        manifest = json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError; 5000-digit integers; arrays nested too deep
        raise SessionError(f"{path}: not valid JSON ({str(exc)[:200]})") from None
    if not isinstance(manifest, dict):
        raise SessionError(f"{path}: the manifest must be a JSON object")
    missing = [k for k in ("format_version", "camera", "depth_unit", "nominal_rate_hz") if k not in manifest]
    if missing:
        raise SessionError(f"{path}: manifest lacks {missing}")
    version = manifest["format_version"]
    if not (type(version) is int and version == FORMAT_VERSION):
        raise SessionError(f"{path}: format_version {version!r} is not supported (this reader knows {FORMAT_VERSION})")
    if not (isinstance(manifest["depth_unit"], str) and manifest["depth_unit"] in DEPTH_UNITS):
        raise SessionError(f"{path}: depth_unit {manifest['depth_unit']!r} is not one of {DEPTH_UNITS}")
    rate = manifest["nominal_rate_hz"]
    if not (_is_number(rate) and math.isfinite(rate) and 0 < rate <= MAX_RATE_HZ):
        raise SessionError(f"{path}: nominal_rate_hz must be a number in (0, {MAX_RATE_HZ:g}] Hz, got {rate!r}")
    if not isinstance(manifest["camera"], dict):
        raise SessionError(f"{path}: camera must be an object of intrinsics, got {manifest['camera']!r}")
    try:
        PinholeCamera.from_dict(manifest["camera"])
    except (TypeError, ValueError) as exc:
        raise SessionError(f"{path}: camera: {exc}") from None
    for key, default in (("frame_count", None), ("ended_cleanly", False), ("counters", {}), ("extra", {}),
                         ("device", {}), ("start_time", None), ("software_version", None)):
        manifest.setdefault(key, default)
    _check_manifest_types(path, manifest)
    return manifest


def _check_manifest_types(path: Path, manifest: dict) -> None:
    """Refuse optional keys whose type is not the documented one (``"no"`` is not ``false``)."""
    def refuse(key: str, want: str) -> None:
        raise SessionError(f"{path}: {key} must be {want}, got {manifest[key]!r}")

    count = manifest["frame_count"]
    if count is not None and not (type(count) is int and count >= 0):
        refuse("frame_count", "a non-negative integer")
    if not isinstance(manifest["ended_cleanly"], bool):
        refuse("ended_cleanly", "true or false")
    counters = manifest["counters"]
    if not (isinstance(counters, dict) and all(type(v) is int and v >= 0 for v in counters.values())):
        refuse("counters", "an object of non-negative integers")
    for key in ("extra", "device"):
        if not isinstance(manifest[key], dict):
            refuse(key, "an object")
    for key in ("start_time", "end_time", "software_version", "stop_reason"):
        if manifest.get(key) is not None and not isinstance(manifest[key], str):
            refuse(key, "text or null")
    if manifest.get("start_time") is not None and _parse_iso(manifest["start_time"]) is None:
        refuse("start_time", "an ISO 8601 time")
    per_folder = manifest.get("frames_per_folder")
    if per_folder is not None and not (type(per_folder) is int and per_folder >= 1):
        refuse("frames_per_folder", "a positive integer")
    streams = manifest.get("streams")
    if streams is not None and not (isinstance(streams, list) and all(isinstance(s, str) and s in STREAM_SUFFIXES for s in streams)):
        refuse("streams", f"a list of names from {sorted(STREAM_SUFFIXES)}")


def _read_index(folder: Path) -> tuple[list[int], list[float], tuple[list[str], list[list[str]]], list[int], list[str]]:
    """Rows of ``frames.csv``: every complete, well-formed row; problems in words for the rest.

    Returns indices, timestamps, the files of the rows (the stream columns and per column the
    paths as written, in row order), each row's line number in ``frames.csv`` (for messages) and
    the problems.
    """
    path = folder / INDEX_NAME
    try:
        raw = read_regular_file(path)
    except FileNotFoundError:
        raise SessionError(f"{path} does not exist") from None
    except OSError as exc:
        raise SessionError(f"cannot read {path}: {exc.strerror or exc}") from None
    text = raw.decode("utf-8", errors="replace")
    lines = text.split("\n")
    problems: list[str] = []
    if lines and lines[-1] != "":
        # No newline after the last row: the writer was cut off while appending it.
        problems.append(f"{path}: last line incomplete (recording cut off mid-write), ignored: {lines[-1][:80]!r}")
    lines = lines[:-1]
    if not lines:
        raise SessionError(f"{path}: no header line")
    try:
        header = next(csv.reader([lines[0]]), [])
    except csv.Error as exc:
        raise SessionError(f"{path}: header line unreadable ({exc}): {lines[0][:80]!r}") from None
    if tuple(header[:4]) != BASE_COLUMNS:
        raise SessionError(f"{path}: header must start with {','.join(BASE_COLUMNS)}, got {lines[0][:80]!r}")
    unknown = [c for c in header[4:] if c not in STREAM_SUFFIXES] + [c for c in header if header.count(c) > 1]
    if unknown:
        raise SessionError(f"{path}: header has unknown or repeated columns {sorted(set(unknown))}; "
                           f"known streams are {sorted(STREAM_SUFFIXES)}")
    indices, stamps, rows = [], [], []
    columns: list[list[str]] = [[] for _ in header[2:]]
    seen: set[int] = set()
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            # A carriage return or NUL inside a row is csv.Error; that row alone is refused.
            fields = next(csv.reader([line]), [])
            if len(fields) != len(header):
                raise ValueError(f"{len(fields)} fields, expected {len(header)}")
            if len(fields[0]) > 18:
                raise ValueError("index has more than 18 digits")
            index = int(fields[0])
            stamp = float(fields[1])
            if index < 0 or not math.isfinite(stamp):
                raise ValueError("negative index or non-finite timestamp")
        except (ValueError, csv.Error) as exc:
            problems.append(f"{path}:{number}: malformed row ignored ({exc}): {line[:80]!r}")
            continue
        if index in seen:
            problems.append(f"{path}:{number}: frame {index} listed twice, the second row ignored")
            continue
        seen.add(index)
        indices.append(index)
        stamps.append(stamp)
        for column, name in zip(columns, fields[2:]):
            column.append(name)
        rows.append(number)
    return indices, stamps, (header[2:], columns), rows, problems


def _load_part(folder: Path) -> _Part:
    manifest = _read_manifest(folder)
    indices, stamps, (streams, columns), rows, problems = _read_index(folder)
    order = np.argsort(np.asarray(indices, dtype=np.int64), kind="stable")
    if order.size and not bool((order == np.arange(order.size)).all()):
        columns = [[column[i] for i in order] for column in columns]
    count = manifest.get("frame_count")
    if manifest.get("ended_cleanly") and isinstance(count, int) and count != len(indices):
        problems.append(f"{folder / MANIFEST_NAME}: frame_count {count} but {folder / INDEX_NAME} lists {len(indices)} frames")
    return _Part(
        folder=folder,
        manifest=manifest,
        indices=np.asarray(indices, dtype=np.int64)[order],
        timestamps=np.asarray(stamps, dtype=np.float64)[order],
        files=_NameTable(streams, columns),
        rows=np.asarray(rows, dtype=np.int64)[order],
        problems=problems,
    )


def _outside_reason(name: str) -> str | None:
    """Why a path written in ``frames.csv`` is refused without looking at the disk, or None.

    One wording for every lexical refusal, decided from the text alone, so the message cannot tell
    whether the target exists.
    """
    posix, windows = PurePosixPath(name), PureWindowsPath(name)
    if (not name or "\x00" in name or posix.is_absolute() or windows.drive or windows.root
            or ".." in posix.parts or ".." in windows.parts):
        return "is not a relative path inside the session folder (absolute, '..' or empty); refused"
    return None


def _inside(root: str, path: str) -> bool:
    try:
        return os.path.commonpath([root, path]) == root
    except ValueError:
        return False


class Session:
    """A recorded session: frames in order, random access, batched depth for tensors.

    Attributes:
        path: the session folder.
        manifest: the (first part's) manifest, as read.
        camera: intrinsics of the registered frame.
        nominal_rate_hz: the device's nominal rate.
        timestamps: ``(F,)`` float64 seconds, one per position.
        frame_indices: ``(F,)`` int64 frame indices (unique, increasing; gaps where frames are lost).
        problems: what the reader skipped (partial last row, malformed rows), in words.
        parts: the folders read, main folder first.
    """

    def __init__(self, path: Path, parts: list[_Part]):
        self.path = path
        first = parts[0]
        self.manifest = first.manifest
        self.camera = PinholeCamera.from_dict(first.manifest["camera"])
        self.nominal_rate_hz = float(first.manifest["nominal_rate_hz"])
        self.depth_unit = first.manifest["depth_unit"]
        self.parts = [p.folder for p in parts]
        self.problems = [msg for p in parts for msg in p.problems]
        indices, stamps = [], []
        index_offset = 0
        start0 = _parse_iso(first.manifest.get("start_time"))
        t0 = first.timestamps[0] if len(first.timestamps) else 0.0
        for number, part in enumerate(parts):
            camera = PinholeCamera.from_dict(part.manifest["camera"])
            if camera != self.camera:
                raise SessionError(f"{part.folder / MANIFEST_NAME}: camera differs from the session's first part")
            shift = 0.0
            if number > 0 and len(part.timestamps):
                start = _parse_iso(part.manifest.get("start_time"))
                after = stamps[-1][-1] if stamps and len(stamps[-1]) else t0
                wall = (start - start0) if (start is not None and start0 is not None) else None
                target = t0 + wall if wall is not None else after + 1.0 / self.nominal_rate_hz
                shift = max(target, after + 1e-6) - part.timestamps[0]
            indices.append(part.indices + index_offset)
            stamps.append(part.timestamps + shift)
            if len(part.indices):
                index_offset += int(part.indices[-1]) + 1
        # per position, through the parts (no per-frame Python objects): names, frames.csv line,
        # folder and depth unit
        counts = [len(part.files) for part in parts]
        self._files = _ByPart([part.files for part in parts], counts)
        self._rows = np.concatenate([part.rows for part in parts]) if parts else np.zeros(0, np.int64)
        self._folders = _ByPart([part.folder for part in parts], counts, constant=True)
        self._units = _ByPart([part.manifest["depth_unit"] for part in parts], counts, constant=True)
        self.frame_indices = np.concatenate(indices) if indices else np.zeros(0, np.int64)
        self.timestamps = np.concatenate(stamps) if stamps else np.zeros(0, np.float64)
        self._shape = (self.camera.height, self.camera.width)
        self._real_folders: dict[Path, str] = {}  # part folder -> its realpath (see _open_confined)
        self._npy_headers: dict[tuple[bytes, str], tuple[int, np.dtype] | bool] = {}  # see _npy_layout

    @classmethod
    def open(cls, path: str | Path) -> "Session":
        """Open a session folder (and its parts).

        Raises:
            SessionError: missing or unreadable manifest / index, naming the file.
        """
        path = Path(path)
        if not path.is_dir():
            raise SessionError(f"{path} is not a folder")
        parts = [_load_part(path)]
        parts_dir = path / PARTS_DIR
        refused = []
        if parts_dir.is_dir():
            root = os.path.realpath(path)
            for folder in sorted((p for p in parts_dir.iterdir() if p.name.isdigit() and len(p.name) < 10 and p.is_dir()),
                                 key=lambda p: int(p.name)):
                if not _inside(root, os.path.realpath(folder)):
                    refused.append(f"{folder}: resolves outside the session folder (symlink); part refused")
                    continue
                parts.append(_load_part(folder))
        session = cls(path, parts)
        session.problems = refused + session.problems
        for message in session.problems:
            log.warning("%s", message)
        return session

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self._files)

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r}, frames={len(self)}, camera={self.camera.width}x{self.camera.height})"

    def _position(self, i: int) -> int:
        position = int(i)
        if position < 0:
            position += len(self)
        if not 0 <= position < len(self):
            raise IndexError(f"position {i} outside the session's {len(self)} frames")
        return position

    def file(self, i: int, stream: str = "rgb") -> Path:
        """Path of a frame's file (``stream``: rgb, depth, or an extra stream), confined to the session.

        Raises:
            KeyError: no such stream.
            FrameError: the path ``frames.csv`` gives is absolute, climbs out with ``..`` or is a
                symlink that resolves outside the session folder (the message names the row and
                is the same whether or not the target exists).
        """
        position = self._position(i)
        names = self._files[position]
        if stream not in names:
            raise KeyError(f"{self.path}: the session has no stream {stream!r}; it has {sorted(names)}")
        folder, name = self._folders[position], names[stream]
        reason = _outside_reason(name)
        if reason is None and not _inside(os.path.realpath(folder), os.path.realpath(folder / name)):
            reason = _OUTSIDE_SYMLINK
        if reason is not None:
            raise self._refused(position, stream, reason)
        return folder / name

    def _refused(self, position: int, stream: str, reason: str) -> FrameError:
        name = self._files[position][stream]
        return FrameError(int(self.frame_indices[position]), self._folders[position] / INDEX_NAME,
                          f"row {self._rows[position]}: {stream} path {name[:200]!r} {reason}")

    def _open_confined(self, position: int, stream: str) -> tuple[int, Path]:
        """An open descriptor of a frame's file and its path, confined as :meth:`file` confines.

        The check runs on the file actually opened (``/proc/self/fd`` names it, one syscall instead
        of :func:`os.path.realpath`'s ``lstat`` per path component), so no symlink can be swapped in
        between check and open. Where ``/proc`` is missing, :meth:`file` checks first.

        Raises:
            FrameError: refused path (same message as :meth:`file`), missing or unreadable file.
        """
        names = self._files[position]
        if stream not in names:
            raise KeyError(f"{self.path}: the session has no stream {stream!r}; it has {sorted(names)}")
        folder, name = self._folders[position], names[stream]
        reason = _outside_reason(name)
        if reason is not None:
            raise self._refused(position, stream, reason)
        path = folder / name if _PROC_FD else self.file(position, stream)
        index = int(self.frame_indices[position])
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        except FileNotFoundError:
            self.file(position, stream)  # a dangling symlink out of the session: the refusal, not "missing"
            raise FrameError(index, path, "file missing") from None
        except OSError as exc:
            self.file(position, stream)
            raise FrameError(index, path, f"unreadable: {exc.strerror or exc}") from None
        if _PROC_FD:
            root = self._real_folders.get(folder)
            if root is None:
                root = self._real_folders[folder] = os.path.realpath(folder)
            try:
                opened = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                opened = os.path.realpath(path)
            if not _inside(root, opened):
                os.close(fd)
                raise self._refused(position, stream, _OUTSIDE_SYMLINK)
        return fd, path

    def _regular_file(self, position: int, stream: str) -> Path:
        """:meth:`file`, and refuse what is missing or not a regular file before anything opens it."""
        path = self.file(position, stream)
        index = int(self.frame_indices[position])
        try:
            mode = os.stat(path).st_mode
        except FileNotFoundError:
            raise FrameError(index, path, "file missing") from None
        except OSError as exc:
            raise FrameError(index, path, f"unreadable: {exc.strerror or exc}") from None
        if not stat.S_ISREG(mode):
            raise FrameError(index, path, "not a regular file (a named pipe, device or folder); refused")
        return path

    @property
    def streams(self) -> list[str]:
        return sorted(self._files[0]) if self._files else ["depth", "rgb"]

    def rgb(self, i: int) -> np.ndarray:
        """``(H, W, 3)`` uint8 BGR registered colour of position ``i``.

        Raises:
            FrameError: missing or undecodable file, or not the camera's size.
        """
        return self._image(i, "rgb", self._shape)

    def color(self, i: int) -> np.ndarray:
        """Full-resolution colour ``(1080, 1920, 3)`` uint8 BGR (sessions recorded with ``--keep-color``)."""
        return self._image(i, "color", None)

    def _image(self, i: int, stream: str, shape: tuple[int, int] | None) -> np.ndarray:
        import cv2

        position = self._position(i)
        path = self._regular_file(position, stream)
        index = int(self.frame_indices[position])
        try:
            data = np.frombuffer(read_regular_file(path), dtype=np.uint8)
        except FileNotFoundError:
            raise FrameError(index, path, "file missing") from None
        except OSError as exc:
            raise FrameError(index, path, f"unreadable: {exc.strerror or exc}") from None
        try:
            image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        except cv2.error:  # OpenCV's own failures on damaged data
            image = None
        if image is None:
            raise FrameError(index, path, "not a decodable image (corrupt or truncated JPG)")
        if shape is not None and image.shape[:2] != shape:
            raise FrameError(index, path, f"image is {image.shape[1]}x{image.shape[0]}, the camera is {shape[1]}x{shape[0]}")
        return image

    def _depth_array(self, position: int, mmap: bool, stream: str = "depth") -> np.ndarray:
        path = self._regular_file(position, stream)
        index = int(self.frame_indices[position])
        # Always map first: only the header is parsed before the shape and dtype are checked, so a
        # header declaring a huge array costs nothing. A damaged header fails in numpy's header
        # parser (ast/tokenize: SyntaxError, tokenize.TokenError) as well as with ValueError.
        try:
            array = np.load(path, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise FrameError(index, path, "file missing") from None
        except (ValueError, OSError, EOFError, SyntaxError, tokenize.TokenError, OverflowError, TypeError,
                MemoryError) as exc:
            raise FrameError(index, path, f"not a readable .npy file (truncated or corrupt): {str(exc)[:200]}") from None
        if stream == "depth":
            want = np.uint16 if self._units[position] == "uint16_mm" else np.float32
            if array.shape != self._shape:
                raise FrameError(index, path, f"depth is {array.shape}, the camera is {self._shape}")
            if array.dtype != want:
                raise FrameError(index, path, f"depth is {array.dtype}, the manifest says {self._units[position]}")
        elif array.ndim != 2 or array.dtype.kind not in "fiu":
            raise FrameError(index, path, f"{stream} must be a 2-D numeric array, got {array.shape} {array.dtype}")
        if mmap:
            return array
        try:
            return np.array(array)
        except OSError as exc:
            raise FrameError(index, path, f"unreadable: {exc.strerror or exc}") from None

    def _depth_rows(self, position: int, lo: int, hi: int) -> np.ndarray:
        """Rows ``lo:hi`` of a frame's depth array as stored (uint16 mm / float32 m), ``(hi - lo, W)``.

        One ``pread`` of just those rows (a hand covers a band of the image): cheaper than a memory
        map or a whole-file ``np.load`` per frame. The ``.npy`` header is parsed once per distinct
        header text (a session's frames share one) and checked against the camera's shape and the
        manifest's unit; a file too short for its header (truncated) is refused. Headers this fast
        path does not take (Fortran order, other versions, damaged ones) go through
        :meth:`_depth_array`, which gives the same errors as :meth:`depth`.
        """
        fd, path = self._open_confined(position, "depth")
        index = int(self.frame_indices[position])
        try:
            info = os.fstat(fd)
            if not stat.S_ISREG(info.st_mode):
                raise FrameError(index, path, "not a regular file (a named pipe, device or folder); refused")
            layout = self._npy_layout(os.pread(fd, _NPY_PREFIX, 0), position)
            if layout is None:
                return self._depth_array(position, mmap=True)[lo:hi]
            offset, dtype = layout
            width = self._shape[1]
            if info.st_size < offset + self._shape[0] * width * dtype.itemsize:
                raise FrameError(index, path, "not a readable .npy file (truncated or corrupt): "
                                 f"{info.st_size} bytes, the header needs {offset + self._shape[0] * width * dtype.itemsize}")
            start = offset + lo * width * dtype.itemsize
            count = (hi - lo) * width * dtype.itemsize
            data = os.pread(fd, count, start)
            if len(data) != count:  # shrunk since fstat
                raise FrameError(index, path, "not a readable .npy file (truncated or corrupt): short read")
            return np.frombuffer(data, dtype=dtype).reshape(hi - lo, width)
        except OSError as exc:
            raise FrameError(index, path, f"unreadable: {exc.strerror or exc}") from None
        finally:
            os.close(fd)

    def _npy_layout(self, prefix: bytes, position: int) -> tuple[int, np.dtype] | None:
        """(data offset, dtype) of a C-order ``.npy`` v1/v2 header that matches this session's depth,
        or None where the header is not one the fast path takes (:meth:`_depth_array` decides)."""
        if prefix[:6] != b"\x93NUMPY" or len(prefix) < 12 or prefix[6] not in (1, 2):
            return None
        size_bytes = 2 if prefix[6] == 1 else 4
        length = int.from_bytes(prefix[8:8 + size_bytes], "little")
        offset = 8 + size_bytes + length
        if offset > len(prefix):
            return None
        header = prefix[8 + size_bytes:offset]
        key = (header, self._units[position])
        cached = self._npy_headers.get(key)
        if cached is None:
            try:
                fields = np.lib.format.read_array_header_1_0(io.BytesIO(prefix[8:])) if prefix[6] == 1 else \
                    np.lib.format.read_array_header_2_0(io.BytesIO(prefix[8:]))
            except (ValueError, SyntaxError, tokenize.TokenError, OverflowError, TypeError, MemoryError):
                return None
            shape, fortran, dtype = fields
            want = np.uint16 if self._units[position] == "uint16_mm" else np.float32
            ok = tuple(shape) == self._shape and not fortran and dtype == np.dtype(want)
            cached = (offset, dtype) if ok else False
            if len(self._npy_headers) < 64:
                self._npy_headers[key] = cached
        return cached or None

    def _to_metres(self, array: np.ndarray, position: int) -> np.ndarray:
        return depth_to_metres(array, self._units[position])

    def depth(self, i: int) -> np.ndarray:
        """``(H, W)`` float32 depth in metres of position ``i``, 0 where invalid.

        Raises:
            FrameError: missing, truncated or wrongly shaped ``.npy``.
        """
        position = self._position(i)
        try:
            return self._to_metres(self._depth_array(position, mmap=False), position)
        except FrameError:
            raise
        except (ValueError, OSError, EOFError) as exc:
            raise FrameError(int(self.frame_indices[position]), self.file(position, "depth"), str(exc)) from None

    def bigdepth(self, i: int) -> np.ndarray:
        """Depth mapped onto the full colour frame, float32 metres (``--keep-color`` sessions)."""
        position = self._position(i)
        array = self._depth_array(position, mmap=False, stream="bigdepth")
        metres = np.array(array, dtype=np.float32)
        metres[~(np.isfinite(metres) & (metres > 0))] = 0.0
        return metres

    def frame(self, i: int) -> Frame:
        position = self._position(i)
        return Frame(position, int(self.frame_indices[position]), float(self.timestamps[position]),
                     self.rgb(position), self.depth(position))

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        """Frames in order; a damaged frame raises :class:`FrameError` when reached."""
        for position in range(start, len(self) if stop is None else min(stop, len(self))):
            yield self.frame(position)

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    # ------------------------------------------------------------------ batches
    def depth_batch(self, positions: Sequence[int] | np.ndarray | torch.Tensor) -> torch.Tensor:
        """``(B, H, W)`` float32 depth in metres (0 invalid) of the given positions.

        Raises:
            FrameError: the first unreadable frame.
        """
        import torch  # here, not at the top: `tensorpipe check` and the recorder never need it

        positions = _as_positions(positions)
        out = np.empty((len(positions), *self._shape), dtype=np.float32)
        for row, position in enumerate(positions):
            out[row] = self.depth(int(position))
        return torch.from_numpy(out)

    def depth_windows(
        self, positions: Sequence[int] | np.ndarray | torch.Tensor, uv: np.ndarray | torch.Tensor, size: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Square depth windows around pixels; of each file only the rows the windows span are read.

        The window of pixel ``(u, v)`` covers columns ``round(u) - size // 2 + [0, size)`` and rows
        ``round(v) - size // 2 + [0, size)`` (centred for odd ``size``).

        Args:
            positions: ``(B,)`` session positions.
            uv: ``(B, K, 2)`` pixel coordinates (column, row) in the registered frame; NaN = none.
            size: window side ``S`` in pixels.

        Returns:
            windows: ``(B, K, S, S)`` float32 metres; 0 outside the image, for NaN pixels, invalid
                depth and unreadable frames. On ``uv``'s device when it is a tensor.
            frame_ok: ``(B,)`` bool, False where the frame's depth file could not be read.
        """
        import torch

        positions = _as_positions(positions)
        out_device = uv.device if isinstance(uv, torch.Tensor) else torch.device("cpu")
        uv_np = uv.detach().cpu().double().numpy() if isinstance(uv, torch.Tensor) else np.asarray(uv, dtype=np.float64)
        if uv_np.ndim != 3 or uv_np.shape[-1] != 2 or uv_np.shape[0] != len(positions):
            raise ValueError(f"uv must have shape (B={len(positions)}, K, 2), got {tuple(uv_np.shape)}")
        size = int(size)
        if size < 1:
            raise ValueError(f"window size must be >= 1, got {size}")
        batch, keypoints = uv_np.shape[:2]
        height, width = self._shape
        finite = np.isfinite(uv_np).all(axis=-1)  # (B, K)
        corner = np.where(finite[..., None], np.rint(np.nan_to_num(uv_np)), 0).astype(np.int64) - size // 2
        offsets = np.arange(size)
        cols = corner[..., 0, None, None] + offsets[None, None, None, :]  # (B, K, 1, S)
        rows = corner[..., 1, None, None] + offsets[None, None, :, None]  # (B, K, S, 1)
        inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height) & finite[..., None, None]
        rows_c = np.broadcast_to(np.clip(rows, 0, height - 1), inside.shape)
        cols_c = np.broadcast_to(np.clip(cols, 0, width - 1), inside.shape)
        windows = np.zeros((batch, keypoints, size, size), dtype=np.float32)
        frame_ok = np.zeros(batch, dtype=bool)
        # each frame's rows from the top of its highest window to the bottom of its lowest (one read)
        used = inside.any(axis=(-1, -2))  # (B, K) windows with any pixel in the image
        first = np.where(used, rows_c[..., 0, 0], height).min(axis=1)  # (B,)
        last = np.where(used, rows_c[..., -1, 0], -1).max(axis=1)
        first = np.where(last >= 0, first, 0)
        last = np.where(last >= 0, last, 0)
        # rows within each frame's band; windows wholly outside the image may fall outside it (zeroed below)
        band_rows = np.clip(rows_c - first[:, None, None, None], 0, (last - first)[:, None, None, None])
        for row, position in enumerate(positions):
            position = self._position(int(position))
            lo, hi = int(first[row]), int(last[row]) + 1
            try:
                band = self._depth_rows(position, lo, hi)
                picked = band[band_rows[row], cols_c[row]]
            except FrameError as exc:
                log.warning("%s", exc)
                continue
            windows[row] = self._to_metres(picked, position)
            frame_ok[row] = True
        windows[~inside] = 0.0
        return torch.from_numpy(windows).to(out_device), torch.from_numpy(frame_ok).to(out_device)


def _as_positions(positions: Sequence[int] | np.ndarray | torch.Tensor) -> np.ndarray:
    import torch

    if isinstance(positions, torch.Tensor):
        positions = positions.detach().cpu().numpy()
    array = np.asarray(positions)
    if array.ndim != 1:
        raise ValueError(f"positions must be a 1-D sequence, got shape {array.shape}")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"positions must be integers, got {array.dtype}")
    return array.astype(np.int64)
