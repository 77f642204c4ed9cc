"""Colour-image (1920x1080) keypoints onto the registered 512x424 frame, with the calibration.

A colour pixel fixes a ray of the colour camera, not a point: where it lands in the depth camera
depends on the depth along that ray (parallax over the ~5 cm baseline). The mapping therefore needs
depth:

- With a ``bigdepth`` stream (depth already mapped onto the colour frame, as libfreenect2's
  ``Registration::apply`` writes it), the depth-camera z at the colour pixel is read directly (median
  of the valid values in a small window) and the point is transformed and projected: exact up to
  the depth noise.
- Without it, a fixed-point iteration over the registered depth map: guess the depth-camera z
  (``initial_depth_m``), back-project the colour ray to that depth, project it into the registered
  frame, read the depth there, repeat. On a smooth surface this converges in 2-4 steps (the
  parallax changes by < 1 px per 10 cm of depth at 1 m: ``f_ir * baseline * dz / z^2``).

Where no valid depth is found (a hole, a keypoint off the hand's surface), the hand's median depth of
that frame is used, else ``initial_depth_m``; such points are kept but counted as
``color_depth_fallback`` with a reason, since an error of ``dz`` in depth shifts them by about
``f_ir * b * dz / z^2`` pixels (365 px * 0.052 m * 0.1 m / 1 m^2 = 1.9 px for 10 cm at 1 m).

Calibration: iai_kinect2's ``calib_color.yaml`` (colour intrinsics + distortion) and
``calib_pose.yaml`` (``rotation``, ``translation``: depth/IR camera -> colour camera,
``p_color = R p_ir + t``, metres). The registered frame's own intrinsics are the session's camera.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from handtraj.kernels.camera import PinholeCamera, pixel_rays, project
from handtraj.tensorpipe.calibration import read_opencv_calibration
from handtraj.tensorpipe.keypoints.keypoint_set import KeypointStoreError, check_hand, valid_mask

COLOR_SIZE = (1920, 1080)


@dataclass(frozen=True)
class ColorCalibration:
    """Colour camera and its pose relative to the depth (registered) camera.

    Attributes:
        color_camera: 1920x1080 colour intrinsics with distortion.
        rotation: ``(3, 3)`` depth camera -> colour camera rotation.
        translation: ``(3,)`` metres, ``p_color = rotation @ p_depth + translation``.
    """

    color_camera: PinholeCamera
    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        rotation = np.asarray(self.rotation, dtype=np.float64)
        translation = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4):
            raise ValueError(f"rotation must be a 3x3 rotation matrix, got {rotation.tolist()}")
        if translation.shape != (3,) or not np.isfinite(translation).all():
            raise ValueError(f"translation must be 3 finite metres, got {translation.tolist()}")
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "translation", translation)

    @classmethod
    def from_iai_kinect2(cls, folder: str | Path) -> "ColorCalibration":
        """Read ``calib_color.yaml`` + ``calib_pose.yaml`` from an iai_kinect2 calibration folder."""
        import cv2

        folder = Path(folder)
        camera = read_opencv_calibration(folder / "calib_color.yaml", width=COLOR_SIZE[0], height=COLOR_SIZE[1])
        pose_path = folder / "calib_pose.yaml"
        if not pose_path.is_file():
            raise FileNotFoundError(f"{pose_path} does not exist")
        storage = cv2.FileStorage(str(pose_path), cv2.FILE_STORAGE_READ)
        try:
            rotation = storage.getNode("rotation").mat()
            translation = storage.getNode("translation").mat()
        finally:
            storage.release()
        if rotation is None or translation is None:
            raise ValueError(f"{pose_path}: needs 'rotation' (3x3) and 'translation' (3x1)")
        return cls(camera, rotation, translation.reshape(3))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> "ColorCalibration":
        """From ``{"color_camera": {fx, fy, cx, cy, width, height, distortion}, "rotation", "translation"}``."""
        return cls(PinholeCamera.from_dict(data["color_camera"]), np.asarray(data["rotation"]), np.asarray(data["translation"]))

    @classmethod
    def from_session(cls, session: Any) -> "ColorCalibration":
        """The calibration a session names: ``manifest.device.calibration`` (mapping, or a folder
        path relative to the session), else ``SESSION/calibration/`` in iai_kinect2 layout."""
        entry = (session.manifest.get("device") or {}).get("calibration")
        if entry is None:
            entry = (session.manifest.get("extra") or {}).get("calibration")
        try:
            if isinstance(entry, Mapping):
                return cls.from_mapping(entry)
            folder = Path(session.path) / (entry if isinstance(entry, str) else "calibration")
            if (folder / "calib_color.yaml").is_file():
                return cls.from_iai_kinect2(folder)
        except (KeyError, ValueError, FileNotFoundError) as exc:
            raise KeypointStoreError(f"{session.path}: unusable colour calibration: {exc}") from None
        raise KeypointStoreError(
            f"{session.path}: colour coordinates need the colour calibration; pass --calibration "
            "FOLDER (iai_kinect2 calib_color.yaml + calib_pose.yaml) or store it in the session"
        )


def _sample(depth: np.ndarray, uv: np.ndarray, radius: int) -> np.ndarray:
    """Median of the valid (> 0) depths in a ``(2r+1)^2`` window around each ``(N, 2)`` pixel; 0 if none."""
    height, width = depth.shape
    out = np.zeros(len(uv), dtype=np.float64)
    finite = np.isfinite(uv).all(axis=1)
    centres = np.zeros((len(uv), 2), dtype=np.int64)
    centres[finite] = np.rint(uv[finite]).astype(np.int64)
    offsets = np.arange(-radius, radius + 1)
    cols = centres[:, 0, None, None] + offsets[None, None, :]
    rows = centres[:, 1, None, None] + offsets[None, :, None]
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height) & finite[:, None, None]
    values = np.where(inside, depth[np.clip(rows, 0, height - 1), np.clip(cols, 0, width - 1)], 0.0)
    values = np.where(values > 0, values, np.nan).reshape(len(uv), -1)
    has = np.isfinite(values).any(axis=1)
    out[has] = np.nanmedian(values[has], axis=1)
    return out


def color_to_registered(
    uv_color: np.ndarray,
    calibration: ColorCalibration,
    registered: PinholeCamera,
    depth: np.ndarray | None = None,
    bigdepth: np.ndarray | None = None,
    initial_depth_m: float = 1.0,
    iterations: int = 6,
    window_radius: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Map colour pixels of one frame onto the registered frame.

    Args:
        uv_color: ``(N, 2)`` colour-image pixels (column, row); NaN rows stay NaN.
        calibration: colour camera and depth->colour pose.
        registered: intrinsics of the registered frame (the session's camera).
        depth: ``(H, W)`` registered depth, metres (0 invalid); used when ``bigdepth`` is None.
        bigdepth: ``(1080, 1920)`` depth-camera z mapped onto the colour image, metres (0 invalid).
        initial_depth_m: start of the iteration, and the depth used where none is found.

    Returns:
        ``(N, 2)`` registered-frame pixels and ``(N,)`` bool ``measured`` (False: fallback depth used).
    """
    uv_color = np.asarray(uv_color, dtype=np.float64).reshape(-1, 2)
    finite = np.isfinite(uv_color).all(axis=1)
    rays = pixel_rays(torch.from_numpy(np.nan_to_num(uv_color)), calibration.color_camera).numpy()  # (N, 3), z = 1
    direction = rays @ calibration.rotation  # R^T r: colour ray in the depth camera's frame
    offset = calibration.rotation.T @ calibration.translation  # R^T t
    z_ir = np.full(len(uv_color), np.nan)
    if bigdepth is not None:
        measured_z = _sample(bigdepth, uv_color, window_radius)
        z_ir[measured_z > 0] = measured_z[measured_z > 0]
    elif depth is not None:
        guess = np.full(len(uv_color), float(initial_depth_m))
        for _ in range(iterations):
            z_color = (guess + offset[2]) / direction[:, 2]
            points = z_color[:, None] * direction - offset
            uv = project(torch.from_numpy(points), registered).numpy()
            sampled = _sample(depth, uv, window_radius)
            ok = sampled > 0
            z_ir[ok] = sampled[ok]
            guess = np.where(ok, sampled, guess)
    measured = np.isfinite(z_ir) & finite
    if (~measured & finite).any():
        fallback = np.nanmedian(z_ir[measured]) if measured.any() else float(initial_depth_m)
        z_ir[~measured] = fallback
    z_color = (z_ir + offset[2]) / direction[:, 2]
    points = z_color[:, None] * direction - offset
    uv = project(torch.from_numpy(points), registered).numpy()
    uv[~finite] = np.nan
    return uv, measured


def map_color_keypoints(
    keypoints: np.ndarray, session: Any, calibration: ColorCalibration, initial_depth_m: float = 1.0,
    outside_margin_px: float = 2.0,
) -> tuple[np.ndarray, dict[int, list[str]], Counter]:
    """Map ``(F, 2, 21, 3)`` colour-image keypoints of every session position onto the registered frame.

    Returns:
        keypoints in registered pixels (same shape), reasons per position, counts
        (``color_depth_fallback`` points, ``color_frame_unreadable`` frames,
        ``outside_registered_frame`` hands: seen by the wider colour camera only, marked missing).
    """
    out = np.array(keypoints, dtype=np.float32, copy=True)
    reasons: dict[int, list[str]] = {}
    counts: Counter = Counter()
    has_bigdepth = "bigdepth" in getattr(session, "streams", [])
    present = valid_mask(out)  # (F, 2, 21)
    for position in np.flatnonzero(present.any(axis=(1, 2))):
        position = int(position)
        try:
            bigdepth = session.bigdepth(position) if has_bigdepth else None
            depth = None if has_bigdepth else session.depth(position)
        except Exception as exc:  # a damaged depth file: the frame's hands cannot be placed
            reasons.setdefault(position, []).append(f"both: colour keypoints not mapped, depth unreadable ({exc})")
            counts["color_frame_unreadable"] += 1
            out[position] = (np.nan, np.nan, 0.0)
            continue
        mask = present[position]
        uv, measured = color_to_registered(out[position][mask][:, :2], calibration, session.camera, depth, bigdepth,
                                           initial_depth_m)
        hand_points = out[position]
        hand_points[mask, :2] = uv
        for h, name in enumerate(("left", "right")):
            if not mask[h].any():
                continue
            why = check_hand(hand_points[h], session.camera.width, session.camera.height, outside_margin_px)
            if why is not None:  # the colour camera sees more than the depth camera
                hand_points[h] = (np.nan, np.nan, 0.0)
                counts["outside_registered_frame"] += 1
                reasons.setdefault(position, []).append(f"{name}: after colour mapping, {why}")
        fallback = int((~measured).sum())
        if fallback:
            counts["color_depth_fallback"] += fallback
            reasons.setdefault(position, []).append(f"both: {fallback} colour keypoints placed with an assumed depth")
    return out, reasons, counts
