"""Camera calibration files: OpenCV ``FileStorage`` YAML/XML to :class:`PinholeCamera`.

The kernels carry the intrinsics and the geometry (``kernels/camera.py``); reading a calibration
file is I/O, so it lives here with the other readers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from handtraj.kernels.intrinsics import PinholeCamera


def read_opencv_calibration(
    path: str | Path, width: int = 512, height: int = 424, use_distortion: bool = True
) -> PinholeCamera:
    """Read an OpenCV ``FileStorage`` calibration (``cameraMatrix``, ``distortionCoefficients``).

    This is the format of iai_kinect2's ``calib_ir.yaml`` / ``calib_color.yaml``. The file does
    not store the image size, so it is given (512x424 for the IR/depth camera).

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: a file OpenCV cannot parse or whose matrices are damaged (names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera calibration {path} does not exist")
    # OpenCV's parser reports damage as cv2.error (and, from its Python binding, SystemError).
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        raise ValueError(f"{path}: not a readable OpenCV YAML/XML calibration file ({str(exc).strip()[:200]})") from None
    try:
        if not storage.isOpened():
            raise ValueError(f"{path}: not a readable OpenCV YAML/XML calibration file")
        matrix = _read_opencv_matrix(storage, "cameraMatrix", path)
        if matrix is None or matrix.shape != (3, 3):
            raise ValueError(f"{path}: no 3x3 'cameraMatrix' node")
        dist = _read_opencv_matrix(storage, "distortionCoefficients", path)
    except (cv2.error, SystemError) as exc:
        raise ValueError(f"{path}: damaged calibration matrix ({str(exc).strip()[:200]})") from None
    finally:
        storage.release()
    distortion = tuple(float(d) for d in dist.ravel()) if (dist is not None and use_distortion) else (0.0,) * 5
    if matrix.dtype.kind not in "fiu":
        raise ValueError(f"{path}: cameraMatrix must hold numbers, got {matrix.dtype}")
    try:
        return PinholeCamera(
            fx=float(matrix[0, 0]), fy=float(matrix[1, 1]), cx=float(matrix[0, 2]), cy=float(matrix[1, 2]),
            width=width, height=height, distortion=distortion,
        )
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def _read_opencv_matrix(storage: Any, name: str, path: Path):
    """An ``!!opencv-matrix`` node as a float64 array, or None when absent.

    Read element by element after checking ``rows``, ``cols`` and the length of ``data``:
    OpenCV's own ``FileNode.mat()`` corrupts its heap (and aborts the process) on a node whose
    ``cols`` is missing, so it never sees an unchecked node.
    """
    node = storage.getNode(name)
    if node.empty():
        return None
    rows, cols, data = node.getNode("rows"), node.getNode("cols"), node.getNode("data")
    if not (node.isMap() and rows.isInt() and cols.isInt() and data.isSeq()):
        raise ValueError(f"{path}: {name} is not an OpenCV matrix (rows, cols, data)")
    shape = (int(rows.real()), int(cols.real()))
    if not (0 < shape[0] <= 16 and 0 < shape[1] <= 16 and data.size() == shape[0] * shape[1]):
        raise ValueError(f"{path}: {name} is {shape[0]}x{shape[1]} but holds {data.size()} values")
    values = [data.at(i) for i in range(data.size())]
    if not all(v.isReal() or v.isInt() for v in values):
        raise ValueError(f"{path}: {name} holds values that are not numbers")
    return np.array([v.real() for v in values], dtype=np.float64).reshape(shape)
