"""ITP - iterative pose estimation (thesis section 4.3.1, Figure 46), batched.

Only the wrist's measured depth is trusted; every finger joint is rebuilt outwards from it along
its finger chain: joint ``j`` lies on the viewing ray through its pixel, at distance
``bone_lengths[j]`` from its (already placed) parent ``PARENT[j]``, and the angle the new bone
makes with the parent's bone (eq. 4.7, ``atan2(|a x b|, a . b)``, 0 = straight) must lie inside the
joint's range. The depth under an occluded finger is the depth of whatever occludes it, so the
measured depth of a finger joint is used only as *evidence* to pick between constrained solutions.

Every frame, hand, finger and candidate is one masked tensor operation; the only Python loops are
the 4 steps along the finger chain and, on CPU, blocks of ``CPU_BLOCK_HANDS`` hands. Rays are
scaled to z = 1, so a joint is its depth times its ray and the walk carries depths and ray dot
products only. Three modes:

``sweep``  the thesis: candidate depths ``z1 - l + k * step`` (``numpy.arange(z1 - l, z1 + l, step)``);
           among candidates whose angle passes, the one whose bone length is closest to ``l``.
``exact``  ``|z r - P1| = l`` on the ray ``r`` is a quadratic in ``z``: two roots, chosen by the
           angle test, then by agreement with the measured depth, then a deterministic rule.
``naive``  the measured depth under every keypoint, deprojected (the baseline ITP improves on).

Source codes (``LiftResult.source``, ``int8``, also written to ``keypoints3d.npz``):

==  =========================  ==============================================================
0   ``SOURCE_MISSING``         no point: low confidence / no pixel / no depth / ancestor missing
1   ``SOURCE_MEASURED``        measured depth (the wrist; every joint in ``naive`` mode)
2   ``SOURCE_CONSTRAINED``     constrained solution (a root / the best sweep candidate)
3   ``SOURCE_FUSED``           constrained root chosen because the measured depth agrees with it
4   ``SOURCE_CLOSEST_POINT``   ``exact``: the ray misses the bone sphere; closest point on the ray
5   ``SOURCE_NO_ANGLE``        no solution passes the angle test; least-violating one taken
6   ``SOURCE_WRIST_FROM_PALM`` wrist depth missing; recovered from the palm MCPs
==  =========================  ==============================================================

Codes 7-12 are reserved: never reused, so files that hold them keep their meaning. The pipeline's
default lifting is the hand-model fit (``kernels.handfit``), which starts from this module's
``exact`` solve; ``itp`` / ``itp-sweep`` / ``naive`` run it as the thesis describes.

Fallback rules (the thesis has none), all reproduced loop by loop by ``tests/itp_reference.py``:

- A keypoint with confidence below ``min_confidence`` or a non-finite pixel is missing (NaN,
  ``valid`` False, source 0). Its descendants along the chain are missing too: a joint is only
  ever placed relative to a placed parent, never from a guess.
- Wrist: its measured depth when valid; else it is recovered from the measured finger MCPs
  5, 9, 13, 17 (the palm is nearly rigid): on the wrist's ray, at ``bone_lengths[j]`` from each
  measured MCP ``j``; of the two roots per MCP the depth agreed on (within ``depth_agreement_m``)
  by the most MCPs, at least two, is taken (ties: the tighter agreement; the mean of the agreeing
  roots), flagged 6; else the whole hand is missing. A low-confidence wrist makes the whole hand
  missing (its pixel is not trusted).
- ``exact`` root choice, per joint, in this order:
  1. roots behind the camera (z <= 0) are discarded;
  2. roots failing the angle test are discarded (wrist->first links have no test);
  3. a remaining root within ``depth_agreement_m`` of a valid measured depth wins (closest to it): 3;
  4. otherwise the ToF camera sees the first surface, so a root more than ``depth_agreement_m``
     in front of a valid measured depth would have been seen: such roots are discarded while
     another remains; of the rest the one making the smaller joint angle wins (the straighter
     finger), and on the wrist->first links (no angle) the one closer to the parent's depth: 2;
  5. no root passes the angle test: the root with the smallest angle violation: 5;
  6. no real root (the ray misses the sphere of radius l around the parent): the closest point on
     the ray: 4.
- ``sweep``: the thesis' choice (best bone length among the candidates passing the angle test),
  with the same evidence rules as ``exact`` in front of it. The sweep's roots are the passing
  candidates whose length error is a local minimum along the sweep; one within
  ``depth_agreement_m`` of a valid measured depth wins (the closest to it): 3; candidates more
  than ``depth_agreement_m`` in front of a valid measured depth are discarded while others
  remain. No candidate passes the angle test: the best bone length among all candidates: 5.
  With exact inputs every swept joint lies within half a step of its true depth on its ray
  (``tests/test_itp.py`` checks it per joint against the truth).
- ``fuse_measured=False`` drops every use of finger depths (steps 3-4 above, the evidence rules of
  the sweep): the thesis exactly, where only the wrist's depth is measured.

Conventions: OpenCV camera frame (x right, y down, z forward), metres, radians; bones indexed by
their child keypoint (``kernels.hand_model.PARENT``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .camera import PinholeCamera, pixel_rays
from .hand_model import FINGER_CHAINS, NUM_KEYPOINTS, PARENT

SOURCE_MISSING = 0
SOURCE_MEASURED = 1
SOURCE_CONSTRAINED = 2
SOURCE_FUSED = 3
SOURCE_CLOSEST_POINT = 4
SOURCE_NO_ANGLE = 5
SOURCE_WRIST_FROM_PALM = 6
# 7-12 are reserved (never reused, so files that hold them keep their meaning)
# _solve_exact builds its codes arithmetically from these values
assert (SOURCE_CONSTRAINED, SOURCE_FUSED, SOURCE_CLOSEST_POINT, SOURCE_NO_ANGLE) == (2, 3, 4, 5)

SOURCE_NAMES = {
    SOURCE_MISSING: "missing",
    SOURCE_MEASURED: "measured",
    SOURCE_CONSTRAINED: "constrained",
    SOURCE_FUSED: "fused",
    SOURCE_CLOSEST_POINT: "closest_point",
    SOURCE_NO_ANGLE: "no_angle_candidate",
    SOURCE_WRIST_FROM_PALM: "wrist_from_palm",
}

# The batched chain walk relies on this layout: chain step p of every finger is keypoints 1+p::4.
assert FINGER_CHAINS == tuple(tuple(range(1 + 4 * f, 5 + 4 * f)) for f in range(5))

#: MCP joints of the four fingers: with the wrist, the nearly rigid palm.
PALM_MCP = (5, 9, 13, 17)
MODES = ("exact", "sweep", "naive")
#: hands per chain walk on CPU (:func:`lift_hands`), the pipeline's 2048 frames x 2 hands: larger
#: calls run in blocks, so the walk's temporaries (about 50 arrays of 5 x 4096 values) stay the
#: same size (no fresh pages mapped from the kernel per temporary, docs/benchmarks.md) and memory
#: does not grow with the call. Every hand is solved on its own: results do not depend on it.
CPU_BLOCK_HANDS = 4096


class LiftResult(NamedTuple):
    """3D hand keypoints from :func:`lift_hands`.

    Attributes:
        points: ``(*, 21, 3)`` metres, camera frame; NaN where not valid.
        valid: ``(*, 21)`` bool.
        source: ``(*, 21)`` int8, the ``SOURCE_*`` codes of this module.
    """

    points: Tensor
    valid: Tensor
    source: Tensor


def joint_angle(previous_link: Tensor, link: Tensor) -> Tensor:
    """Thesis eq. 4.7: the unsigned angle between consecutive links, 0 for a straight joint.

    Args:
        previous_link: ``(*, 3)`` parent bone (parent minus grandparent), any length unit.
        link: ``(*, 3)`` bone to the new joint (joint minus parent).

    Returns:
        ``(*,)`` radians in ``[0, pi]``: ``atan2(|a_hat x b_hat|, a_hat . b_hat)``.
    """
    a = previous_link / torch.linalg.vector_norm(previous_link, dim=-1, keepdim=True)
    b = link / torch.linalg.vector_norm(link, dim=-1, keepdim=True)
    return torch.atan2(torch.linalg.vector_norm(torch.linalg.cross(b, a), dim=-1), (a * b).sum(-1))


def _angle_from_dots(previous_sq: Tensor, link_sq: Tensor, dot: Tensor) -> Tensor:
    """Eq. 4.7 from dot products: ``atan2(|a x b|, a . b)`` with ``|a x b|^2 = |a|^2 |b|^2 - (a . b)^2``
    (both atan2 arguments scaled by ``|a| |b|``, which atan2 ignores)."""
    return torch.atan2(torch.sqrt(torch.clamp(previous_sq * link_sq - dot * dot, min=0)), dot)


def _violation(theta: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """Radians outside ``[low, high]`` (margin included); 0 inside, and where the range is NaN
    (``clamp`` propagates NaN, so untested rows are zeroed explicitly)."""
    violation = torch.clamp(low - theta, min=0) + torch.clamp(theta - high, min=0)
    return torch.where(torch.isnan(low) | torch.isnan(high), torch.zeros_like(violation), violation)


def _finite(value: Tensor) -> Tensor:
    """``torch.isfinite`` as one ``abs`` and one comparison (NaN and inf compare False), which is
    2-3x faster than ``isfinite`` on CPU (float inputs only)."""
    return value.abs() < float("inf")


def _positive_finite(value: Tensor) -> Tensor:
    """``isfinite(value) & (value > 0)`` in two comparisons (NaN compares False)."""
    return (value > 0) & (value < float("inf"))


class _Step(NamedTuple):
    """Everything one chain step needs about ``n`` joints of ``M`` hands, as dot products.

    Shapes ``(n, M)`` (keypoint-major, see :func:`lift_hands`); ``low``/``high`` ``(n, 1)``. The
    solvers only broadcast, so any shapes that broadcast together work."""

    ray_sq: Tensor  # r . r
    ray_parent: Tensor  # r . P1
    parent_sq: Tensor  # P1 . P1
    parent_z: Tensor
    length: Tensor
    previous_sq: Tensor | None  # A . A, A = parent - grandparent (None on the wrist links)
    previous_ray: Tensor | None  # A . r
    previous_parent: Tensor | None  # A . P1
    low: Tensor  # (n, 1) range with the margin
    high: Tensor
    measured: Tensor
    measured_ok: Tensor
    agreement: float
    # chain-independent terms the exact solve takes precomputed (None: computed from the above)
    length_sq: Tensor | None = None  # length * length
    seen_limit: Tensor | None = None  # measured - agreement
    unmeasured: Tensor | None = None  # ~measured_ok
    tested: bool = False  # True: no NaN row in low / high (the violation needs no NaN masking)

    def widen(self) -> "_Step":
        """The same step with a leading candidate dimension on every tensor (``(1, n, M)``: the
        candidates of one joint lie ``n * M`` apart, so every op runs over contiguous hands)."""
        return self._replace(**{
            name: value.unsqueeze(0) for name, value in zip(self._fields, self) if isinstance(value, Tensor)
        })

    def link_sq(self, z: Tensor) -> Tensor:
        """``|z r - P1|^2`` for candidate depths ``z`` broadcasting against ``(*, n)``."""
        return (self.ray_sq * z - 2 * self.ray_parent) * z + self.parent_sq

    def theta(self, z: Tensor, link_sq: Tensor) -> Tensor:
        """Eq. 4.7 angle at the parent for the joint at depth ``z``: ``A . (z r - P1)`` is linear in z."""
        return _angle_from_dots(self.previous_sq, link_sq, self.previous_ray * z - self.previous_parent)


def _pick(first_ok: Tensor, second_ok: Tensor, first_score: Tensor, second_score: Tensor) -> Tensor:
    """True where the second of two candidates wins: allowed, and the first is not or scores
    higher (ties keep the first, like ``argmin``)."""
    return second_ok & (~first_ok | (second_score < first_score))


def _solve_exact(step: _Step) -> tuple[Tensor, Tensor]:
    """Exact step: the two roots of ``|z r - P1| = l`` and the documented choice; ``z, source (*, n)``
    (``source`` int8; ``z`` may be <= 0, behind the camera: the caller drops it).

    The two roots run stacked along a new leading dimension ``(2, *, n)`` (near, far), so one op
    serves both (every op is a pass over all the hands' arrays: fewer ops, less time)."""
    # Temporaries are updated in place (the same operations, so the same numbers): every op then
    # writes into an array that is already in cache instead of a fresh one.
    a, b = step.ray_sq, step.ray_parent
    length_sq = step.length * step.length if step.length_sq is None else step.length_sq
    disc = step.parent_sq - length_sq
    disc = (b * b).sub_(disc.mul_(a))  # b b - a (P1 . P1 - l l)
    has_roots = disc >= 0
    sq = disc.clamp_(min=0).sqrt_()
    roots = torch.stack((b - sq, b + sq)).div_(a)  # (2, *, n): near, far
    exists = (roots > 0).logical_and_(has_roots)

    if step.previous_sq is None:
        violation = None
        tie = (roots - step.parent_z).abs_()
        feasible = exists
    else:
        # _Step.link_sq and eq. 4.7 as in _angle_from_dots: atan2(sqrt(max(|A|^2 |l|^2 - (A . l)^2, 0)), A . l)
        link_sq = (step.ray_sq * roots).sub_(2 * step.ray_parent).mul_(roots).add_(step.parent_sq)
        dot = (step.previous_ray * roots).sub_(step.previous_parent)
        cross = link_sq.mul_(step.previous_sq).sub_(dot * dot).clamp_(min=0).sqrt_()
        tie = torch.atan2(cross, dot)
        if step.tested:  # every range finite: no NaN row to zero
            violation = (step.low - tie).clamp_(min=0).add_((tie - step.high).clamp_(min=0))
        else:
            violation = _violation(tie, step.low, step.high)
        feasible = (violation == 0).logical_and_(exists)

    zm, ok, agreement = step.measured, step.measured_ok, step.agreement
    seen_limit = zm - agreement if step.seen_limit is None else step.seen_limit
    unmeasured = ~ok if step.unmeasured is None else step.unmeasured
    distance = (roots - zm).abs()
    agrees = feasible & ok & (distance <= agreement)
    unseen = feasible & (unmeasured | (roots >= seen_limit))
    # boolean selects as logic (a bool torch.where costs several times an & or |); unseen is a
    # subset of feasible, so where(any_unseen, unseen, feasible) = unseen | (feasible & ~any_unseen)
    preferred = unseen | (feasible & ~(unseen[0] | unseen[1]))

    any_agrees = agrees[0] | agrees[1]
    any_feasible = feasible[0] | feasible[1]
    any_exists = exists[0] | exists[1]
    if violation is None:  # no angle test: every existing root is feasible
        fallback = exists[1] & ~exists[0]
    else:
        fallback = _pick(exists[0], exists[1], violation[0], violation[1])
    # where(any_agrees, agreeing pick, where(any_feasible, preferred pick, fallback)); each pick
    # implies its own condition (an agreeing / preferred root exists)
    take_far = _pick(agrees[0], agrees[1], distance[0], distance[1]) | (
        ~any_agrees & (_pick(preferred[0], preferred[1], tie[0], tie[1]) | (~any_feasible & fallback))
    )
    z = torch.where(take_far, roots[1], roots[0])
    z = torch.where(any_exists, z, b / a)  # no real root: the closest point to the parent on the ray
    # where(any_exists, where(any_agrees, FUSED, where(any_feasible, CONSTRAINED, NO_ANGLE)),
    # CLOSEST_POINT) as int8 arithmetic (agrees implies feasible implies exists): 4 + e - 3 f + a
    int8 = torch.int8
    source = any_exists.to(int8) + any_agrees.to(int8) - 3 * any_feasible.to(int8) + SOURCE_CLOSEST_POINT
    return z, source


def _masked_argmin(score: Tensor, mask: Tensor, dim: int = -1) -> Tensor:
    """Index of the smallest ``score`` where ``mask`` (first on ties) along ``dim``, keepdim."""
    return torch.argmin(torch.where(mask, score, float("inf")), dim=dim, keepdim=True)


def _solve_sweep(step: _Step, spacing: float) -> tuple[Tensor, Tensor]:
    """Thesis sweep: candidates ``z1 - l + k * spacing``, ``k < ceil(2 l / spacing)``; ``z, source`` shaped
    like ``step.parent_z``. The candidates run along a new leading dimension ``(K, n, M)``."""
    counts = torch.ceil(2 * step.length / spacing)
    finite_counts = counts[torch.isfinite(counts)]
    k_max = max(int(finite_counts.max().item()), 1) if finite_counts.numel() else 1
    k = torch.arange(k_max, device=counts.device).reshape(-1, *([1] * counts.dim()))  # (K, 1, 1)
    candidates = (step.parent_z - step.length).unsqueeze(0) + k.to(counts.dtype) * spacing  # (K, n, M)
    exists = (k < counts.unsqueeze(0)) & (candidates > 0)
    wide = step.widen()
    link_sq = wide.link_sq(candidates)
    error = (torch.sqrt(torch.clamp(link_sq, min=0)) - wide.length).abs()
    if step.previous_sq is None:
        feasible = exists
    else:
        theta = wide.theta(candidates, link_sq)
        # comparisons with a NaN range are False, so untested rows pass
        feasible = exists & ~(theta < wide.low) & ~(theta > wide.high)

    zm, ok = wide.measured, wide.measured_ok
    # The sweep's "roots": candidates whose length error is a local minimum among the passing ones.
    masked = torch.where(feasible, error, float("inf"))
    edge = torch.full_like(masked[:1], float("inf"))
    local_best = feasible & (masked <= torch.cat((edge, masked[:-1]))) & (masked <= torch.cat((masked[1:], edge)))
    distance = (candidates - zm).abs()
    agrees = local_best & ok & (distance <= step.agreement)
    unseen = feasible & (~ok | (candidates >= zm - step.agreement))
    preferred = torch.where(unseen.any(0, keepdim=True), unseen, feasible)
    any_agrees = agrees.any(0, keepdim=True)
    any_feasible = feasible.any(0, keepdim=True)
    # one argmin: the agreeing roots by distance, else the preferred / any candidate by length error
    allowed = torch.where(any_agrees, agrees, torch.where(any_feasible, preferred, exists))
    pick = _masked_argmin(torch.where(any_agrees, distance, error), allowed, dim=0)
    z = torch.gather(candidates, 0, pick).squeeze(0)
    z = torch.where(exists.any(0), z, float("nan"))
    source = torch.where(any_agrees, SOURCE_FUSED, torch.where(any_feasible, SOURCE_CONSTRAINED, SOURCE_NO_ANGLE)).squeeze(0)
    return z, source


def _wrist_from_palm(rays, measured_depth, measured, bone_lengths, agreement):
    """Wrist depth from the measured finger MCPs: the wrist lies on its ray at ``bone_lengths[j]``
    from every MCP ``j`` (two roots each). The root agreed on (within ``agreement``) by the most
    MCPs, at least two, wins (ties: the tighter agreement); its agreeing roots are averaged.
    Returns ``z (*,)``, ``ok (*,)``."""
    palm = list(PALM_MCP)
    mcp = rays[..., palm, :] * measured_depth[..., palm].unsqueeze(-1)  # (*, 4, 3)
    ray = rays[..., :1, :]
    length = bone_lengths[..., palm]
    a = (ray * ray).sum(-1)
    b = (ray * mcp).sum(-1)
    disc = b * b - a * ((mcp * mcp).sum(-1) - length * length)
    sq = torch.sqrt(torch.clamp(disc, min=0))  # a ray missing a sphere gives its closest point twice
    roots = torch.stack(((b - sq) / a, (b + sq) / a), dim=-1)  # (*, 4, 2)
    usable = measured[..., palm].unsqueeze(-1) & torch.isfinite(roots) & (roots > 0)
    flat = roots.flatten(-2)  # (*, 8) candidates
    flat_ok = usable.flatten(-2)
    # close[..., c, j, k]: MCP j's root k agrees with candidate c
    close = (roots.unsqueeze(-3) - flat[..., :, None, None]).abs() <= agreement
    close &= usable.unsqueeze(-3)
    support = close.any(-1).sum(-1)  # (*, 8) MCPs agreeing with each candidate
    support = torch.where(flat_ok, support, torch.zeros_like(support))
    # spread: summed distance of each MCP's nearest agreeing root; breaks ties in support
    gap = torch.where(close, (roots.unsqueeze(-3) - flat[..., :, None, None]).abs(), torch.full_like(close, float("inf"), dtype=roots.dtype))
    gap = gap.min(-1).values
    spread = torch.where(torch.isfinite(gap), gap, torch.zeros_like(gap)).sum(-1)  # (*, 8)
    most = support.max(-1, keepdim=True).values
    best = _masked_argmin(spread, flat_ok & (support == most))  # first of the tightest best-supported
    best_support = torch.gather(support, -1, best).squeeze(-1)
    chosen = torch.gather(close, -3, best[..., None, None].expand(*best.shape, 4, 2)).squeeze(-3)  # (*, 4, 2)
    # one root per MCP: the agreeing one nearest the candidate
    candidate = torch.gather(flat, -1, best).unsqueeze(-1)
    distance = torch.where(chosen, (roots - candidate).abs(), torch.full_like(roots, float("inf")))
    nearest = torch.gather(roots, -1, distance.argmin(-1, keepdim=True)).squeeze(-1)
    per_mcp = chosen.any(-1)
    total = torch.where(per_mcp, nearest, torch.zeros_like(nearest)).sum(-1)
    ok = best_support >= 2
    z = torch.where(ok, total / per_mcp.sum(-1).clamp(min=1), torch.full_like(total, float("nan")))
    return z, ok


def _keypoint_major_rays(uv: Tensor, present: Tensor, camera: PinholeCamera, keypoint_major) -> tuple[Tensor, Tensor]:
    """x and y of :func:`kernels.camera.pixel_rays` (z = 1), keypoint-major ``(21, M)``, the same
    numbers: a missing keypoint's ray through pixel (0, 0).

    Without distortion the ray is kornia's ``(u - cx) / fx, (v - cy) / fy``
    (``normalize_points_with_intrinsics``), computed here on the contiguous keypoint-major rows
    instead of the ``(*, 21, 2)`` pairs, where each op is a strided two-element inner loop (a
    fifth of the whole solve's time); with distortion, :func:`pixel_rays` itself.
    """
    if camera.has_distortion:
        rays = pixel_rays(torch.where(present.unsqueeze(-1), uv, torch.zeros_like(uv)), camera)
        return keypoint_major(rays[..., 0]), keypoint_major(rays[..., 1])
    return _pinhole_rays(keypoint_major(uv[..., 0]), keypoint_major(uv[..., 1]), keypoint_major(present), camera)


def _pinhole_rays(u: Tensor, v: Tensor, present: Tensor, camera: PinholeCamera) -> tuple[Tensor, Tensor]:
    """kornia's ``(u - cx) / fx, (v - cy) / fy`` for undistorted pixels, any shape (pixel (0, 0)
    where not ``present``)."""
    K = camera.matrix(u.dtype, u.device)
    u = torch.where(present, u, 0.0)
    v = torch.where(present, v, 0.0)
    return (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]


def _check_inputs(uv, measured_depth, confidence, bone_lengths, angle_limits):
    if uv.dim() < 2 or uv.shape[-2:] != (NUM_KEYPOINTS, 2):
        raise ValueError(f"uv must have shape (*, 21, 2), got {tuple(uv.shape)}")
    lead = uv.shape[:-2]
    for name, value in (("measured_depth", measured_depth), ("confidence", confidence)):
        if value.shape != lead + (NUM_KEYPOINTS,):
            raise ValueError(f"{name} must have shape {tuple(lead) + (21,)} to match uv, got {tuple(value.shape)}")
    if bone_lengths.shape[-1:] != (NUM_KEYPOINTS,):
        raise ValueError(f"bone_lengths must have shape (21,) or (*, 21), got {tuple(bone_lengths.shape)}")
    if angle_limits.shape != (NUM_KEYPOINTS, 2):
        raise ValueError(f"angle_limits must have shape (21, 2), got {tuple(angle_limits.shape)}")


def lift_hands(
    uv: Tensor,
    measured_depth: Tensor,
    confidence: Tensor,
    camera: PinholeCamera,
    bone_lengths: Tensor,
    angle_limits: Tensor,
    *,
    mode: str = "exact",
    sweep_step_m: float = 0.005,
    angle_margin_rad: float = 0.0,
    min_confidence: float = 0.1,
    depth_agreement_m: float = 0.015,
    fuse_measured: bool = True,
) -> LiftResult:
    """2D hand keypoints + depth to 3D joints (thesis ITP), for any batch of hands.

    Args:
        uv: ``(*, 21, 2)`` pixel coordinates (column, row) in the depth camera's image.
        measured_depth: ``(*, 21)`` z of each joint *centre* in metres as measured (surface depth
            plus the skin offset, :func:`kernels.depth.surface_to_centre`); NaN = no measurement.
        confidence: ``(*, 21)`` detector confidence in ``[0, 1]``.
        camera: intrinsics of the image ``uv`` refers to.
        bone_lengths: ``(21,)`` or ``(*, 21)`` metres; entry ``j`` is bone ``PARENT[j] -> j``
            (entry 0 unused).
        angle_limits: ``(21, 2)`` radians ``[low, high]`` of the eq. 4.7 angle at ``PARENT[j]``
            tested when placing ``j``; a NaN row means no test (the wrist->first-joint links).
        mode: ``"exact"``, ``"sweep"`` (thesis) or ``"naive"``.
        sweep_step_m: candidate spacing of the sweep in metres (thesis: 5 mm).
        angle_margin_rad: widens every range on both sides (the thesis' "margin of error").
        min_confidence: keypoints below this confidence are missing.
        depth_agreement_m: a measured depth this close to a root is evidence for that root.
        fuse_measured: use finger joints' measured depths as evidence (False: the thesis, only
            the wrist's depth is used).

    Returns:
        :class:`LiftResult` with ``points (*, 21, 3)`` metres, ``valid (*, 21)``, ``source (*, 21)``.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if not uv.is_floating_point():
        raise ValueError(f"uv must be a floating point tensor, got {uv.dtype}")
    dtype, device = uv.dtype, uv.device
    measured_depth = torch.as_tensor(measured_depth, dtype=dtype, device=device)
    confidence = torch.as_tensor(confidence, dtype=dtype, device=device)
    bone_lengths = torch.as_tensor(bone_lengths, dtype=dtype, device=device)
    angle_limits = torch.as_tensor(angle_limits, dtype=dtype, device=device)
    _check_inputs(uv, measured_depth, confidence, bone_lengths, angle_limits)
    lead = uv.shape[:-2]
    if not bool((bone_lengths[..., 1:] > 0).all()):  # NaN fails too: a bone without a length has no solution
        raise ValueError("bone_lengths[..., 1:] must be positive metres (entry 0 is unused), got NaN, 0 or negative values")
    # one length per bone for every hand: a (21, 1) column the chain walk broadcasts (the same numbers)
    shared_lengths = bone_lengths[:, None] if bone_lengths.dim() == 1 else None
    bone_lengths = torch.broadcast_to(bone_lengths, lead + (NUM_KEYPOINTS,))

    nan = float("nan")
    if mode == "naive":
        # (an .all(-1) over the pair of coordinates is a slow two-element reduction per keypoint)
        present = _finite(uv[..., 0]) & _finite(uv[..., 1]) & (confidence >= min_confidence)
        valid = present & _positive_finite(measured_depth)
        rays = pixel_rays(torch.where(present.unsqueeze(-1), uv, torch.zeros_like(uv)), camera)
        points = torch.where(valid.unsqueeze(-1), rays * measured_depth.unsqueeze(-1), nan)
        source = torch.where(valid, SOURCE_MEASURED, SOURCE_MISSING).to(torch.int8)
        return LiftResult(points, valid, source)

    low = (angle_limits[:, 0] - angle_margin_rad).unsqueeze(-1)  # (21, 1): broadcasts over hands
    high = (angle_limits[:, 1] + angle_margin_rad).unsqueeze(-1)
    # rows of a chain step whose range is NaN (no test): one look at the 21 rows per call
    untested = (torch.isnan(low) | torch.isnan(high))[:, 0].tolist()

    # On CPU the hands run in blocks of CPU_BLOCK_HANDS (each hand is solved on its own, so the
    # result does not depend on the blocks): the temporaries stay the same size for any call.
    hands = lead.numel()
    block = CPU_BLOCK_HANDS if device.type == "cpu" else max(hands, 1)
    inputs = (uv.reshape(hands, NUM_KEYPOINTS, 2), measured_depth.reshape(hands, NUM_KEYPOINTS),
              confidence.reshape(hands, NUM_KEYPOINTS), bone_lengths.reshape(hands, NUM_KEYPOINTS))
    parts = [
        _walk_chains(*(value[start:start + block] for value in inputs), shared_lengths, camera, low, high, untested,
                     mode=mode, sweep_step_m=sweep_step_m, min_confidence=min_confidence,
                     depth_agreement_m=depth_agreement_m, fuse_measured=fuse_measured)
        for start in range(0, max(hands, 1), block)
    ]
    points, valid, source = parts[0] if len(parts) == 1 else (torch.cat(field) for field in zip(*parts))
    return LiftResult(points.reshape(*lead, NUM_KEYPOINTS, 3), valid.reshape(*lead, NUM_KEYPOINTS),
                      source.reshape(*lead, NUM_KEYPOINTS))


def _walk_chains(uv, measured_depth, confidence, bone_lengths, shared_lengths, camera, low, high, untested, *, mode,
                 sweep_step_m, min_confidence, depth_agreement_m, fuse_measured) -> tuple[Tensor, Tensor, Tensor]:
    """The wrist and the chain walk of :func:`lift_hands` for ``M`` hands, hands-major inputs
    ``uv (M, 21, 2)``, ``measured_depth``, ``confidence``, ``bone_lengths (M, 21)`` (``shared_lengths``
    ``(21, 1)`` or None), ``low``, ``high (21, 1)`` with the margin, ``untested``: the 21 rows whose
    range is NaN. Returns ``points (M, 21, 3)``, ``valid``, ``source (M, 21)``."""
    # The chain walk runs keypoint-major: every per-keypoint tensor is (21, M) over the M hands, so
    # the rows of one chain step (keypoints 1+p, 5+p, ..., 17+p) are contiguous runs of M values and
    # every elementwise op vectorises (hands-major slices with a stride of 4 keypoints do not).
    hands = uv.shape[0]
    dtype, device, nan = uv.dtype, uv.device, float("nan")

    def keypoint_major(value: Tensor) -> Tensor:
        return value.flatten(1).t().contiguous()

    uv_km = keypoint_major(uv)  # (42, M): u and v of keypoint k in rows 2k and 2k + 1
    u_km, v_km = uv_km[0::2], uv_km[1::2]
    depth_km = keypoint_major(measured_depth)
    finite_uv = _finite(uv_km)
    present_km = finite_uv[0::2] & finite_uv[1::2] & keypoint_major(confidence >= min_confidence)
    measured_ok_km = _positive_finite(depth_km)

    def hands_major(value: Tensor) -> Tensor:
        return value.t()

    # ---- wrist: measured, else from the palm MCPs, else missing; (M,) over the hands
    wrist_measured = present_km[0] & measured_ok_km[0]
    wrist_z = torch.where(wrist_measured, depth_km[0], nan)
    wrist_from_palm = torch.zeros_like(wrist_measured)
    needs_palm = present_km[0] & ~measured_ok_km[0]
    if bool(needs_palm.any()):  # rare: skip the palm solve when every wrist was measured
        present = hands_major(present_km)
        rays = pixel_rays(torch.where(present.unsqueeze(-1), uv, torch.zeros_like(uv)), camera)
        palm_depth, palm_ok = _wrist_from_palm(rays, measured_depth, present & hands_major(measured_ok_km),
                                               bone_lengths, depth_agreement_m)
        wrist_from_palm = needs_palm & palm_ok.reshape(hands)
        wrist_z = torch.where(wrist_from_palm, palm_depth.reshape(hands), wrist_z)
    wrist_valid = wrist_measured | wrist_from_palm
    wrist_source = torch.where(
        wrist_measured, SOURCE_MEASURED, torch.where(wrist_from_palm, SOURCE_WRIST_FROM_PALM, SOURCE_MISSING)
    )

    wrist_z_km, wrist_valid_km = wrist_z.reshape(1, hands), wrist_valid.reshape(1, hands)
    depth_ok_km = measured_ok_km if fuse_measured else torch.zeros_like(measured_ok_km)
    lengths_km = keypoint_major(bone_lengths) if shared_lengths is None else shared_lengths
    # Rays have z = 1, so a joint is its depth times its ray and every dot product the solve needs
    # is a combination of ray dot products: the chain walk carries depths only.
    if camera.has_distortion:
        rx, ry = _keypoint_major_rays(uv, hands_major(present_km), camera, keypoint_major)
    else:
        rx, ry = _pinhole_rays(u_km, v_km, present_km, camera)
    ray_sq = rx * rx + ry * ry + 1

    # Everything that does not depend on the depths placed so far, for all chain steps at once:
    # (5 fingers, 4 steps, M) views of the keypoint-major rows 1..20 (step p of finger f is row
    # 1 + 4 f + p), and the ray dot products of each joint with its parent's and grandparent's ray.
    def chains(value: Tensor) -> Tensor:
        return value[1:].reshape(len(FINGER_CHAINS), 4, -1)

    cx, cy = chains(rx), chains(ry)
    # joint . parent: the wrist's ray for step 0, the previous step's otherwise
    joint_wrist = cx * rx[0] + cy * ry[0] + 1  # (5, 4, M): every joint's ray with the wrist's
    joint_parent_inner = cx[:, 1:] * cx[:, :-1] + cy[:, 1:] * cy[:, :-1] + 1  # (5, 3, M): steps 1-3
    joint_grand_inner = cx[:, 2:] * cx[:, :-2] + cy[:, 2:] * cy[:, :-2] + 1  # (5, 2, M): steps 2-3
    ray_sq_chain = chains(ray_sq)
    exact = mode == "exact"
    if exact:
        lengths_chain = chains(lengths_km)
        length_sq_chain = lengths_chain * lengths_chain
        seen_limit_chain = chains(depth_km) - depth_agreement_m
        unmeasured_chain = ~chains(depth_ok_km)

    # outputs, keypoint-major; each step writes its 5 rows
    depth_out = torch.empty((NUM_KEYPOINTS, hands), dtype=dtype, device=device)
    valid_out = torch.empty((NUM_KEYPOINTS, hands), dtype=torch.bool, device=device)
    source_out = torch.empty((NUM_KEYPOINTS, hands), dtype=torch.int8, device=device)
    depth_out[0], valid_out[0], source_out[0] = wrist_z, wrist_valid, wrist_source

    parent_z = wrist_z_km.expand(len(FINGER_CHAINS), hands)
    parent_valid = wrist_valid_km.expand(len(FINGER_CHAINS), hands)
    parent_sq_ray = ray_sq[:1]
    grand_z = parent_sq = previous_sq = previous_ray = previous_parent = None
    for position in range(4):  # the only loop: along the finger chains, all fingers at once
        joints = slice(1 + position, NUM_KEYPOINTS, 4)  # keypoints 1+p, 5+p, ..., 17+p
        joint_parent = joint_wrist[:, 0] if position == 0 else joint_parent_inner[:, position - 1]
        ray_parent = parent_z * joint_parent
        if position > 0:
            # A = P1 - P0 with P1 = z1 r1, P0 = z0 r0; P0 . P0 is the previous step's P1 . P1
            parent_grand = joint_wrist[:, 0] if position == 1 else joint_parent_inner[:, position - 2]
            joint_grand = joint_wrist[:, 1] if position == 1 else joint_grand_inner[:, position - 2]
            scaled_parent = parent_z * parent_sq_ray
            grand_parent = grand_z * parent_grand
            previous_sq = (scaled_parent - 2 * grand_parent) * parent_z + parent_sq
            previous_ray = ray_parent - grand_z * joint_grand
            previous_parent = parent_z * (scaled_parent - grand_parent)
        parent_sq = parent_z * parent_z * parent_sq_ray
        step = _Step(
            ray_sq=ray_sq_chain[:, position], ray_parent=ray_parent, parent_sq=parent_sq,
            parent_z=parent_z, length=lengths_km[joints],
            previous_sq=previous_sq, previous_ray=previous_ray, previous_parent=previous_parent,
            low=low[joints], high=high[joints],
            measured=depth_km[joints], measured_ok=depth_ok_km[joints], agreement=depth_agreement_m,
        )
        if exact:
            step = step._replace(
                length_sq=length_sq_chain[:, position], seen_limit=seen_limit_chain[:, position],
                unmeasured=unmeasured_chain[:, position], tested=not any(untested[joints]),
            )
            z, source = _solve_exact(step)
        else:
            z, source = _solve_sweep(step, sweep_step_m)
        # (the sweep's z is NaN or a candidate > 0; the exact z is checked for z > 0 here)
        valid = present_km[joints] & parent_valid & _positive_finite(z)
        z = torch.where(valid, z, nan)
        depth_out[joints] = z
        valid_out[joints] = valid
        source_out[joints] = source * valid  # SOURCE_MISSING (0) where not valid
        grand_z, parent_z, parent_valid, parent_sq_ray = parent_z, z, valid, ray_sq_chain[:, position]

    # ray * depth with the ray's z = 1: (x z, y z, z); NaN depth where not valid
    depth = depth_out.t()
    points = torch.stack((rx.t() * depth, ry.t() * depth, depth), dim=-1)  # (M, 21, 3)
    return points, valid_out.t().contiguous(), source_out.t().contiguous()


#: each joint's parent index, the wrist its own (a gather index; the wrist's bone is masked)
_PARENT_INDEX = [max(p, 0) for p in PARENT]


def bone_vectors(points: Tensor) -> Tensor:
    """``(*, 21, 3)`` joints to ``(*, 21, 3)`` bones ``points[j] - points[PARENT[j]]`` (entry 0 NaN)."""
    bones = points - points[..., _PARENT_INDEX, :]
    bones[..., 0, :] = float("nan")
    return bones


def bone_length_samples(
    points: Tensor,
    valid: Tensor,
    *,
    prior: Tensor | None = None,
    prior_tolerance: float = 0.5,
    min_length_m: float = 0.005,
    max_length_m: float = 0.15,
) -> Tensor:
    """The plausible bone-length samples of :func:`estimate_bone_lengths`, before its robust step.

    A sample counts when both ends of the bone are valid and its length is within
    ``[min_length_m, max_length_m]`` and, with a ``prior``, within ``prior * (1 ± prior_tolerance)``.
    Every sample depends on its own hand only, so a long session can be measured a block of frames
    at a time and the samples' columns concatenated (:func:`robust_bone_lengths` takes them).

    Args:
        points: ``(*, 21, 3)`` metres, camera frame. valid: ``(*, 21)`` bool.
        prior: optional ``(21,)`` metres.

    Returns:
        ``samples (N, 21)`` metres (``N`` = the hands of ``*``), NaN where a bone gave no sample
        (always in column 0, the wrist has no bone).
    """
    if points.dim() < 2 or points.shape[-2:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"points must have shape (*, 21, 3), got {tuple(points.shape)}")
    if valid.shape != points.shape[:-1]:
        raise ValueError(f"valid must have shape {tuple(points.shape[:-1])}, got {tuple(valid.shape)}")
    flat = points.reshape(-1, NUM_KEYPOINTS, 3)
    flat_valid = valid.reshape(-1, NUM_KEYPOINTS).to(torch.bool)
    lengths = torch.linalg.vector_norm(bone_vectors(flat), dim=-1)  # (N, 21)
    usable = flat_valid & flat_valid[:, _PARENT_INDEX] & torch.isfinite(lengths)
    usable &= (lengths >= min_length_m) & (lengths <= max_length_m)
    usable[:, 0] = False
    if prior is not None:
        prior = torch.as_tensor(prior, dtype=points.dtype, device=points.device)
        if prior.shape != (NUM_KEYPOINTS,):
            raise ValueError(f"prior must have shape (21,), got {tuple(prior.shape)}")
        usable &= (lengths - prior).abs() <= prior_tolerance * prior
    return torch.where(usable, lengths, torch.full_like(lengths, float("nan")))


def robust_bone_lengths(
    samples: Tensor | list[Tensor],
    *,
    mad_threshold: float = 3.0,
    min_rejection_m: float = 0.002,
    min_samples: int = 10,
) -> tuple[Tensor, Tensor]:
    """The robust step of :func:`estimate_bone_lengths`: per bone, samples further than
    ``mad_threshold`` robust standard deviations (1.4826 MAD, at least ``min_rejection_m``) from
    the median are rejected, and the median of the rest is the length (the lower middle one of
    an even count, as ``torch.median``).

    Args:
        samples: ``(N, 21)`` metres, NaN = no sample (:func:`bone_length_samples`), or a list of
            21 one-dimensional tensors, each bone's samples without NaN (a long session's samples
            gathered block by block take ``2 * 20`` numbers per frame at most, not ``(N, 21)``).

    Returns:
        ``lengths (21,)`` metres (NaN for bone 0 and bones with fewer than ``min_samples``
        accepted samples) and ``counts (21,)`` int64 accepted samples.
    """
    if isinstance(samples, Tensor):
        if samples.dim() != 2 or samples.shape[-1] != NUM_KEYPOINTS:
            raise ValueError(f"samples must have shape (N, 21), got {tuple(samples.shape)}")
        columns = [samples[:, j][torch.isfinite(samples[:, j])] for j in range(NUM_KEYPOINTS)]
    else:
        if len(samples) != NUM_KEYPOINTS:
            raise ValueError(f"samples must be 21 columns, got {len(samples)}")
        columns = list(samples)
    dtype, device = columns[0].dtype, columns[0].device
    lengths = torch.full((NUM_KEYPOINTS,), float("nan"), dtype=dtype, device=device)
    counts = torch.zeros(NUM_KEYPOINTS, dtype=torch.int64, device=device)
    for j in range(1, NUM_KEYPOINTS):  # one robust median per bone (20), over all its samples at once
        column = columns[j]
        if column.numel() == 0:
            continue
        median = column.median()
        spread = 1.4826 * (column - median).abs().median()
        # The floor keeps near-identical samples (spread ~ 0) instead of rejecting them on rounding.
        threshold = torch.clamp(mad_threshold * spread, min=min_rejection_m)
        inlier = column[(column - median).abs() <= threshold]
        counts[j] = inlier.numel()
        if inlier.numel() >= min_samples:
            lengths[j] = inlier.median()
    return lengths, counts


def estimate_bone_lengths(
    points: Tensor,
    valid: Tensor,
    *,
    prior: Tensor | None = None,
    prior_tolerance: float = 0.5,
    min_length_m: float = 0.005,
    max_length_m: float = 0.15,
    mad_threshold: float = 3.0,
    min_rejection_m: float = 0.002,
    min_samples: int = 10,
) -> tuple[Tensor, Tensor]:
    """Per-person bone lengths from frames where both ends of a bone were measured.

    Give the *measured* points (``naive`` lifting of surface depths) and their mask; a bone sample
    counts when both ends are valid and its length is plausible: within ``[min_length_m,
    max_length_m]`` and, with a ``prior``, within ``prior * (1 ± prior_tolerance)`` (an occluded
    end measured on the occluder gives a wildly wrong length). Samples further than
    ``mad_threshold`` robust standard deviations (1.4826 MAD), and at least ``min_rejection_m``,
    from the median are rejected, and the median of the rest is the length.
    (:func:`bone_length_samples` then :func:`robust_bone_lengths`.)

    Args:
        points: ``(*, 21, 3)`` metres, camera frame.
        valid: ``(*, 21)`` bool.
        prior: optional ``(21,)`` metres, e.g. the configured hand model.

    Returns:
        ``lengths (21,)`` metres (NaN for bone 0 and bones with fewer than ``min_samples``
        accepted samples) and ``counts (21,)`` int64 accepted samples.
    """
    samples = bone_length_samples(points, valid, prior=prior, prior_tolerance=prior_tolerance,
                                  min_length_m=min_length_m, max_length_m=max_length_m)
    return robust_bone_lengths(samples, mad_threshold=mad_threshold, min_rejection_m=min_rejection_m,
                               min_samples=min_samples)


def estimate_hand_scale(
    lengths: Tensor,
    counts: Tensor,
    prior: Tensor,
    *,
    min_bones: int = 3,
    min_length_m: float = 0.04,
    scale_range: tuple[float, float] = (0.8, 1.25),
) -> tuple[Tensor, Tensor]:
    """One size factor of the person's hand relative to the anthropometric ``prior``.

    Per-bone estimates from measured points (:func:`estimate_bone_lengths`) are biased one by one:
    a ToF camera sees the first surface, so an end that is occluded, or a knuckle seen through the
    palm's thickness, sits in front of its joint and shortens or lengthens that bone by
    centimetres. Anthropometry says the bones of one hand scale together (Buchholz et al. 1992:
    segment lengths are stable fractions of hand length), so the robust summary is a single
    factor: the median over the estimated bones of ``lengths / prior``, which individual biased
    bones cannot move much. Only bones of at least ``min_length_m`` vote (the palm's wrist->MCP
    bones, the proximal phalanges, the thumb's metacarpal): the length of a noisy difference
    vector is biased up, ``E|b + n| ~ sqrt(l^2 + 3 sigma^2)``, by 11 % for an 18 mm fingertip bone
    but < 1.5 % from 40 mm on at sigma = 4 mm of joint noise. The factor is clamped to
    ``scale_range`` (adult hands: hand length 0.16-0.22 m against the prior's 0.19 m, i.e. about
    0.85-1.15, with margin).

    Args:
        lengths: ``(21,)`` metres from :func:`estimate_bone_lengths` (NaN where not estimated).
        counts: ``(21,)`` accepted samples per bone (only used to report; NaN lengths are skipped).
        prior: ``(21,)`` metres (entry 0 unused).
        min_bones: fewer voting bones than this: no evidence, scale 1.
        min_length_m: shorter bones (by the prior) do not vote.
        scale_range: clamp of the factor.

    Returns:
        ``scale ()`` (dtype of ``prior``) and ``used (21,)`` bool, the bones that voted.
    """
    prior = torch.as_tensor(prior, dtype=lengths.dtype, device=lengths.device)
    used = torch.isfinite(lengths) & torch.isfinite(prior) & (prior >= min_length_m) & (counts > 0)
    used[0] = False
    if int(used.sum()) < min_bones:
        return torch.ones((), dtype=lengths.dtype, device=lengths.device), torch.zeros_like(used)
    ratio = (lengths[used] / prior[used]).median()
    return ratio.clamp(*scale_range), used


__all__ = [
    "estimate_hand_scale",
    "LiftResult", "lift_hands", "estimate_bone_lengths", "bone_length_samples", "robust_bone_lengths", "joint_angle", "bone_vectors", "SOURCE_NAMES",
    "SOURCE_MISSING", "SOURCE_MEASURED", "SOURCE_CONSTRAINED", "SOURCE_FUSED", "SOURCE_CLOSEST_POINT",
    "SOURCE_NO_ANGLE", "SOURCE_WRIST_FROM_PALM", "PALM_MCP", "MODES",
]
