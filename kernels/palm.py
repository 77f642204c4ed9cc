"""Hand orientation from the whole palm: a per-person rigid palm template fitted by weighted Kabsch.

The palm's rigid points are the wrist (0), the thumb CMC (1) and the four finger MCPs (5, 9, 13,
17): unlike a fingertip they do not move with finger flexion. A template of those six points is
estimated once per person and hand from the session (:func:`estimate_palm_template`), and every
frame's orientation is the rotation that carries the template onto that frame's lifted points
(:func:`weighted_kabsch`), each point weighted by its inverse measurement variance (0 where the
point is missing), so one occluded knuckle leaves a well-defined fit.

**Palm frame** (:func:`palm_axes`; columns of ``R = [x y z]``, right-handed for both hands):

- ``z`` distal: wrist (0) towards the middle-finger MCP (9), the thesis' z;
- ``y`` palmar: the palm normal pointing out of the palm (the side that grasps), orthogonalised
  against ``z``; from the palm plane through 0, 5 and 17, its side from where the fingers flex
  (:func:`palmar_sign`);
- ``x = y x z``: across the palm, towards the little finger on the right hand and towards the
  thumb on the left hand;
- origin: the trajectory's position point (``trajectory.position``).

This is the thesis triple (0, 9, 12)'s frame whenever the middle finger is flexed towards the palm
(``x = v(0,12) x v(0,9)`` is then the flexion plane's normal, ``y = z x x`` the palmar
direction), without its dependence on the fingertip: a straight finger makes the triple
degenerate, a curling one turns it.
"""

from __future__ import annotations

import torch
from torch import Tensor

#: the palm's rigid keypoints (wrist, thumb CMC, index/middle/ring/little MCP)
PALM_KEYPOINTS = (0, 1, 5, 9, 13, 17)
#: template rows of the points that define the axes, and of the palm centre's points
_WRIST, _INDEX_MCP, _MIDDLE_MCP, _LITTLE_MCP = 0, 2, 3, 5
#: palm centre: mean of the wrist and the four finger MCPs (the thumb CMC lies off the palm plane)
PALM_CENTRE_ROWS = (0, 2, 3, 4, 5)
#: sign of ``v(0,5) x v(0,17)`` as the palmar normal of an anatomical (left, right) hand (mirror
#: images); used only where the fingers' flexion does not decide (:func:`palmar_sign`)
PALMAR_SIGN = (-1.0, 1.0)
#: a frame counts towards the palm template with at least this many of the six palm points valid
#: (three fix a rotation; four leave one to spare against a wrong point)
TEMPLATE_MIN_POINTS = 4
#: frames per block where a session-long fit works a block at a time (:func:`estimate_palm_template`)
_FRAME_BLOCK = 4096
#: finger joints past the MCPs (PIP, DIP, tip of index..little): they flex towards the palm
_FLEXING = (6, 7, 8, 10, 11, 12, 14, 15, 16, 18, 19, 20)


def palmar_offsets(points: Tensor, valid: Tensor) -> Tensor:
    """The finger joints' signed offsets from the palm plane, the evidence of :func:`palmar_sign`.

    Per frame, each finger joint past the MCPs (PIP, DIP, tip) against the plane through the wrist
    and the index and little MCPs, along its unit normal ``v(0,5) x v(0,17)``. Frame by frame, so a
    block of frames gives that block's rows of the whole session's offsets, bit for bit.

    Args:
        points: ``(*, F, 21, 3)`` keypoints, metres. valid: ``(*, F, 21)`` bool.

    Returns:
        ``(*, F, 12)`` metres, NaN where a joint or the plane is missing.
    """
    flexing = list(_FLEXING)
    offsets = points.new_empty((*points.shape[:-2], len(flexing)))  # (*, F, 12), NaN where not decided
    for start in range(0, points.shape[-3], _FRAME_BLOCK):  # block-sized temporaries
        p, v = points[..., start:start + _FRAME_BLOCK, :, :], valid[..., start:start + _FRAME_BLOCK, :]
        normal = torch.linalg.cross(p[..., 5, :] - p[..., 0, :], p[..., 17, :] - p[..., 0, :], dim=-1)
        normal = normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
        offset = ((p[..., flexing, :] - p[..., :1, :]) * normal.unsqueeze(-2)).sum(-1)
        ok = v[..., flexing] & v[..., [0]] & v[..., [5]] & v[..., [17]] & torch.isfinite(offset)
        offsets[..., start:start + _FRAME_BLOCK, :] = torch.where(ok, offset, float("nan"))
    return offsets


def palmar_sign(points: Tensor, valid: Tensor, default: Tensor | float, min_offset_m: float = 0.005) -> Tensor:
    """Which side of the palm plane the palm faces, from where the fingers flex over a session.

    Fingers flex towards the palm, so over a session the finger joints past the MCPs lie on the
    palmar side of the plane through the wrist and the index and little MCPs. Deciding from the
    data keeps the frame right when a detector swaps or mirrors the hand labels.

    Args:
        points: ``(*, F, 21, 3)`` keypoints, metres. valid: ``(*, F, 21)`` bool.
        default: the sign to use where the median offset is below ``min_offset_m`` (straight
            fingers all session), e.g. :data:`PALMAR_SIGN`, broadcastable to ``(*,)``.

    Returns:
        ``(*,)`` +1 or -1: the palmar normal is ``sign * v(0,5) x v(0,17)``.
    """
    offsets = palmar_offsets(points, valid)
    median = torch.nanmedian(offsets.flatten(-2), dim=-1).values
    default = torch.as_tensor(default, dtype=points.dtype, device=points.device).expand(median.shape)
    decided = torch.isfinite(median) & (median.abs() >= min_offset_m)
    return torch.where(decided, torch.sign(median), default)


def palmar_counts(offsets: Tensor, min_offset_m: float = 0.005) -> Tensor:
    """What :func:`palmar_sign` needs to know of a block of :func:`palmar_offsets`, as counts that
    add up over blocks: ``(*, 3)`` int64, the offsets known, those below ``min_offset_m`` and those
    at or below ``-min_offset_m``. :func:`palmar_sign_from_counts` of their sum over a session's
    blocks is :func:`palmar_sign` of the session, exactly, without its offsets in memory.

    Args:
        offsets: ``(*, F, 12)`` (:func:`palmar_offsets`). min_offset_m: > 0, as :func:`palmar_sign`'s.
    """
    if not min_offset_m > 0:
        raise ValueError(f"min_offset_m must be positive, got {min_offset_m}")
    flat = offsets.flatten(-2)
    known = ~torch.isnan(flat)
    return torch.stack((known.sum(-1), (known & (flat < min_offset_m)).sum(-1),
                        (known & (flat <= -min_offset_m)).sum(-1)), -1)


def palmar_sign_from_counts(counts: Tensor, default: Tensor | float, dtype: torch.dtype = torch.float64) -> Tensor:
    """:func:`palmar_sign` from the session's :func:`palmar_counts` ``(*, 3)``: ``(*,)`` +1 or -1.

    The median :func:`palmar_sign` takes is the lower one, the ``k = (n - 1) // 2``-th smallest of
    the ``n`` known offsets; it is at least ``m`` exactly when at most ``k`` offsets lie below
    ``m``, and at most ``-m`` exactly when more than ``k`` lie at or below ``-m``.
    """
    n, below, low = counts.unbind(-1)
    k = torch.div(n - 1, 2, rounding_mode="floor")
    positive = (n > 0) & (below <= k)
    negative = (n > 0) & (low >= k + 1)
    default = torch.as_tensor(default, dtype=dtype, device=counts.device).expand(n.shape)
    return torch.where(positive, 1.0, torch.where(negative, -1.0, default)).to(dtype)


def weighted_kabsch(source: Tensor, target: Tensor, weights: Tensor, rank_tolerance: float = 1e-3):
    """Rotation and translation that best carry ``source`` onto ``target`` (weighted least squares).

    Minimises ``sum_j w_j |R s_j + t - p_j|^2`` (Kabsch 1976; the determinant fix keeps ``R`` a
    rotation, never a reflection).

    Args:
        source: ``(*, K, 3)`` points (e.g. a template), finite.
        target: ``(*, K, 3)`` points, NaN where missing (give those weight 0).
        weights: ``(*, K)`` >= 0; missing points must have 0.
        rank_tolerance: the fit is invalid when the weighted point cloud is (nearly) a line: the
            second singular value of the cross-covariance below this fraction of the first.

    Returns:
        ``R (*, 3, 3)``, ``t (*, 3)`` (``p ~ R s + t``), ``valid (*,)`` bool (at least three points
        with weight and not collinear); ``R`` and ``t`` are NaN where not valid.
    """
    if source.shape[-1] != 3 or target.shape[-1] != 3 or weights.shape != target.shape[:-1]:
        raise ValueError(f"source/target must be (*, K, 3) with weights (*, K), got {tuple(source.shape)}, "
                         f"{tuple(target.shape)}, {tuple(weights.shape)}")
    finite = torch.isfinite(target).all(-1) & torch.isfinite(weights)
    w = torch.where(finite, weights, 0.0).clamp_min(0.0)
    target = torch.where(finite.unsqueeze(-1), target, 0.0)
    source = source.expand_as(target)
    total = w.sum(-1, keepdim=True)
    safe = total.clamp_min(torch.finfo(w.dtype).tiny)
    centre_s = (w.unsqueeze(-1) * source).sum(-2) / safe
    centre_t = (w.unsqueeze(-1) * target).sum(-2) / safe
    a = source - centre_s.unsqueeze(-2)
    b = target - centre_t.unsqueeze(-2)
    H = torch.nan_to_num((w.unsqueeze(-1) * a).transpose(-1, -2) @ b)  # (*, 3, 3) cross-covariance
    U, S, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.linalg.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack((torch.ones_like(d), torch.ones_like(d), d), -1))
    R = Vh.transpose(-1, -2) @ D @ U.transpose(-1, -2)
    t = centre_t - (R @ centre_s.unsqueeze(-1)).squeeze(-1)
    count = (w > 0).sum(-1)
    valid = (count >= 3) & (S[..., 1] > rank_tolerance * S[..., 0]) & (S[..., 0] > 0)
    nan = float("nan")
    return torch.where(valid[..., None, None], R, nan), torch.where(valid[..., None], t, nan), valid


def estimate_palm_template(points: Tensor, valid: Tensor, iterations: int = 3, min_frames: int = 5,
                           min_points: int | None = None):
    """A person's palm shape from a session: the median of its frames after aligning them.

    Generalised Procrustes with missing points: every frame with at least ``min_points`` of the
    six palm points (:func:`palm_usable`) is carried onto the current template by weighted Kabsch
    on the points both have, and each template point becomes the coordinate-wise median of the
    aligned frames that have it (robust to frames with a wrong point), ``iterations`` times. A
    hand whose wrist or thumb CMC is hidden in most frames (a pinch, a hand held out to the
    camera) still gets its template from the frames that miss one or two points.

    Args:
        points: ``(*, F, 6, 3)`` the palm points (:data:`PALM_KEYPOINTS`) over frames, metres.
        valid: ``(*, F, 6)`` bool.
        iterations: Procrustes rounds.
        min_frames: fewer usable frames, or a point seen in fewer of them, give no template.
        min_points: a frame counts with at least this many valid points (default
            :data:`TEMPLATE_MIN_POINTS`).

    Returns:
        ``template (*, 6, 3)`` centred on its centroid (NaN where not estimated) and
        ``frames (*,)`` int64, the usable frames.
    """
    if points.shape[-2:] != (len(PALM_KEYPOINTS), 3) or valid.shape != points.shape[:-1]:
        raise ValueError(f"points must be (*, F, 6, 3) with valid (*, F, 6), got {tuple(points.shape)} / {tuple(valid.shape)}")
    usable = palm_usable(points, valid, min_points)  # (*, F)
    seen = valid & torch.isfinite(points).all(-1)
    return template_from_frames(torch.where(seen.unsqueeze(-1), points, float("nan")), usable, iterations, min_frames)


def palm_usable(points: Tensor, valid: Tensor, min_points: int | None = None) -> Tensor:
    """``(*, F)`` bool: the frames of ``(*, F, 6, 3)`` palm points with at least ``min_points``
    (default :data:`TEMPLATE_MIN_POINTS`) valid and finite points, those
    :func:`estimate_palm_template` builds the template from."""
    least = TEMPLATE_MIN_POINTS if min_points is None else min_points
    return (valid & torch.isfinite(points).all(-1)).sum(-1) >= least


def template_from_frames(points: Tensor, usable: Tensor, iterations: int = 3, min_frames: int = 5):
    """:func:`estimate_palm_template` from the frames' palm points (``(*, F, 6, 3)``, NaN where a
    point is missing) and which frames count (``(*, F)``, :func:`palm_usable`). Only the usable
    frames count and their order only picks the start (the first frame with all six points, else
    the first with the most), so the usable frames alone, in time order (padded with unusable rows
    where the hands' counts differ), give the template of the whole session bit for bit. Working
    memory: one aligned copy of ``points`` and block-sized temporaries.

    Returns:
        ``template (*, 6, 3)`` (NaN where fewer than ``min_frames`` usable frames, or a point seen
        in fewer) and ``frames (*,)`` int64.
    """
    F, K = points.shape[-3], points.shape[-2]
    seen = torch.isfinite(points).all(-1) & usable.unsqueeze(-1)  # (*, F, 6)
    frames = usable.sum(-1)
    if F == 0:
        return points.new_full((*points.shape[:-3], K, 3), float("nan")), frames
    order = torch.arange(F, 0, -1, device=points.device)  # earlier first among equals
    score = torch.where(usable, seen.sum(-1) * (F + 1) + order, -1)
    first = torch.argmax(score, dim=-1)
    template = torch.gather(points, -3, first[..., None, None, None].expand(*first.shape, 1, K, 3))[..., 0, :, :]
    template = template - _nanmean_rows(template)
    # aligned frames, point and coordinate first: the median runs over a contiguous last axis
    aligned = points.new_empty((*points.shape[:-3], K, 3, F))
    for _ in range(iterations):
        have = torch.isfinite(template).all(-1)  # (*, 6): the start may miss points
        source = torch.nan_to_num(template)
        # carry every frame onto the template on the points both have: the inverse of the
        # template -> frame fit, a block of frames at a time (~20 temporaries of the block's size)
        for start in range(0, F, _FRAME_BLOCK):
            part = slice(start, start + _FRAME_BLOCK)
            p, s = points[..., part, :, :], seen[..., part, :]
            w = (s & have.unsqueeze(-2)).to(points.dtype)
            R, t, ok = weighted_kabsch(source.unsqueeze(-3), p, w)
            frame = (torch.nan_to_num(p) - torch.nan_to_num(t).unsqueeze(-2)) @ torch.nan_to_num(R)
            aligned[..., part] = frame.masked_fill(~(ok.unsqueeze(-1) & s).unsqueeze(-1), float("nan")).movedim(-3, -1)
        # the median over the frames one palm point at a time (the sort's copies a sixth the size)
        template = torch.stack([torch.nanmedian(aligned[..., j, :, :], dim=-1).values for j in range(K)], -2)
        template = template - _nanmean_rows(template)
    enough = (frames >= min_frames) & (seen.sum(-2) >= min_frames).all(-1) & torch.isfinite(template).all(-1).all(-1)
    return torch.where(enough[..., None, None], torch.nan_to_num(template), float("nan")), frames


def _nanmean_rows(points: Tensor) -> Tensor:
    """``(*, 1, 3)`` the mean of the finite rows of ``(*, K, 3)`` (0 where none)."""
    finite = torch.isfinite(points).all(-1, keepdim=True)
    total = torch.where(finite, points, 0.0).sum(-2, keepdim=True)
    return total / finite.sum(-2, keepdim=True).clamp(min=1)


def palm_axes(template: Tensor, palmar_sign: Tensor | float) -> tuple[Tensor, Tensor]:
    """The palm frame of a template (module notes): ``R (*, 3, 3)`` columns ``[x y z]``, and valid.

    Args:
        template: ``(*, 6, 3)`` palm points in :data:`PALM_KEYPOINTS` order.
        palmar_sign: +1 for a right hand, -1 for a left (:data:`PALMAR_SIGN`), broadcastable to ``(*,)``.
    """
    wrist = template[..., _WRIST, :]
    z = template[..., _MIDDLE_MCP, :] - wrist
    normal = torch.linalg.cross(template[..., _INDEX_MCP, :] - wrist, template[..., _LITTLE_MCP, :] - wrist, dim=-1)
    normal = normal * torch.as_tensor(palmar_sign, dtype=template.dtype, device=template.device).unsqueeze(-1)
    z = z / torch.linalg.vector_norm(z, dim=-1, keepdim=True)
    y = normal - (normal * z).sum(-1, keepdim=True) * z
    y_norm = torch.linalg.vector_norm(y, dim=-1, keepdim=True)
    y = y / y_norm
    x = torch.linalg.cross(y, z, dim=-1)
    R = torch.stack((x, y, z), dim=-1)
    valid = torch.isfinite(R).all(-1).all(-1) & (y_norm[..., 0] > 1e-9)
    return R, valid


def rotation_variance(offsets: Tensor, variance: Tensor) -> Tensor:
    """Mean per-axis variance (rad^2) of a rotation fitted to points with isotropic noise.

    For points at ``d_j`` from the fit's centre with variances ``s_j^2`` the rotation's information
    matrix is ``A = sum_j (|d_j|^2 I - d_j d_j^T) / s_j^2``; the rotation error's covariance is
    ``A^-1`` and the isotropic equivalent the mean of its diagonal, ``trace(A^-1) / 3``. (For a flat
    point set such as the palm the two in-plane axes are determined half as well as the normal;
    ``3 / trace(A)`` would understate their variance.)

    Args:
        offsets: ``(*, K, 3)`` point positions relative to the fit's centre, metres.
        variance: ``(*, K)`` point variances (m^2); inf / NaN where missing.

    Returns:
        ``(*,)`` rad^2 (inf where no point counts).
    """
    weight = torch.where(torch.isfinite(variance) & (variance > 0), 1.0 / torch.where(variance > 0, variance, 1.0), 0.0)
    d = torch.nan_to_num(offsets) * weight.unsqueeze(-1).sqrt()
    eye = torch.eye(3, dtype=offsets.dtype, device=offsets.device)
    A = (d ** 2).sum((-1, -2))[..., None, None] * eye - d.transpose(-1, -2) @ d
    eigen = torch.linalg.eigvalsh(A)
    return torch.where(eigen[..., 0] > 1e-12 * eigen[..., -1].clamp_min(1e-300), (1.0 / eigen.clamp_min(1e-300)).sum(-1) / 3.0,
                       float("inf"))


def fit_palm(points: Tensor, variance: Tensor, template: Tensor, axes: Tensor):
    """Per-frame palm frame: the template fitted onto each frame's palm points.

    Args:
        points: ``(*, 6, 3)`` palm points (:data:`PALM_KEYPOINTS`), metres, NaN where missing.
        variance: ``(*, 6)`` their measurement variances (m^2), inf where missing.
        template: ``(*, 6, 3)`` (broadcast) centred template. axes: ``(*, 3, 3)`` its palm frame.

    Returns:
        ``rotation (*, 3, 3)`` palm frame in the points' frame, ``centre (*, 3)`` the palm centre
        (:data:`PALM_CENTRE_ROWS`), ``rotation_variance (*,)`` rad^2 (scaled up where the fit residual exceeds the noise),
        ``valid (*,)`` bool.
    """
    ok = torch.isfinite(points).all(-1) & torch.isfinite(variance) & (variance > 0)
    weights = torch.where(ok, 1.0 / torch.where(ok, variance, 1.0), 0.0)
    R, t, valid = weighted_kabsch(template, points, weights)
    fitted = (template @ R.transpose(-1, -2)) + t.unsqueeze(-2)  # (*, 6, 3)
    centre = fitted[..., list(PALM_CENTRE_ROWS), :].mean(-2)
    # the palm is not perfectly rigid and the template not perfect: where the fit's residual is
    # larger than the points' own variances explain (chi-square over 3K - 6 degrees of freedom of
    # K points above 1), every variance is scaled by that ratio (Birge ratio); a residual the
    # noise explains adds nothing (adding it on top would count the same noise twice)
    chi2 = torch.where(ok, ((fitted - torch.nan_to_num(points)) ** 2).sum(-1) * weights, 0.0).sum(-1)
    dof = (3 * ok.sum(-1) - 6).clamp_min(1)
    scale = (chi2 / dof).clamp_min(1.0)
    offsets = fitted - (weights.unsqueeze(-1) * fitted).sum(-2, keepdim=True) / weights.sum(-1, keepdim=True)[..., None]
    var_rot = rotation_variance(offsets, torch.where(ok, variance, float("inf"))) * scale
    rotation = R @ axes
    nan = float("nan")
    return (rotation, torch.where(valid[..., None], centre, nan), torch.where(valid, var_rot, nan), valid)
