"""Per-frame working arrays of one ``tensorpipe process`` run on disk, read and written a block at a time.

A long session's per-frame arrays (the 2D keypoints, their gap-filled copy, the joint depths, the
lifting's joints, masks, sources and sigmas) are the ones that grow with its length. With
``keep_arrays=False`` the pipeline keeps them in ``.npy`` files of a :class:`WorkSpool` (a folder
inside the output's staging folder, removed with it on success and on error) instead of in
memory: each stage writes its blocks of frames into a :class:`DiskRows` and the next one reads
them back a block at a time.

Every access maps the file (``numpy.lib.format.open_memmap``), copies the rows asked for in or
out and unmaps it again, so the resident memory of a block is only that block's pages, never the
file's: the process's peak RSS stays the same whatever the session's length. The numbers are the
ones written, bit for bit (the files hold the working dtype, float64 where the stages compute in
float64).

``x[a:b]`` of a :class:`DiskRows` is a ``torch.Tensor`` (a copy of those rows), so the stages
that slice frames of a tensor (``points[start:stop]``) take either; :func:`frame_rows` says so
explicitly.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch import Tensor

#: frames per block when a whole :class:`DiskRows` is filled, converted or copied
BLOCK_FRAMES = 2048

_TORCH_OF = {np.dtype(np.bool_): torch.bool, np.dtype(np.int8): torch.int8, np.dtype(np.uint8): torch.uint8,
             np.dtype(np.int16): torch.int16, np.dtype(np.int32): torch.int32, np.dtype(np.int64): torch.int64,
             np.dtype(np.float32): torch.float32, np.dtype(np.float64): torch.float64}
_NUMPY_OF = {v: k for k, v in _TORCH_OF.items()}


def numpy_dtype(dtype: Any) -> np.dtype:
    """The numpy dtype of a torch or numpy dtype."""
    return _NUMPY_OF[dtype] if isinstance(dtype, torch.dtype) else np.dtype(dtype)


# each helper maps the file, and its map goes when the helper returns (the memmap's last reference):
# what stays resident is the copy made, not the file's pages
def _create(path: Path, shape: tuple[int, ...], kind: np.dtype) -> None:
    np.lib.format.open_memmap(path, mode="w+", dtype=kind, shape=shape)


def _layout(path: Path) -> tuple[tuple[int, ...], np.dtype]:
    array = np.lib.format.open_memmap(path, mode="r")
    return tuple(array.shape), array.dtype


def _read(path: Path, rows: Any) -> np.ndarray:
    array = np.lib.format.open_memmap(path, mode="r")
    return np.array(array[rows])


def _write(path: Path, key: Any, values: Any) -> None:
    array = np.lib.format.open_memmap(path, mode="r+")
    array[key] = values


class DiskRows:
    """An ``(F, *tail)`` array in a ``.npy`` file, accessed a block of rows at a time.

    ``x[rows]`` (a slice or an integer index array over the first axis) returns a CPU tensor, a
    copy of those rows; ``x[rows] = values`` writes them (a tensor or array; also ``x[rows, cols]``
    with index arrays). ``shape``, ``dtype`` (torch), ``device`` and ``dim()`` are a tensor's.
    :meth:`select` gives a view of trailing columns (``x.select(np.s_[..., :2])``): reading it reads
    the rows, then picks those columns.

    Args:
        path: the ``.npy`` file (created with ``shape`` and ``dtype`` when ``shape`` is given,
            every row ``fill``, a scalar or an array of the trailing shape; else opened as it is).
        device: where the tensors read from it go (the stage's device; the file is on disk).
    """

    def __init__(self, path: str | Path, shape: tuple[int, ...] | None = None, dtype: Any = None,
                 fill: float | bool | None = None, device: str | torch.device | None = None, _tail: Any = None):
        self.path = Path(path)
        self._device = torch.device(device or "cpu")
        self._tail = None
        if shape is not None:
            kind = numpy_dtype(dtype)
            _create(self.path, tuple(int(s) for s in shape), kind)
            if fill is not None and bool(np.any(np.asarray(fill) != 0)):  # a new file reads as zeros
                for start in range(0, int(shape[0]), BLOCK_FRAMES):
                    self[start:start + BLOCK_FRAMES] = fill
        self._file_shape, self._kind = _layout(self.path)
        self._tail = _tail
        if _tail is None:
            self.shape = self._file_shape
        else:
            self.shape = (self._file_shape[0], *np.empty((1, *self._file_shape[1:]), self._kind)[_tail].shape[1:])

    # ------------------------------------------------------------------ tensor-like
    @property
    def dtype(self) -> torch.dtype:
        return _TORCH_OF[self._kind]

    @property
    def device(self) -> torch.device:
        return self._device

    def dim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"DiskRows({str(self.path)!r}, shape={self.shape}, dtype={self._kind})"

    def select(self, tail: Any) -> "DiskRows":
        """A view of the same file that picks ``tail`` (an index over all axes, e.g.
        ``np.s_[..., 2]``) from every block it reads (read only)."""
        if self._tail is not None:
            raise ValueError("a selection of a selection is not supported")
        return DiskRows(self.path, device=self._device, _tail=tail)

    def numpy(self, rows: Any = slice(None)) -> np.ndarray:
        """Rows ``rows`` (a slice or an index array over frames) as a new array."""
        if isinstance(rows, Tensor):
            rows = rows.cpu().numpy()
        block = _read(self.path, rows)
        return block if self._tail is None else np.ascontiguousarray(block[self._tail])

    def __getitem__(self, rows: Any) -> Tensor:
        block = torch.from_numpy(self.numpy(rows))
        return block if self._device.type == "cpu" else block.to(self._device)

    def __setitem__(self, key: Any, values: Any) -> None:
        if self._tail is not None:
            raise ValueError(f"{self.path}: a selection is read only")
        if isinstance(values, Tensor):
            values = values.detach().cpu().numpy()
        if isinstance(key, Tensor):
            key = key.cpu().numpy()
        _write(self.path, key, values)


class Converted:
    """Rows of a tensor or :class:`DiskRows` read converted: ``x[rows]`` is ``values[rows]`` in
    ``dtype`` on ``device`` (a block's conversion, never the whole array's); ``shape``, ``dtype``,
    ``device`` and ``dim()`` are the converted tensor's."""

    def __init__(self, values: Tensor | DiskRows, dtype: torch.dtype, device: str | torch.device):
        self.values, self.dtype, self.device = values, dtype, torch.device(device)
        self.shape = tuple(values.shape)

    def dim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows: Any) -> Tensor:
        return self.values[rows].to(device=self.device, dtype=self.dtype)


def frame_rows(values: Tensor | DiskRows, start: int, stop: int) -> Tensor:
    """Frames ``[start, stop)`` of a tensor (a view) or of a :class:`DiskRows` (read from disk)."""
    return values[start:stop]


def blocks(values: Tensor | DiskRows | np.ndarray, size: int = BLOCK_FRAMES) -> Iterator[tuple[int, Any]]:
    """``(start, rows)`` for every block of ``size`` frames (a tensor's views, a file's copies)."""
    for start in range(0, int(values.shape[0]), max(int(size), 1)):
        yield start, values[start:start + size]


def whole(values: Tensor | DiskRows) -> Tensor:
    """All of ``values`` as one tensor (read from disk for a :class:`DiskRows`)."""
    return values[:] if isinstance(values, DiskRows) else values


class WorkSpool:
    """A folder of :class:`DiskRows` for one run; :meth:`discard` removes it (and every file).

    Args:
        folder: an empty folder (inside the run's output staging folder; never the session's).
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._count = 0

    def array(self, name: str, shape: tuple[int, ...], dtype: Any, fill: float | bool | None = None,
              device: str | torch.device | None = None) -> DiskRows:
        """A new ``(F, *tail)`` file-backed array, every element ``fill`` (None: zeros), read to ``device``."""
        self._count += 1
        return DiskRows(self.folder / f"{self._count:03d}-{name}.npy", shape, dtype, fill, device)

    def allocator(self, device: str | torch.device | None = None):
        """``(name, shape, dtype, fill=None) -> DiskRows`` for the stages' ``allocate`` arguments
        (the arrays read back to ``device``, where the stage's tensors would have been)."""
        return lambda name, shape, dtype, fill=None: self.array(name, shape, dtype, fill, device)

    def reusing_allocator(self, device: str | torch.device | None = None):
        """As :meth:`allocator`, but a request for a name, shape and dtype asked for before gets
        that same array back (its old contents; not filled again): for a stage that writes every
        row before it reads any and runs many times in turn (a smoother re-run while its noise is
        searched), so that its files do not pile up in the spool."""
        made: dict[tuple, DiskRows] = {}

        def allocate(name, shape, dtype, fill=None):
            key = (name, tuple(int(s) for s in shape), numpy_dtype(dtype))
            if key not in made:
                made[key] = self.array(name, shape, dtype, fill, device)
            return made[key]

        return allocate

    def discard(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def in_memory(name: str, shape: tuple[int, ...], dtype: Any, fill: float | bool | None = None) -> Tensor:
    """The default ``allocate`` of the stages: a CPU tensor of ``shape`` filled with ``fill`` (None: zeros)."""
    kind = dtype if isinstance(dtype, torch.dtype) else _TORCH_OF[np.dtype(dtype)]
    if fill is None:
        return torch.zeros(shape, dtype=kind)
    return torch.full(shape, fill, dtype=kind)


__all__ = ["BLOCK_FRAMES", "Converted", "DiskRows", "WorkSpool", "blocks", "frame_rows", "in_memory", "numpy_dtype", "whole"]
