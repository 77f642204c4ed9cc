"""Hand orientation frames from three keypoints, and rotation conversions.

A hand frame (thesis eq. 4.1-4.5, generalised to any keypoint triple ``(o, b, c)``)::

    z = v(o, b)                 the "pointing" axis, e.g. wrist -> middle MCP
    x = v(o, c) x v(o, b)       normal of the plane through the three points
    y = z x x
    R = [x y z]                 columns, each normalised

With the thesis' first choice ``(5, 8, 17)`` this is exactly eq. 4.3-4.4
(``x = v(5,17) x v(5,8)``, ``z = v(5,8)``); its final choice is ``(0, 9, 12)``.

Conventions (project wide):
- ``R`` maps hand-frame coordinates to camera-frame coordinates (its columns are the hand axes
  expressed in the camera frame), so a trajectory's orientation is ``R`` itself.
- Quaternions are ``(w, x, y, z)``, unit norm; kornia uses the same order. scipy's
  ``Rotation.as_quat()`` is ``(x, y, z, w)``: convert at that boundary.
- Roll-pitch-yaw by thesis eq. 3.5/3.6: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (fixed axes X, then
  Y, then Z; scipy's extrinsic ``"xyz"`` with angles ``(roll, pitch, yaw)``), radians.

Missing values are NaN plus a boolean mask; nothing here returns a made-up rotation for a
degenerate input.
"""

from __future__ import annotations

import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion
from torch import Tensor

#: Thesis' final orientation keypoints (origin wrist, z towards middle MCP, plane through middle tip).
THESIS_TRIPLE = (0, 9, 12)
#: Relative size below which a cross product counts as zero (collinear keypoints).
COLLINEAR_TOLERANCE = 1e-6


def _check_trailing(x: Tensor, shape: tuple[int, ...], name: str) -> None:
    if x.dim() < len(shape) or tuple(x.shape[x.dim() - len(shape):]) != shape:
        wanted = ", ".join(str(s) for s in shape)
        raise ValueError(f"{name} must have shape (*, {wanted}), got {tuple(x.shape)}")


def frames_from_keypoints(
    points: Tensor,
    triple: tuple[int, int, int] = THESIS_TRIPLE,
    collinear_tolerance: float = COLLINEAR_TOLERANCE,
) -> tuple[Tensor, Tensor]:
    """Hand frames from three keypoints per hand (thesis eq. 4.1-4.5).

    Args:
        points: ``(*, K, 3)`` keypoints in metres (any frame; usually ``K = 21``), NaN where missing.
        triple: ``(o, b, c)`` keypoint indices: origin, z-axis target, plane point.
        collinear_tolerance: the frame is degenerate when ``|v(o,c) x v(o,b)|`` is below this
            fraction of ``|v(o,c)| |v(o,b)|`` (the three points lie on one line).

    Returns:
        ``R``: ``(*, 3, 3)`` rotation matrices with columns ``[x y z]`` (hand axes in the frame of
        ``points``); NaN where not valid.
        ``valid``: ``(*,)`` bool, False where a keypoint is missing/non-finite, two coincide or the
        three are collinear.
    """
    if points.dim() < 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (*, K, 3), got {tuple(points.shape)}")
    o, b, c = triple
    count = points.shape[-2]
    if len({o, b, c}) != 3 or not all(0 <= k < count for k in triple):
        raise ValueError(f"triple must be 3 different keypoint indices in 0..{count - 1}, got {triple}")
    v_ob = points[..., b, :] - points[..., o, :]
    v_oc = points[..., c, :] - points[..., o, :]
    z = v_ob
    x = torch.linalg.cross(v_oc, v_ob, dim=-1)
    y = torch.linalg.cross(z, x, dim=-1)
    z_norm = torch.linalg.vector_norm(z, dim=-1)
    x_norm = torch.linalg.vector_norm(x, dim=-1)
    y_norm = torch.linalg.vector_norm(y, dim=-1)
    scale = z_norm * torch.linalg.vector_norm(v_oc, dim=-1)
    tiny = torch.finfo(points.dtype).tiny
    valid = (
        torch.isfinite(points[..., [o, b, c], :]).all(dim=(-1, -2))
        & (z_norm > tiny)
        & (x_norm > collinear_tolerance * scale)
    )
    safe = lambda n: torch.where(valid, n, torch.ones_like(n)).unsqueeze(-1)  # noqa: E731
    R = torch.stack((x / safe(x_norm), y / safe(y_norm), z / safe(z_norm)), dim=-1)
    nan = torch.full_like(R, float("nan"))
    return torch.where(valid[..., None, None], R, nan), valid


def rotation_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrices to unit quaternions ``(w, x, y, z)`` (kornia), canonical ``w >= 0``.

    Args:
        R: ``(*, 3, 3)`` rotation matrices; NaN entries give NaN quaternions.

    Returns:
        ``(*, 4)`` unit quaternions, w first, with non-negative w (sign continuity over time is
        :func:`quaternion_sign_continuity`'s job).
    """
    _check_trailing(R, (3, 3), "R")
    finite = torch.isfinite(R).all(dim=(-1, -2))
    eye = torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R)
    safe = torch.where(finite[..., None, None], R, eye)
    lead = R.shape[:-2]
    q = rotation_matrix_to_quaternion(safe.reshape(-1, 3, 3)).reshape(*lead, 4)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)
    return torch.where(finite[..., None], q, torch.full_like(q, float("nan")))


def quaternion_to_rotation(q: Tensor) -> Tensor:
    """Quaternions ``(w, x, y, z)`` to rotation matrices (kornia); ``q`` is normalised first.

    Args:
        q: ``(*, 4)`` quaternions, w first; NaN gives NaN matrices.

    Returns:
        ``(*, 3, 3)`` rotation matrices.
    """
    _check_trailing(q, (4,), "q")
    finite = torch.isfinite(q).all(dim=-1)
    identity = torch.zeros_like(q)
    identity[..., 0] = 1
    safe = torch.where(finite[..., None], q, identity)
    safe = safe / torch.linalg.vector_norm(safe, dim=-1, keepdim=True)
    lead = q.shape[:-1]
    R = quaternion_to_rotation_matrix(safe.reshape(-1, 4)).reshape(*lead, 3, 3)
    return torch.where(finite[..., None, None], R, torch.full_like(R, float("nan")))


def rotation_to_rpy(R: Tensor) -> Tensor:
    """Roll, pitch, yaw from rotation matrices by thesis eq. 3.6.

    ``R = Rz(yaw) Ry(pitch) Rx(roll)``::

        pitch = atan2(-r31, sqrt(r11^2 + r21^2))     in [-pi/2, pi/2]
        yaw   = atan2(r21, r11)                      (the thesis divides both by cos(pitch) > 0)
        roll  = atan2(r32, r33)

    At gimbal lock (``cos(pitch) ~ 0``) eq. 3.6 is undefined; there yaw is set to 0 and roll takes
    the whole rotation about the vertical: ``roll = atan2(r12, r22)`` for pitch = +pi/2 and
    ``atan2(-r12, r22)`` for -pi/2 (Craig's convention).

    Args:
        R: ``(*, 3, 3)`` rotation matrices.

    Returns:
        ``(*, 3)`` ``(roll, pitch, yaw)`` in radians; NaN where ``R`` is NaN.
    """
    _check_trailing(R, (3, 3), "R")
    r11, r12 = R[..., 0, 0], R[..., 0, 1]
    r21, r22 = R[..., 1, 0], R[..., 1, 1]
    r31, r32, r33 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    cos_pitch = torch.sqrt(r11 * r11 + r21 * r21)
    pitch = torch.atan2(-r31, cos_pitch)
    yaw = torch.atan2(r21, r11)
    roll = torch.atan2(r32, r33)
    locked = cos_pitch < 1e-6 if R.dtype == torch.float64 else cos_pitch < 1e-4
    roll_locked = torch.where(r31 < 0, torch.atan2(r12, r22), torch.atan2(-r12, r22))
    yaw = torch.where(locked, torch.zeros_like(yaw), yaw)
    roll = torch.where(locked, roll_locked, roll)
    return torch.stack((roll, pitch, yaw), dim=-1)


def rpy_to_rotation(rpy: Tensor) -> Tensor:
    """Thesis eq. 3.5: ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    Args:
        rpy: ``(*, 3)`` ``(roll, pitch, yaw)`` radians.

    Returns:
        ``(*, 3, 3)`` rotation matrices.
    """
    _check_trailing(rpy, (3,), "rpy")
    g, b, a = rpy.unbind(-1)
    ca, sa, cb, sb, cg, sg = a.cos(), a.sin(), b.cos(), b.sin(), g.cos(), g.sin()
    rows = (
        (ca * cb, ca * sb * sg - sa * cg, ca * sb * cg + sa * sg),
        (sa * cb, sa * sb * sg + ca * cg, sa * sb * cg - ca * sg),
        (-sb, cb * sg, cb * cg),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def quaternion_sign_continuity(q: Tensor, valid: Tensor | None = None, dim: int = -2) -> Tensor:
    """Flip quaternion signs so consecutive valid samples lie in the same hemisphere.

    ``q`` and ``-q`` are the same rotation; filtering or interpolating component-wise needs each
    sample on the side of its predecessor (the last *valid* one, across gaps), or a sign flip looks
    like a 360-degree turn.

    Args:
        q: ``(*, T, 4)`` quaternions ``(w, x, y, z)``; time is axis ``dim``.
        valid: ``q``'s shape without the last axis, bool; None = every finite sample. Invalid
            samples are left as they are.
        dim: the time axis, any axis of ``q`` but the last (default -2; e.g. 0 for ``(T, H, 4)``).

    Returns:
        ``(*, T, 4)`` with ``q_t . q_prev >= 0`` for every valid ``t`` and its previous valid sample.
    """
    _check_trailing(q, (4,), "q")
    axis = dim % q.dim()
    if axis == q.dim() - 1:
        raise ValueError("dim must be a time axis, not the quaternion axis")
    moved = q.movedim(axis, -2)  # (..., T, 4)
    finite = torch.isfinite(moved).all(dim=-1)
    ok = finite if valid is None else valid.movedim(axis, -1) & finite
    T = moved.shape[-2]
    steps = torch.arange(T, device=q.device).expand(ok.shape)
    # index of the previous valid sample (or -1), for every position
    last_valid = torch.where(ok, steps, torch.full_like(steps, -1)).cummax(dim=-1).values
    previous = torch.cat((torch.full_like(last_valid[..., :1], -1), last_valid[..., :-1]), dim=-1)
    prev_q = torch.gather(moved, -2, previous.clamp(min=0).unsqueeze(-1).expand_as(moved))
    dot = (moved * prev_q).sum(-1)
    step_sign = torch.where(ok & (previous >= 0) & (dot < 0), -1.0, 1.0).to(q.dtype)
    sign = torch.cumprod(step_sign, dim=-1)
    return (moved * sign.unsqueeze(-1)).movedim(-2, axis)


def rotation_angle_between(R_a: Tensor, R_b: Tensor) -> Tensor:
    """Geodesic angle between rotations, ``arccos((trace(R_a^T R_b) - 1) / 2)``.

    Args:
        R_a, R_b: ``(*, 3, 3)`` rotation matrices (broadcast).

    Returns:
        ``(*,)`` radians in ``[0, pi]``; NaN where either input is NaN.
    """
    _check_trailing(R_a, (3, 3), "R_a")
    _check_trailing(R_b, (3, 3), "R_b")
    trace = (R_a * R_b).sum(dim=(-1, -2))
    return torch.acos(((trace - 1) / 2).clamp(-1.0, 1.0))


def rotation_outliers(
    R: Tensor,
    valid: Tensor,
    t: Tensor,
    *,
    window_s: float,
    max_rate_rad_s: float,
    noise_rad: float,
    min_neighbours: int = 2,
) -> Tensor:
    """Frames whose rotation disagrees with most of their neighbours in time (a flipped frame).

    A hand cannot turn faster than ``max_rate_rad_s``, so two frames ``dt`` apart differ by at most
    ``max_rate_rad_s * dt`` plus both estimates' errors (``noise_rad``). A frame is an outlier when
    it breaks that bound with more than half of the valid frames within ``window_s`` of it, and at
    least ``min_neighbours`` such frames exist: a single flipped frame breaks it with all of its
    neighbours, a good frame only with the flipped one. A run of flipped frames longer than half
    the window cannot be told from a real turn and is kept. The loop runs over window offsets
    (a handful), never over frames.

    Args:
        R: ``(*, F, 3, 3)`` rotations over ``F`` frames in time order (NaN where not valid).
        valid: ``(*, F)`` bool.
        t: ``(F,)`` seconds, increasing.
        window_s: neighbours up to this far in time are compared.
        max_rate_rad_s: the fastest plausible turn, radians per second.
        noise_rad: the largest angle two good estimates of one rotation can differ by.
        min_neighbours: fewer comparable neighbours than this: not judged (kept).

    Returns:
        ``(*, F)`` bool, True where a valid frame is an outlier.
    """
    _check_trailing(R, (3, 3), "R")
    frames = R.shape[-3]
    if valid.shape != R.shape[:-2]:
        raise ValueError(f"valid must have shape {tuple(R.shape[:-2])}, got {tuple(valid.shape)}")
    t = torch.as_tensor(t, dtype=R.dtype, device=R.device)
    if t.shape != (frames,):
        raise ValueError(f"t must have shape ({frames},), got {tuple(t.shape)}")
    valid = valid.to(torch.bool)
    if frames < 2 or window_s <= 0:
        return torch.zeros_like(valid)
    compared = torch.zeros(valid.shape, dtype=torch.int64, device=R.device)  # comparable neighbours
    broken = torch.zeros_like(compared)  # ... that break the turn-rate bound
    # the largest k with frames i and i + k within the window, for any i
    reach = torch.searchsorted(t, t + window_s, right=True) - torch.arange(frames, device=t.device) - 1
    offsets = int(reach.max())
    for k in range(1, offsets + 1):  # frames i and i + k, counted for both
        dt = t[k:] - t[:-k]  # (F - k,)
        angle = rotation_angle_between(R[..., :-k, :, :], R[..., k:, :, :])  # (*, F - k)
        close = valid[..., :-k] & valid[..., k:] & (dt <= window_s)
        bad = close & ~(angle <= noise_rad + max_rate_rad_s * dt)  # NaN angles count as broken
        compared[..., :-k] += close
        compared[..., k:] += close
        broken[..., :-k] += bad
        broken[..., k:] += bad
    return valid & (compared >= min_neighbours) & (2 * broken > compared)


def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of ``(*, 4)`` quaternions ``(w, x, y, z)`` (broadcast)."""
    _check_trailing(a, (4,), "a")
    _check_trailing(b, (4,), "b")
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )
