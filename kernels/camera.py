"""Pinhole camera model, projection and deprojection of batched points.

Convention everywhere in the project: OpenCV camera frame, x right, y down, z forward, metres.
Pixel coordinates are ``(u, v) = (column, row)`` with the origin at the centre of the top-left
pixel. A depth value is the point's z, not the length of the ray through it.

The projection arithmetic is kornia's (``kornia.geometry.camera`` and
``kornia.geometry.calibration``); this module broadcasts shapes. The intrinsics themselves,
:class:`PinholeCamera`, are plain data in :mod:`kernels.intrinsics` (no torch import) and
re-exported here (the calibration files are read by ``handtraj.tensorpipe.calibration``).
"""

from __future__ import annotations

from typing import Sequence

import torch
from kornia.geometry.calibration import distort_points, undistort_points
from kornia.geometry.camera import project_points, unproject_points
from torch import Tensor

from .intrinsics import MAX_IMAGE_SIDE, THESIS_KINECT_V2, PinholeCamera  # noqa: F401 (re-exported)


def _flatten(x: Tensor, trailing: int) -> tuple[Tensor, torch.Size]:
    lead = x.shape[: x.dim() - trailing]
    return x.reshape(-1, *x.shape[x.dim() - trailing :]), lead


def _check_last(x: Tensor, size: int, name: str) -> None:
    if x.dim() < 1 or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape (*, {size}), got {tuple(x.shape)}")


def project(points: Tensor, camera: PinholeCamera) -> Tensor:
    """Camera-frame points to pixels.

    Args:
        points: ``(*, 3)`` points in metres, OpenCV camera frame; z must be positive.
        camera: intrinsics of the target image; its distortion is applied.

    Returns:
        ``(*, 2)`` pixel coordinates (column, row). Points with z <= 0 give non-finite pixels.
    """
    _check_last(points, 3, "points")
    flat, lead = _flatten(points, 1)
    K = camera.matrix(points.dtype, points.device)
    uv = project_points(flat, K)
    if camera.has_distortion:
        uv = distort_points(uv, K, camera.distortion_tensor(points.dtype, points.device))
    return uv.reshape(*lead, 2)


def undistort(uv: Tensor, camera: PinholeCamera) -> Tensor:
    """Distorted pixels to the pixels an ideal pinhole camera with the same K would see.

    Args:
        uv: ``(*, 2)`` pixel coordinates (column, row).

    Returns:
        ``(*, 2)`` undistorted pixel coordinates; ``uv`` itself when the camera has no distortion.
    """
    _check_last(uv, 2, "uv")
    if not camera.has_distortion:
        return uv
    flat, lead = _flatten(uv, 1)
    K = camera.matrix(uv.dtype, uv.device)
    out = undistort_points(flat, K, camera.distortion_tensor(uv.dtype, uv.device), num_iters=20)
    return out.reshape(*lead, 2)


def pixel_rays(uv: Tensor, camera: PinholeCamera) -> Tensor:
    """Viewing rays through pixels, scaled so that their z is 1.

    A point at depth z seen at ``uv`` is ``z * pixel_rays(uv)``; its distance from the camera
    centre is ``z * ||ray||``.

    Args:
        uv: ``(*, 2)`` pixel coordinates (column, row).

    Returns:
        ``(*, 3)`` rays ``((u - cx) / fx, (v - cy) / fy, 1)`` after undistortion.
    """
    _check_last(uv, 2, "uv")
    uv = undistort(uv, camera)
    flat, lead = _flatten(uv, 1)
    ones = torch.ones(flat.shape[0], 1, dtype=uv.dtype, device=uv.device)
    rays = unproject_points(flat, ones, camera.matrix(uv.dtype, uv.device), normalize=False)
    return rays.reshape(*lead, 3)


def deproject(uv: Tensor, depth: Tensor, camera: PinholeCamera) -> Tensor:
    """Pixels and depths to camera-frame points (thesis eq. 3.3, with the OpenCV row convention).

    Args:
        uv: ``(*, 2)`` pixel coordinates (column, row), origin at the top-left pixel centre.
        depth: ``(*,)`` z in metres (not the ray length); broadcasts against ``uv[..., 0]``.
        camera: intrinsics of the image ``uv`` refers to.

    Returns:
        ``(*, 3)`` points in metres, OpenCV camera frame (x right, y down, z forward).
    """
    _check_last(uv, 2, "uv")
    if depth.shape != uv.shape[:-1]:
        try:
            depth = depth.expand(uv.shape[:-1])
        except RuntimeError:
            raise ValueError(f"depth {tuple(depth.shape)} does not broadcast to uv {tuple(uv.shape)}") from None
    return pixel_rays(uv, camera) * depth.unsqueeze(-1)


def thesis_pixel_to_meter(uv: Tensor, depth: Tensor, f: float = 364.26, bx: float = 255.89, by: float = 201.82) -> Tensor:
    """The thesis' ``pixel_to_meter()`` exactly as written (section 4.3): ``p_y = 512 - row``.

    Kept only to document the difference: the image is 424 rows high, so the flip should have
    used 423 (or none at all, with y down). Use :func:`deproject` for real work.

    Args:
        uv: ``(*, 2)`` pixel coordinates (column, row).
        depth: ``(*,)`` depth in metres.

    Returns:
        ``(*, 3)`` points in the thesis' frame (x right, y *up*, z forward), metres.
    """
    _check_last(uv, 2, "uv")
    p_x = uv[..., 0]
    p_y = 512.0 - uv[..., 1]
    return torch.stack(((p_x - bx) * depth / f, (p_y - by) * depth / f, depth), dim=-1)


def as_sequence(values: Sequence[float]) -> tuple[float, ...]:
    return tuple(float(v) for v in values)
