"""Hand-model fit: every frame, hand and joint of a session lifted to 3D as one robust least-squares problem.

ITP (``kernels.itp``) solves a hand outwards from the wrist and trusts every bone of a table hand;
a real hand differs from the table bone by bone, so the chain drifts and each joint inherits its
ancestors' errors. Here the whole hand is fitted to all the evidence at once:

unknowns
    per frame and hand, each joint's viewing ray (normalised image coordinates, in pixel units)
    and its depth ``z``; per hand, the lengths of the 20 bones and of the palm's knuckle spans
    (``PALM_SPANS``), shared by all frames.
data
    * the 2D keypoint: Cauchy loss on the ray's offset from the detection, scale ``pixel_sigma_px``,
      weighted by the detector's confidence;
    * the depth measured at the keypoint (already moved from skin to joint centre): a mixture of
      "this surface is the joint" (Gaussian, ``depth_sigma_m``) and "something else":
      a surface well in front of the joint is an occluder and only says the joint lies behind it,
      a surface well behind it is the background past a thin finger. The loss is
      ``-log(exp(-r^2/2) + eps)`` with ``r`` the residual in sigmas and ``eps`` such that the two
      meet at ``occluder_sigmas`` (joint behind the surface) or ``background_sigmas`` (in front);
      a missing depth says nothing.
priors
    * bones and palm spans: ``|p_a - p_b| = length`` with ``bone_sigma_m``;
    * lengths: log-normal around the table times one free scale, ``length_log_sigma`` per edge
      (real hands differ from the table by 0.7-1.4 per bone);
    * joint angles: the eq. 4.7 angle between consecutive bones inside its range, a squared hinge
      with ``angle_sigma_rad``; fingers flex towards the palm, not backwards beyond
      ``hyperextension_rad`` (needs the hands' handedness);
    * the palm: the middle and ring knuckles near the plane of the wrist and the outer knuckles,
      ``palm_flatness_m`` (:func:`palm_flatness_energy`);
    * time: the joints' acceleration on the real timestamps, Cauchy with a scale per hand: the
      motion's RMS acceleration read off the detections (:func:`_motion_acceleration`), at least
      ``acceleration_sigma_m_s2``.

Solved by L-BFGS with a strong-Wolfe line search over all unknowns at once (autograd gives the
gradient; every term is a batched tensor expression, no loop over frames), starting from each
joint's measured depth (or exact ITP's where that depth is implausible; a hand-frame whose depths
lie beyond the hand's reach of its neighbours' starts from theirs, :func:`_hand_depth`, and a
detection no hand could reach is taken as missing, :func:`_stray_detections`):

1. a first fit with the lengths free classifies every measured depth (own surface, occluder,
   background) and gives the depth noise;
2. the lengths are estimated by the method of moments from the joints on their own surfaces (the
   fit itself would make short bones long by the noise, :func:`_moment_lengths`) and frozen;
   ``length_iterations`` rounds then alternate a fit at the frozen lengths with the moments of
   the joints that fit places on their own surfaces (:func:`_refine_lengths`: a joint hidden just
   behind a surface, where the first fit sat it, no longer counts); and how often each joint is
   hidden behind its measured surface in those fits sets its depth mixture's prior odds
   (:func:`_occlusion_prior`: a joint hidden in most frames has its occluder branch made likelier).
   Steps 1-2 run twice (``far_wrist_start``): from the measured depths and from the wrist
   behind its knuckles (:func:`_far_wrist_depth`); per hand the start whose fit has the lower
   energy is kept. A hand held out to the camera hides its wrist behind its own fingers; started
   on their surface, the wrist stays there, in front of the knuckles (the palm's mirror, which
   fits the 2D, the bones and that depth; a Leap hand seen from above: wrist 6-9 cm off);
3. the joints the data do not place restart from their finger chains with the anatomical root
   (:func:`_chain_start`), and the final fit runs.

Long sessions are solved in overlapping chunks, with steps 1-2 on frames spread over the session.
:class:`OnlineHandFit` is the same fit frame by frame for live use (a short window warm-started
from the previous frame, lengths calibrated once and frozen). With ``solver="batched"`` the solves
at fixed lengths treat each hand as its own problem (:mod:`kernels.lbfgs`: its own history and
step, one evaluation per iteration, :func:`hand_energies`): the live default, where a window's
few hundred unknowns per hand make the line search's bookkeeping, not the energy, the cost.
Offline (``fit.solver`` of ``configs/default.yaml``) it reaches the same joints in 1.7x the time
(an eager update over whole-chunk histories; ``scripts/bench_fit_speed.py --fit-variant
solver=batched``), so ``lbfgs`` stays the offline default.

Shapes: ``F`` frames (time order), ``H`` hands, 21 keypoints (``kernels.hand_model``), ``E`` edges
(``EDGES``: the 20 bones, indexed like ``PARENT``, then the palm spans). Metres, seconds, radians,
pixels; OpenCV camera frame.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import torch
from torch import Tensor

from .background import MODES as BACKGROUND_MODES
from .background import BackgroundWorker
from .camera import PinholeCamera, pixel_rays
from .hand_model import NUM_KEYPOINTS, PARENT
from .lbfgs import minimise_batched

#: knuckle-to-knuckle spans that make the palm a rigid fan (index-middle, middle-ring, ring-little,
#: index-little); not bones, but a person's palm keeps them
PALM_SPANS = ((5, 9), (9, 13), (13, 17), (5, 17))
#: ``(E, 2)`` keypoint pairs: bone ``j - 1`` joins ``PARENT[j]`` and ``j`` for j = 1..20, then the palm spans
EDGES = tuple((PARENT[j], j) for j in range(1, NUM_KEYPOINTS)) + PALM_SPANS
NUM_EDGES = len(EDGES)
#: joints with a grandparent: the eq. 4.7 angle at ``PARENT[j]`` between bone ``PARENT[j]`` and bone ``j``
ANGLE_JOINTS = tuple(j for j in range(1, NUM_KEYPOINTS) if PARENT[PARENT[j]] >= 0)

EVIDENCE_NONE = 0
EVIDENCE_MEASURED = 1
EVIDENCE_OCCLUDED = 2
EVIDENCE_UNMEASURED = 3
EVIDENCE_BACKGROUND = 4
#: per-joint evidence codes of a fitted joint (``HandFit.evidence``)
EVIDENCE_NAMES = {
    EVIDENCE_NONE: "none",  # not lifted: no 2D keypoint, or the hand is not fitted in this frame
    EVIDENCE_MEASURED: "measured",  # its measured depth is its own surface (residual within the mixture's core)
    EVIDENCE_OCCLUDED: "occluded",  # the measured surface lies in front: an occluder; placed by the model
    EVIDENCE_UNMEASURED: "unmeasured",  # 2D only, no depth at the keypoint; placed by the model
    EVIDENCE_BACKGROUND: "background",  # the measured surface lies behind: the background past the joint
}


@dataclass(frozen=True)
class FitWeights:
    """Noise scales and solver settings of :func:`fit_hands` (physical units; see the module docstring)."""

    pixel_sigma_px: float = 2.0
    depth_sigma_m: float = 0.01
    offset_sigma_m: float = 0.01
    occluder_sigmas: float = 2.0
    background_sigmas: float = 5.0
    bone_sigma_m: float = 0.004
    length_log_sigma: float = 0.15
    scale_log_sigma: float = 0.15
    angle_sigma_rad: float = math.radians(5.0)
    hyperextension_rad: float = math.radians(20.0)
    acceleration_sigma_m_s2: float = 5.0
    palm_flatness_m: float = 0.006
    min_confidence: float = 0.1
    min_keypoints: int = 5
    min_depths: int = 2
    iterations: int = 80
    solver: str = "lbfgs"
    far_wrist_start: bool = True
    length_iterations: int = 1
    length_tolerance_log: float = 0.01
    chunk_frames: int = 1024
    chunk_overlap: int = 16

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")


#: the solvers of the solves at fixed lengths (``FitWeights.solver``): ``lbfgs`` = ``torch.optim.LBFGS``
#: over every hand at once, ``batched`` = :func:`~kernels.lbfgs.minimise_batched`, each hand its own
SOLVERS = ("lbfgs", "batched")


class HandFit(NamedTuple):
    """Result of :func:`fit_hands`.

    Attributes:
        points: ``(F, H, 21, 3)`` metres, NaN where not ``valid``.
        valid: ``(F, H, 21)`` bool: fitted hand and the joint had a 2D keypoint.
        evidence: ``(F, H, 21)`` int8 ``EVIDENCE_*`` codes.
        residual_px: ``(F, H, 21)`` distance of the fitted joint's projection from the detection, pixels (NaN: none).
        residual_depth_m: ``(F, H, 21)`` fitted minus measured joint depth, metres (NaN: no depth).
        sigma_m: ``(F, H, 21)`` a 1-sigma position uncertainty per joint from its evidence, metres (NaN invalid).
        lengths: ``(H, E)`` fitted edge lengths, metres (``EDGES`` order).
        fitted: ``(F, H)`` bool, hand-frames that had enough evidence to be fitted.
        motion_sigma_m_s2: ``(H,)`` the motion prior's scale per hand the fit used, m/s^2.
        handedness: ``(H,)`` +1 / -1 the palm side the flexion prior used (0: none).
        occluder_k: ``(H, 21)`` the depth mixture's switch point per hand and joint the fit used
            (:func:`_occlusion_prior`; ``weights.occluder_sigmas`` where not estimated).
        far_wrist: ``(H,)`` bool, the hands whose calibration kept the start with the wrist behind
            the knuckles (``weights.far_wrist_start``; None where no calibration ran).
        energy: ``(F, H)`` the energy per hand-frame at the final solution (:func:`_frame_energy`,
            in units of squared noise scales; a chunk's, before its overlap is blended), 0 where
            not fitted: two solves of the same detections compare by it.
    """

    points: Tensor
    valid: Tensor
    evidence: Tensor
    residual_px: Tensor
    residual_depth_m: Tensor
    sigma_m: Tensor
    lengths: Tensor
    fitted: Tensor
    motion_sigma_m_s2: Tensor
    handedness: Tensor
    occluder_k: Tensor | None = None
    far_wrist: Tensor | None = None
    energy: Tensor | None = None


#: the :class:`HandFit` fields with frames first
PER_FRAME_FIELDS = ("points", "valid", "evidence", "residual_px", "residual_depth_m", "sigma_m", "fitted")


def _frames(fit: HandFit, rows: slice) -> HandFit:
    """The frames ``rows`` of ``fit`` (frames axis kept); the per-hand fields whole (by name: a
    window of ``H`` frames has the lengths' shape)."""
    fields = {name: getattr(fit, name)[rows] for name in PER_FRAME_FIELDS}
    if fit.energy is not None:
        fields["energy"] = fit.energy[rows]
    return fit._replace(**fields)


def _frame_of(fit: HandFit, index: int) -> HandFit:
    """One frame of ``fit`` (frames axis kept, length 1), as :func:`_frames`."""
    return _frames(fit, slice(index, index + 1 if index != -1 else None))


def edge_lengths_from_bones(bone_lengths: Tensor, palm_spans: Tensor) -> Tensor:
    """``(*, 21)`` bone lengths (entry 0 unused) and ``(*, 4)`` palm spans -> ``(*, E)`` edge lengths."""
    return torch.cat((bone_lengths[..., 1:], palm_spans), dim=-1)


def table_palm_spans(bone_lengths: Tensor, lateral_m: tuple[float, float, float, float] = (-0.021, 0.0, 0.018, 0.034)) -> Tensor:
    """Knuckle spans of a flat palm from the wrist->MCP bones and the knuckles' lateral offsets.

    Args:
        bone_lengths: ``(*, 21)`` metres; entries 5, 9, 13, 17 are the wrist->MCP distances.
        lateral_m: each MCP's offset across the hand from the middle finger's axis (index, middle,
            ring, little; the hand model's source, ``configs/default.yaml``).

    Returns:
        ``(*, 4)`` metres, ``PALM_SPANS`` order.
    """
    lateral = torch.tensor(lateral_m, dtype=bone_lengths.dtype, device=bone_lengths.device)
    radial = bone_lengths[..., [5, 9, 13, 17]]
    along = torch.sqrt((radial ** 2 - lateral ** 2).clamp(min=1e-8))
    mcp = torch.stack((lateral.expand_as(along), along), dim=-1)  # (*, 4, 2) in the palm plane
    pairs = [(0, 1), (1, 2), (2, 3), (0, 3)]
    return torch.stack([torch.linalg.vector_norm(mcp[..., a, :] - mcp[..., b, :], dim=-1) for a, b in pairs], dim=-1)


_INDEX = {
    "edge_a": [e[0] for e in EDGES], "edge_b": [e[1] for e in EDGES],
    "angle_j": list(ANGLE_JOINTS), "angle_p": [PARENT[j] for j in ANGLE_JOINTS],
    "angle_g": [PARENT[PARENT[j]] for j in ANGLE_JOINTS],
}
_INDEX_CACHE: dict[tuple[str, torch.device], Tensor] = {}


def _take(points: Tensor, name: str) -> Tensor:
    """``points[..., _INDEX[name], :]`` by ``index_select`` (much cheaper than list indexing, and its
    gradient an ``index_add``)."""
    if torch.compiler.is_compiling():
        # a constant of the traced graph: a tensor made while tracing must not reach the cache
        # (under torch.func's transforms it is a wrapper that inductor cannot read back:
        # "Cannot access storage of TensorWrapper" where a compiled gradient was the first call)
        return points.index_select(-2, torch.tensor(_INDEX[name], dtype=torch.long, device=points.device))
    key = (name, points.device)
    if key not in _INDEX_CACHE:
        _INDEX_CACHE[key] = torch.tensor(_INDEX[name], dtype=torch.long, device=points.device)
    return points.index_select(-2, _INDEX_CACHE[key])


# ---------------------------------------------------------------------------- energy terms
# Each term returns per-element energies (halved squared residuals in sigmas, or a robust
# version of them), so they can be inspected, summed with masks and gradient-checked one by one.

def reprojection_energy(ray_px: Tensor, observed_px: Tensor, weight: Tensor, sigma_px: float) -> Tensor:
    """Cauchy loss of the joints' rays against the detections.

    Args:
        ray_px: ``(*, 21, 2)`` fitted normalised image coordinates times the focal lengths (pixels).
        observed_px: ``(*, 21, 2)`` the detections in the same units (finite where ``weight > 0``).
        weight: ``(*, 21)`` confidence weights, 0 where not observed.
        sigma_px: noise scale.

    Returns:
        ``(*, 21)`` energies ``weight * log(1 + e^2 / (2 sigma^2))``.
    """
    squared = ((ray_px - observed_px) ** 2).sum(-1) / (sigma_px ** 2)
    return weight * torch.log1p(0.5 * squared)


def depth_energy(z: Tensor, measured: Tensor, has_depth: Tensor, sigma_m: float,
                 occluder_sigmas: float, background_sigmas: float) -> Tensor:
    """Visibility-aware depth loss: the measured surface is the joint, an occluder, or the background.

    Args:
        z: ``(*, 21)`` fitted joint depths, metres.
        measured: ``(*, 21)`` measured joint-centre depths, metres (finite where ``has_depth``).
        has_depth: ``(*, 21)`` bool.
        sigma_m: depth noise of a surface that is the joint.
        occluder_sigmas: residual (joint behind the surface) at which "occluder" becomes likelier;
            a float or a tensor broadcast with ``z`` (e.g. ``(H, 21)`` per hand and joint).
        background_sigmas: residual (joint in front of the surface) at which "background" does.

    Returns:
        ``(*, 21)`` energies, 0 at a perfect match and where there is no depth, bounded by
        ``k^2 / 2 + log 2`` on each side (robust: a far surface stops pulling).
    """
    r = (z - measured) / sigma_m
    k = torch.where(r > 0, torch.as_tensor(occluder_sigmas, dtype=z.dtype, device=z.device),
                    torch.as_tensor(background_sigmas, dtype=z.dtype, device=z.device))
    eps = torch.exp(-0.5 * k * k)
    energy = -torch.log(torch.exp(-0.5 * r * r) + eps) + torch.log1p(eps)
    return torch.where(has_depth, energy, torch.zeros_like(energy))


def edge_energy(points: Tensor, lengths: Tensor, sigma_m: float) -> Tensor:
    """``(*, 21, 3)`` joints and ``(*, E)`` lengths -> ``(*, E)`` energies ``(|p_a - p_b| - l)^2 / (2 sigma^2)``."""
    a = _take(points, "edge_a")
    b = _take(points, "edge_b")
    distance = torch.sqrt(((a - b) ** 2).sum(-1) + 1e-12)
    return 0.5 * ((distance - lengths) / sigma_m) ** 2


def length_prior_energy(log_lengths: Tensor, log_prior: Tensor, log_scale: Tensor, sigma: float, scale_sigma: float) -> Tensor:
    """Per-person lengths near the table times one scale.

    Args:
        log_lengths: ``(H, E)`` log metres. log_prior: ``(E,)`` log metres of the table hand.
        log_scale: ``(H,)`` the person's overall size relative to the table (log).
        sigma: per-edge freedom (log). scale_sigma: freedom of the overall scale (log).

    Returns:
        ``(H, E + 1)`` energies (the last column is the scale's).
    """
    per_edge = 0.5 * ((log_lengths - log_prior - log_scale[..., None]) / sigma) ** 2
    return torch.cat((per_edge, 0.5 * (log_scale[..., None] / scale_sigma) ** 2), dim=-1)


def joint_angles(points: Tensor) -> Tensor:
    """``(*, 21, 3)`` joints -> ``(*, len(ANGLE_JOINTS))`` eq. 4.7 angles at ``PARENT[j]``, radians in [0, pi].

    Uses ``atan2(|a x b|, a . b)`` with a smoothed norm so the gradient exists at a straight finger.
    """
    parent = _take(points, "angle_p")
    previous = parent - _take(points, "angle_g")
    link = _take(points, "angle_j") - parent
    cross = torch.linalg.cross(previous, link, dim=-1)
    sine = torch.sqrt((cross ** 2).sum(-1) + 1e-14)
    return torch.atan2(sine, (previous * link).sum(-1))


def angle_energy(points: Tensor, limits: Tensor, sigma_rad: float) -> Tensor:
    """Squared hinge outside each joint's range.

    Args:
        points: ``(*, 21, 3)``. limits: ``(21, 2)`` radians (row ``j``: the angle tested when placing
            ``j``, NaN rows untested; ``tensorpipe.hand.angle_limits_tensor``).

    Returns:
        ``(*, len(ANGLE_JOINTS))`` energies.
    """
    theta = joint_angles(points)
    rows = limits[list(ANGLE_JOINTS)].to(theta)
    low = torch.nan_to_num(rows[:, 0], nan=-math.inf)
    high = torch.nan_to_num(rows[:, 1], nan=math.inf)
    excess = torch.relu(theta - high) + torch.relu(low - theta)
    return 0.5 * (excess / sigma_rad) ** 2


#: finger joints (index to little) whose bend is a flexion about the palm's lateral axis: the
#: MCP (placing the proximal phalanx), PIP and DIP
FLEXION_JOINTS = tuple(j for j in ANGLE_JOINTS if j >= 6)
#: a relaxed hand's finger joints flex by about 20 deg; the pull towards it is wide (45 deg)
REST_FLEXION_RAD = math.radians(20.0)
REST_SIGMA_RAD = math.radians(45.0)
_INDEX.update(flex_j=list(FLEXION_JOINTS), flex_p=[PARENT[j] for j in FLEXION_JOINTS],
              flex_g=[PARENT[PARENT[j]] for j in FLEXION_JOINTS])


def palm_side_bend(points: Tensor, handedness: Tensor) -> Tensor:
    """Sine of each finger joint's bend towards the palm side (negative = hyperextension).

    The palm normal ``(p5 - p0) x (p17 - p0)`` points out of the palm of a right hand and out of
    the back of a left one (a mirror image), so ``handedness`` (+1 right, -1 left) orients it.

    Args:
        points: ``(..., H, 21, 3)``. handedness: ``(H,)`` +1 right hand, -1 left hand.

    Returns:
        ``(..., H, len(FLEXION_JOINTS))``: the component of each bone across its parent bone,
        along the palm-side normal, over the bone's length.
    """
    normal = torch.linalg.cross(points[..., 5, :] - points[..., 0, :], points[..., 17, :] - points[..., 0, :], dim=-1)
    normal = normal * handedness.to(points).unsqueeze(-1) / torch.sqrt((normal ** 2).sum(-1, keepdim=True) + 1e-12)
    parent = _take(points, "flex_p")
    previous = parent - _take(points, "flex_g")
    link = _take(points, "flex_j") - parent
    along = previous / torch.sqrt((previous ** 2).sum(-1, keepdim=True) + 1e-12)
    across = link - (link * along).sum(-1, keepdim=True) * along
    return (across * normal.unsqueeze(-2)).sum(-1) / torch.sqrt((link ** 2).sum(-1) + 1e-12)


def flexion_energy(points: Tensor, handedness: Tensor, hyperextension_rad: float, sigma_rad: float) -> Tensor:
    """Fingers flex towards the palm: a squared hinge on bends beyond ``hyperextension_rad`` the other way.

    The eq. 4.7 angle is unsigned, so a finger bent towards the palm and the same finger bent as
    far backwards pass the same range test; with only the 2D keypoints (an occluded or unmeasured
    finger) the two are mirror solutions along the viewing ray. Anatomy breaks the tie.

    Args:
        points: ``(..., H, 21, 3)``. handedness: ``(H,)`` +1 right, -1 left.

    Returns:
        ``(..., H, len(FLEXION_JOINTS))`` energies.
    """
    bend = palm_side_bend(points, handedness)
    excess = torch.relu(-bend - math.sin(hyperextension_rad))
    # and a weak pull towards a relaxed hand's flexion (REST_FLEXION_RAD, wide): where nothing
    # else decides (a finger without depth starts in the palm's plane) it tips the finger palm-wards
    rest = (bend - math.sin(REST_FLEXION_RAD)) / math.sin(REST_SIGMA_RAD)
    return 0.5 * (excess / math.sin(sigma_rad)) ** 2 + 0.5 * rest ** 2


def palm_flatness_energy(points: Tensor, sigma_m: float) -> Tensor:
    """The palm is nearly flat: the middle and ring knuckles (9, 13) near the plane of the wrist and
    the index and little knuckles (0, 5, 17).

    The metacarpals are one near-rigid fan; the transverse metacarpal arch lifts the middle
    knuckles by a few millimetres (more in a cupped hand), so the prior is soft. Without it, a
    knuckle hidden by its own flexed proximal phalanx (the surface there is the phalanx, ~2 cm in
    front) bends the palm towards the camera, and the palm frame with it.

    Args:
        points: ``(*, 21, 3)``. sigma_m: the knuckles' spread about the plane.

    Returns:
        ``(*, 2)`` energies of knuckles 9 and 13.
    """
    wrist = points[..., 0, :]
    normal = torch.linalg.cross(points[..., 5, :] - wrist, points[..., 17, :] - wrist, dim=-1)
    normal = normal / torch.sqrt((normal ** 2).sum(-1, keepdim=True) + 1e-12)
    offset = ((points[..., [9, 13], :] - wrist.unsqueeze(-2)) * normal.unsqueeze(-2)).sum(-1)
    return 0.5 * (offset / sigma_m) ** 2


def acceleration_energy(points: Tensor, timestamps: Tensor, active: Tensor, sigma_m_s2: float | Tensor) -> Tensor:
    """Smooth motion on the real clock: Cauchy loss on the joints' second differences over time.

    Args:
        points: ``(F, H, 21, 3)`` frames first, time order. timestamps: ``(F,)`` seconds, increasing
            (a triple with a repeated or decreasing time has no term).
        active: ``(F, H)`` bool, frames where the hand is fitted (a term needs three active frames).
        sigma_m_s2: acceleration scale, or a tensor broadcasting against ``(H, 21)`` (per hand: ``(H, 1)``).

    Returns:
        ``(F - 2, H, 21)`` energies (frame ``i`` of the result is centred on frame ``i + 1``).
    """
    if points.shape[0] < 3:
        return points.new_zeros((0,) + points.shape[1:-1])
    dt0 = (timestamps[1:-1] - timestamps[:-2]).to(points)
    dt1 = (timestamps[2:] - timestamps[1:-1]).to(points)
    # a repeated or out-of-order timestamp says nothing about the motion: no term (and a safe
    # step, so no infinity reaches the gradient through the masked term)
    forward = (dt0 > 0) & (dt1 > 0)
    dt0, dt1 = torch.where(forward, dt0, 1.0), torch.where(forward, dt1, 1.0)
    shape = (-1,) + (1,) * (points.dim() - 1)
    v0 = (points[1:-1] - points[:-2]) / dt0.view(shape)
    v1 = (points[2:] - points[1:-1]) / dt1.view(shape)
    acceleration = 2 * (v1 - v0) / (dt0 + dt1).view(shape)
    # Cauchy: most of a hand's motion is smooth, with heavy-tailed bursts (a clap, a flick)
    energy = torch.log1p(0.5 * (acceleration ** 2).sum(-1) / sigma_m_s2 ** 2)
    forward = forward.view(-1, *([1] * (active.dim() - 1)))
    both = (active[:-2] & active[1:-1] & active[2:] & forward).unsqueeze(-1)
    return torch.where(both, energy, torch.zeros_like(energy))


# ---------------------------------------------------------------------------- problem
@dataclass
class _Problem:
    """Fixed data of one solve (one chunk), all ``(F, H, 21, ...)`` unless noted."""

    observed_px: Tensor  # (F, H, 21, 2) detections as normalised coordinates x focal lengths
    weight: Tensor  # (F, H, 21) confidence weights, 0 unobserved
    measured: Tensor  # (F, H, 21) joint-centre depth, 0 where none
    has_depth: Tensor  # (F, H, 21)
    timestamps: Tensor  # (F,)
    active: Tensor  # (F, H)
    focal: Tensor  # (2,) fx, fy
    z_unit: Tensor  # () metres per unit of the depth parameter (about one pixel sideways); a tensor, so a
    #                 compiled energy (:func:`compiled_energy`) does not specialise on its value
    limits: Tensor  # (21, 2)
    log_prior: Tensor  # (E,)
    handedness: Tensor | None  # (H,) +1 right, -1 left; None: no flexion-side prior
    acceleration_sigma: Tensor | None = None  # (H,) m/s^2 per hand; None: the weights' own
    occluder_k: Tensor | None = None  # (H, 21) occluder_sigmas per hand and joint; None: the weights' own


def _points(rays_px: Tensor, depth_units: Tensor, problem: _Problem) -> Tensor:
    z = depth_units * problem.z_unit
    xy = rays_px / problem.focal * z.unsqueeze(-1)
    return torch.cat((xy, z.unsqueeze(-1)), dim=-1)


def _occluder_k(problem: _Problem, w: FitWeights) -> Tensor | float:
    """The residual (in depth sigmas, joint behind its surface) at which "occluder" becomes likelier
    than "own surface": ``(H, 21)`` per hand and joint (:func:`_occlusion_prior`) or the weights' one."""
    return w.occluder_sigmas if problem.occluder_k is None else problem.occluder_k


#: how often a joint is hidden that ``FitWeights.occluder_sigmas`` is the mixture's switch point for
#: (``configs/default.yaml``: fingers over the palm, by a surface within ~10 cm in front: p ~ 0.3)
OCCLUSION_RATE = 0.3
#: pseudo-frames at OCCLUSION_RATE with which a session's own rate is shrunk (few frames: the default)
OCCLUSION_PSEUDO_FRAMES = 4.0


def _occlusion_prior(rays_px: Tensor, depth_units: Tensor, problem: _Problem, w: FitWeights) -> Tensor:
    """``(H, 21)`` each joint's switch point between "own surface" and "occluder", from how often a
    fit of the session's frames finds it behind its measured surface.

    The depth mixture's weights are the prior odds of a joint being hidden; ``occluder_sigmas``
    holds them for a joint hidden in ``OCCLUSION_RATE`` of frames. A session's own rate per hand
    and joint (occluded over measured frames, shrunk towards that rate by
    ``OCCLUSION_PSEUDO_FRAMES``) moves the switch point by the log odds:
    ``k^2 = k0^2 - 2 log(odds(rate) / odds(OCCLUSION_RATE))``. Only downwards: a fit counts as its
    own surface every hidden joint it left sitting on its occluder, so the rate it finds is a lower
    bound and can say a joint is hidden more often than the default, never less (a wrist behind its
    own palm, seen from above, is hidden in most frames; k 2 -> ~1).
    """
    points = _points(rays_px, depth_units, problem)
    residual = (points[..., 2] - problem.measured) / w.depth_sigma_m
    measured = problem.has_depth & problem.active.unsqueeze(-1)
    hidden = measured & (residual > w.occluder_sigmas)
    rate = (hidden.sum(0).to(points.dtype) + OCCLUSION_RATE * OCCLUSION_PSEUDO_FRAMES) / (
        measured.sum(0).to(points.dtype) + OCCLUSION_PSEUDO_FRAMES)
    rate = rate.clamp(OCCLUSION_RATE, 0.98)
    odds = rate / (1 - rate) / (OCCLUSION_RATE / (1 - OCCLUSION_RATE))
    k_sq = (w.occluder_sigmas ** 2 - 2 * torch.log(odds)).clamp(min=0.25)
    return torch.sqrt(k_sq)  # (H, 21), at most occluder_sigmas


class _Calibration(NamedTuple):
    """What :func:`fit_hands`' calibration (steps 1-2) found from one start."""

    rays_px: Tensor  # (F, H, 21, 2) the last calibration fit, over its frames
    depth_units: Tensor  # (F, H, 21)
    log_lengths: Tensor  # (H, E) log metres
    handedness: Tensor | None  # (H,)
    motion_sigma: Tensor  # (H,) m/s^2
    occluder_k: Tensor  # (H, 21)
    energy: Tensor  # (H,) of the last fit, per hand (:func:`_frame_energy` summed over its frames)

    def choose(self, pick: Tensor, other: "_Calibration") -> "_Calibration":
        """Per hand ``other``'s where ``pick (H,)``, else this one's."""
        def one(name: str, mine: Tensor | None, theirs: Tensor | None) -> Tensor | None:
            if mine is None:
                return None
            axis = 1 if name in ("rays_px", "depth_units") else 0  # frames first, or per hand
            shape = [1] * mine.dim()
            shape[axis] = -1
            return torch.where(pick.view(shape), theirs, mine)
        return _Calibration(*(one(name, a, b) for name, a, b in zip(self._fields, self, other)))


def _terms(rays_px: Tensor, points: Tensor, lengths: Tensor, problem: _Problem, w: FitWeights,
           depth_sigma_m: float) -> list[tuple[Tensor, bool]]:
    """Every energy term but the motion prior's and the lengths' prior, each ``(F, H, ...)`` with
    whether it counts only in fitted hand-frames (``problem.active``): the 2D and depth data, then
    the bones, angles, palm and flexion priors."""
    terms = [(reprojection_energy(rays_px, problem.observed_px, problem.weight, w.pixel_sigma_px), False),
             (depth_energy(points[..., 2], problem.measured, problem.has_depth, depth_sigma_m,
                           _occluder_k(problem, w), w.background_sigmas), False),
             (edge_energy(points, lengths, w.bone_sigma_m), True),
             (angle_energy(points, problem.limits, w.angle_sigma_rad), True)]
    if w.palm_flatness_m > 0:
        terms.append((palm_flatness_energy(points, w.palm_flatness_m), True))
    if problem.handedness is not None:
        terms.append((flexion_energy(points, problem.handedness, w.hyperextension_rad, w.angle_sigma_rad), True))
    return terms


def _motion_terms(points: Tensor, problem: _Problem, w: FitWeights) -> Tensor:
    """``(F - 2, H, 21)`` the motion prior's energies (frame ``i`` centred on frame ``i + 1``)."""
    sigma_a = w.acceleration_sigma_m_s2 if problem.acceleration_sigma is None else problem.acceleration_sigma.view(-1, 1)
    return acceleration_energy(points, problem.timestamps, problem.active, sigma_a)


def _frame_energy(rays_px: Tensor, depth_units: Tensor, log_lengths: Tensor, problem: _Problem, w: FitWeights) -> Tensor:
    """``(F, H)`` :func:`_energy` at frozen lengths per hand-frame (an acceleration term counts to its middle frame)."""
    points = _points(rays_px, depth_units, problem)
    total = torch.zeros(problem.active.shape, dtype=points.dtype, device=points.device)
    for energy, fitted_only in _terms(rays_px, points, torch.exp(log_lengths), problem, w, w.depth_sigma_m):
        per_frame = energy.reshape(*total.shape, -1).sum(-1)
        total = total + (torch.where(problem.active, per_frame, 0.0) if fitted_only else per_frame)
    if points.shape[0] >= 3:
        total = total + torch.nn.functional.pad(_motion_terms(points, problem, w).sum(-1), (0, 0, 1, 1))
    return total


def _far_wrist_depth(observed_px: Tensor, observed: Tensor, depth_units: Tensor, focal: Tensor, z_unit: Tensor,
                     prior_lengths: Tensor) -> Tensor:
    """Start depths with the wrist behind its knuckles: the far root of its metacarpals.

    The wrist lies on its ray at its metacarpal's length from each knuckle (at its start depth),
    a quadratic in ``z`` with two mirror roots; the far one per knuckle, their median over the
    four. The thumb's CMC, a few cm from the wrist, starts beside it. Hand-frames without the
    wrist or a knuckle in 2D keep their start.

    Args:
        observed_px: ``(F, H, 21, 2)`` the detections (normalised coordinates x focal lengths).
        observed: ``(F, H, 21)`` bool. depth_units: ``(F, H, 21)`` the start (units of ``z_unit``).
        focal: ``(2,)``. z_unit: metres per depth unit. prior_lengths: ``(E,)`` metres.

    Returns:
        ``(F, H, 21)`` depth units.
    """
    rays = torch.cat((observed_px / focal, torch.ones_like(observed_px[..., :1])), dim=-1)  # z = 1 rays
    knuckles = [5, 9, 13, 17]  # PARENT[k] == 0: bone k - 1 is the wrist's metacarpal to k
    knuckle_points = rays[..., knuckles, :] * (depth_units[..., knuckles] * z_unit).unsqueeze(-1)
    wrist_ray = rays[..., :1, :]
    a = (wrist_ray ** 2).sum(-1)
    b = (wrist_ray * knuckle_points).sum(-1)
    c = (knuckle_points ** 2).sum(-1) - prior_lengths[[k - 1 for k in knuckles]] ** 2
    far = (b + torch.sqrt((b * b - a * c).clamp(min=0))) / a  # (F, H, 4) metres; the closest point if it misses
    far = torch.where(observed[..., knuckles] & observed[..., :1], far, float("nan"))
    wrist = torch.nanmedian(far, dim=-1).values / z_unit
    known = torch.isfinite(wrist)
    depth_units = depth_units.clone()
    for joint in (0, 1):
        depth_units[..., joint] = torch.where(known, wrist, depth_units[..., joint])
    return depth_units


def _counted_energies(rays_px: Tensor, depth_units: Tensor, log_lengths: Tensor, problem: _Problem, w: FitWeights,
                      depth_sigma_m: float) -> list[Tensor]:
    """Every term's energies as they count (:func:`_terms`, the fitted-only ones 0 outside
    ``problem.active``; then :func:`_motion_terms`), each ``(F, H, ...)`` (motion ``(F - 2, H, 21)``)
    at the lengths ``exp(log_lengths)``: what :func:`_energy` and :func:`hand_energies` sum."""
    points = _points(rays_px, depth_units, problem)
    active = problem.active.unsqueeze(-1)
    counted = [torch.where(active, energy, 0.0) if fitted_only else energy
               for energy, fitted_only in _terms(rays_px, points, torch.exp(log_lengths), problem, w, depth_sigma_m)]
    return counted + [_motion_terms(points, problem, w)]


def _energy(rays_px: Tensor, depth_units: Tensor, log_lengths: Tensor, log_scale: Tensor, problem: _Problem,
            w: FitWeights, depth_sigma_m: float, free_lengths: bool) -> Tensor:
    """The whole energy (the module docstring's terms, :func:`_terms` and :func:`_motion_terms`),
    with free lengths their prior too."""
    total = 0.0
    for energy in _counted_energies(rays_px, depth_units, log_lengths, problem, w, depth_sigma_m):
        total = total + energy.sum()
    if free_lengths:
        total = total + length_prior_energy(log_lengths, problem.log_prior, log_scale, w.length_log_sigma,
                                            w.scale_log_sigma).sum()
    return total


@functools.cache
def compiled_energy():
    """:func:`_energy` through ``torch.compile`` (inductor), built once per process.

    The energy is a few hundred small tensor operations; on a window of a few frames (the online
    fit) their dispatch is all the cost, and the compiled forward and backward are about 10x
    faster (2.0 -> 0.19 ms for 6 frames x 2 hands on one CPU thread). Compiling takes tens of
    seconds per input shape (the shapes are fixed: ``dynamic=False``), so it pays only where one
    shape is solved many times; it needs the C++ compiler inductor uses (:meth:`OnlineHandFit.warm_up`
    falls back to the plain energy where it fails).
    """
    return torch.compile(_energy, dynamic=False)


def energy_and_gradient(rays_px: Tensor, depth_units: Tensor, log_lengths: Tensor, log_scale: Tensor,
                        problem: _Problem, w: FitWeights, depth_sigma_m: float) -> tuple[tuple[Tensor, Tensor], Tensor]:
    """``((d E / d rays_px, d E / d depth_units), E)`` of :func:`_energy` with the lengths fixed, by
    ``torch.func.grad_and_value``: under ``torch.compile`` (:func:`compiled_energy_and_gradient`) the
    forward and the backward are one graph, with no autograd engine between them."""
    def energy(rays: Tensor, depths: Tensor) -> Tensor:
        return _energy(rays, depths, log_lengths, log_scale, problem, w, depth_sigma_m, False)

    return torch.func.grad_and_value(energy, argnums=(0, 1))(rays_px, depth_units)


@functools.cache
def compiled_energy_and_gradient():
    """:func:`energy_and_gradient` through ``torch.compile``, built once per process, for the
    online fit's final solves (:func:`_minimise` with :func:`compiled_energy` and fixed lengths).

    One compiled call per evaluation instead of the compiled forward, autograd's engine and the
    compiled backward: 0.16 against 0.29 ms an evaluation for 6 frames x 4 hands on one CPU thread,
    the same energy and gradient to the bit there; an online step 1.17x faster (two lifts stepped
    alternately in one process), its joints as near the offline fit (``scripts/bench_live.py
    --fit-sweep 10x6x0``: 11.4 against 11.5 mm). The first pass of a window (no palm-side prior)
    keeps the compiled forward and autograd's backward.
    """
    return torch.compile(energy_and_gradient, dynamic=False)


def hand_energies(rays_px: Tensor, depth_units: Tensor, log_lengths: Tensor, problem: _Problem, w: FitWeights,
                  depth_sigma_m: float) -> Tensor:
    """``(H,)`` :func:`_energy` at fixed lengths, per hand (each hand's terms summed over its frames
    and joints): the hands are independent problems, which :func:`minimise_batched` solves apart."""
    total = 0.0
    for energy in _counted_energies(rays_px, depth_units, log_lengths, problem, w, depth_sigma_m):
        total = total + energy.sum(dim=[d for d in range(energy.dim()) if d != 1])  # all but the hands' axis
    return total


def hand_energies_and_gradient(rays_px: Tensor, depth_units: Tensor, log_lengths: Tensor, problem: _Problem,
                               w: FitWeights, depth_sigma_m: float) -> tuple[tuple[Tensor, Tensor], Tensor]:
    """``((d E / d rays_px, d E / d depth_units), E (H,))`` of :func:`hand_energies` (``E``'s sum
    differentiated: a hand's gradient is its own energy's), by ``torch.func.grad_and_value``."""
    def total(rays: Tensor, depths: Tensor) -> tuple[Tensor, Tensor]:
        per_hand = hand_energies(rays, depths, log_lengths, problem, w, depth_sigma_m)
        return per_hand.sum(), per_hand

    gradient, (_, per_hand) = torch.func.grad_and_value(total, argnums=(0, 1), has_aux=True)(rays_px, depth_units)
    return gradient, per_hand


def _flatten_per_hand(rays_px: Tensor, depth_units: Tensor) -> Tensor:
    """``(H, F * 21 * 3)``: each hand's rays ``(F, H, 21, 2)`` then depths ``(F, H, 21)``, in a row."""
    H = rays_px.shape[1]
    return torch.cat((rays_px.transpose(0, 1).reshape(H, -1), depth_units.transpose(0, 1).reshape(H, -1)), -1)


def _unflatten_per_hand(x: Tensor, F: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """:func:`_flatten_per_hand`'s inverse, in ``dtype``: ``(rays_px (F, H, 21, 2), depth_units (F, H, 21))``."""
    H = x.shape[0]
    rays = x[:, :F * NUM_KEYPOINTS * 2].reshape(H, F, NUM_KEYPOINTS, 2).transpose(0, 1)
    depths = x[:, F * NUM_KEYPOINTS * 2:].reshape(H, F, NUM_KEYPOINTS).transpose(0, 1)
    return rays.to(dtype).contiguous(), depths.to(dtype).contiguous()


def flat_hand_energies_and_gradient(x: Tensor, log_lengths: Tensor, problem: _Problem, w: FitWeights,
                                    depth_sigma_m: float) -> tuple[Tensor, Tensor]:
    """``(E (H,), d E / d x (H, n))`` of :func:`hand_energies` at the variables ``x``
    (:func:`_flatten_per_hand`'s rows, any float dtype; evaluated in the problem's), both in ``x``'s dtype."""
    rays_px, depth_units = _unflatten_per_hand(x, problem.active.shape[0], problem.observed_px.dtype)
    (ray_gradient, depth_gradient), energy = hand_energies_and_gradient(rays_px, depth_units, log_lengths, problem, w,
                                                                        depth_sigma_m)
    return energy.to(x.dtype), _flatten_per_hand(ray_gradient, depth_gradient).to(x.dtype)


def flat_hand_energies_by_autograd(x: Tensor, log_lengths: Tensor, problem: _Problem, w: FitWeights,
                                   depth_sigma_m: float) -> tuple[Tensor, Tensor]:
    """:func:`flat_hand_energies_and_gradient` by autograd's engine: the same numbers, and uncompiled
    about 3x faster than ``torch.func``'s transform (whose wrappers every eager operation pays)."""
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        rays_px, depth_units = _unflatten_per_hand(x, problem.active.shape[0], problem.observed_px.dtype)
        energy = hand_energies(rays_px, depth_units, log_lengths, problem, w, depth_sigma_m)
        (gradient,) = torch.autograd.grad(energy.sum(), x)
    return energy.detach().to(x.dtype), gradient


@functools.cache
def compiled_hand_energies_and_gradient():
    """:func:`flat_hand_energies_and_gradient` through ``torch.compile`` (the unflattening, the
    forward and the backward one graph), built once per process: the online fit's evaluation with
    ``FitWeights.solver == "batched"``."""
    return torch.compile(flat_hand_energies_and_gradient, dynamic=False)


def _minimise_batched(problem: _Problem, rays_px: Tensor, depth_units: Tensor, log_lengths: Tensor, w: FitWeights,
                      compiled: bool) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`_minimise` at fixed lengths by :func:`~kernels.lbfgs.minimise_batched`: each hand its
    own problem (its own history and step), one evaluation per iteration.

    The variables are flattened per hand (:func:`_flatten_per_hand`, float64 like ``_minimise``'s);
    the energy and its gradient are evaluated in the problem's dtype, with ``compiled`` as one graph
    (:func:`compiled_hand_energies_and_gradient`), and the update between them too
    (:func:`~kernels.lbfgs.compiled_advance`).
    """
    work = problem.observed_px.dtype
    F, H = rays_px.shape[:2]
    if compiled:
        if problem.handedness is None:
            # the first pass (no palm-side prior) as the final solve's graph: handedness 0 makes
            # every bend 0 and the flexion term a constant, so one compiled shape serves both
            problem = replace(problem, handedness=torch.zeros(H, dtype=work, device=problem.observed_px.device))
    lengths = log_lengths.detach().to(work)
    evaluate_fn = compiled_hand_energies_and_gradient() if compiled else flat_hand_energies_by_autograd

    def evaluate(x: Tensor) -> tuple[Tensor, Tensor]:
        return evaluate_fn(x, lengths, problem, w, w.depth_sigma_m)

    x0 = _flatten_per_hand(rays_px.detach(), depth_units.detach()).double()
    solved = minimise_batched(evaluate, x0, w.iterations, history=min(LBFGS_HISTORY, w.iterations), compiled=compiled)
    rays, depths = _unflatten_per_hand(solved.x, F, work)
    return rays, depths, lengths


#: pairs of history of either solver
LBFGS_HISTORY = 20

#: fresh starts of L-BFGS after a failed line search, within the iteration budget (:func:`_minimise`)
LINE_SEARCH_RESTARTS = 3


def _minimise(problem: _Problem, rays_px: Tensor, depth_units: Tensor, log_lengths: Tensor, w: FitWeights,
              free_lengths: bool, energy_fn=None) -> tuple[Tensor, Tensor, Tensor]:
    """L-BFGS from the given start.

    The optimiser's variables and history are float64 (its line search extrapolates steps that
    overflow float32); the energy is evaluated in the problem's dtype, by ``energy_fn`` (a
    compiled :func:`_energy`, :func:`compiled_energy`) or :func:`_energy`.
    """
    if w.solver == "batched" and not free_lengths:
        return _minimise_batched(problem, rays_px, depth_units, log_lengths, w, energy_fn is compiled_energy())
    energy_fn = _energy if energy_fn is None else energy_fn
    work = problem.observed_px.dtype
    rays_px = rays_px.detach().double().clone().requires_grad_(True)
    depth_units = depth_units.detach().double().clone().requires_grad_(True)
    # The lengths are shared by every frame, so the energy is far stiffer in them than in one
    # joint's position (a bone's curvature is frames x (length / bone_sigma)^2 in log units against
    # about 1 per pixel for a joint): L-BFGS on unscaled variables crawls along the lengths. They
    # are optimised in units of their expected stiffness, which makes the problem round.
    count = problem.active.sum(0).clamp(min=1).double().unsqueeze(-1)  # (H, 1) frames per hand
    length_unit = 1.0 / (count.sqrt() * torch.exp(problem.log_prior.double()) / w.bone_sigma_m).clamp(min=1.0)
    scale_unit = 1.0 / math.sqrt(NUM_EDGES / w.length_log_sigma ** 2 + 1 / w.scale_log_sigma ** 2)
    start_log = log_lengths.detach().double()
    start_scale = (start_log - problem.log_prior.double()).mean(-1)
    length_step = torch.zeros_like(start_log, requires_grad=free_lengths)
    scale_step = torch.zeros_like(start_scale, requires_grad=free_lengths)

    def lengths_now() -> tuple[Tensor, Tensor]:
        return start_log + length_step * length_unit, start_scale + scale_step * scale_unit

    variables = [rays_px, depth_units] + ([length_step, scale_step] if free_lengths else [])

    def closure() -> Tensor:
        for variable in variables:
            variable.grad = None
        log_lengths, log_scale = lengths_now()
        energy = energy_fn(rays_px.to(work), depth_units.to(work), log_lengths.to(work), log_scale.to(work),
                           problem, w, w.depth_sigma_m, free_lengths)
        energy.backward()
        return energy

    if energy_fn is compiled_energy() and not free_lengths and problem.handedness is not None:
        fused = compiled_energy_and_gradient()

        def closure() -> Tensor:  # noqa: F811  (the same energy and gradient in one compiled call)
            log_lengths, log_scale = lengths_now()
            (ray_gradient, depth_gradient), energy = fused(
                rays_px.detach().to(work), depth_units.detach().to(work), log_lengths.to(work), log_scale.to(work),
                problem, w, w.depth_sigma_m)
            rays_px.grad, depth_units.grad = ray_gradient.to(rays_px.dtype), depth_gradient.to(depth_units.dtype)
            return energy.detach()

    # The strong-Wolfe line search can find no step (t = 0) where the energy has a kink along the
    # search direction (a joint started on its parent: a bone's |p_a - p_b| at 0), and L-BFGS then
    # stops with the budget unspent, the start hardly moved (a 104-frame session stayed at 60x the
    # energy it reaches). A fresh optimiser (no history: a scaled gradient step) goes on from there
    # with what is left of the iterations.
    remaining = w.iterations
    for _ in range(1 + LINE_SEARCH_RESTARTS):
        if remaining <= 0:
            break
        optimiser = torch.optim.LBFGS(variables, lr=1.0, max_iter=remaining, history_size=LBFGS_HISTORY,
                                      line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12)
        optimiser.step(closure)
        state = optimiser.state[variables[0]]
        remaining -= int(state.get("n_iter", remaining))
        if state.get("t", 1.0) != 0:  # converged or the budget spent
            break
    return rays_px.detach().to(work), depth_units.detach().to(work), lengths_now()[0].detach().to(work)


# ---------------------------------------------------------------------------- entry point
def _observed_px(uv: Tensor, seen: Tensor, camera: PinholeCamera, focal: Tensor) -> Tensor:
    """``(*, 21, 2)`` pixels (``seen`` ones; 0 elsewhere) as the fit's units: normalised image
    coordinates (distortion undone, :func:`~kernels.camera.pixel_rays`) times the focal lengths."""
    rays = pixel_rays(torch.where(seen.unsqueeze(-1), uv, torch.zeros_like(uv)), camera).to(focal.dtype)
    return torch.where(seen.unsqueeze(-1), rays[..., :2] / rays[..., 2:] * focal, 0.0)


def _check(uv: Tensor, confidence: Tensor, measured_depth: Tensor, timestamps: Tensor, init_depth: Tensor | None) -> None:
    if uv.dim() < 3 or uv.shape[-2:] != (NUM_KEYPOINTS, 2):
        raise ValueError(f"uv must have shape (F, H, 21, 2), got {tuple(uv.shape)}")
    if uv.dim() != 4:
        raise ValueError(f"uv must have shape (F, H, 21, 2) (frames, hands), got {tuple(uv.shape)}")
    for name, value in (("confidence", confidence), ("measured_depth", measured_depth), ("init_depth", init_depth)):
        if value is not None and value.shape != uv.shape[:-1]:
            raise ValueError(f"{name} must have shape {tuple(uv.shape[:-1])}, got {tuple(value.shape)}")
    if timestamps.shape != uv.shape[:1]:
        raise ValueError(f"timestamps must have shape ({uv.shape[0]},), got {tuple(timestamps.shape)}")


#: frames on each side of the running median that checks a frame's hand depth (:func:`_hand_depth`)
HAND_DEPTH_WINDOW = 3


def _hand_depth(measured: Tensor, has_depth: Tensor, reach_m: float) -> Tensor:
    """``(F, H, 1)`` each hand's depth per frame: the median of its measured joints, unless that
    lies beyond the hand's reach of the running median over ``HAND_DEPTH_WINDOW`` frames either
    side (then the running median).

    One frame whose depth at the hand reads the wall behind it (a depth frame out of step with the
    colour, a burst of multipath) has a median metres away; the fit would start that hand there,
    where every robust term is flat, and keep it (a 1.7 m spike in one frame). A hand cannot move
    that far in a few frames, so its neighbours say where it is. NaN where no frame near has depth.
    """
    return _running_hand_depth(_frame_hand_depth(measured, has_depth), reach_m)


def _frame_hand_depth(measured: Tensor, has_depth: Tensor) -> Tensor:
    """``(F, H)`` the median of each hand's measured joints per frame (NaN: none), :func:`_hand_depth`'s first step."""
    nan = torch.full_like(measured, float("nan"))
    return torch.nanmedian(torch.where(has_depth, measured, nan), dim=-1).values


def _running_hand_depth(median: Tensor, reach_m: float) -> Tensor:
    """:func:`_hand_depth` ``(F, H, 1)`` from the frames' medians ``(F, H)`` (:func:`_frame_hand_depth`)."""
    if median.shape[0] < 3:
        return median.unsqueeze(-1)
    k = HAND_DEPTH_WINDOW
    padded = torch.nn.functional.pad(median.T.unsqueeze(0), (k, k), value=float("nan"))[0]  # (H, F + 2k)
    running = torch.nanmedian(padded.unfold(-1, 2 * k + 1, 1), dim=-1).values.T  # (F, H)
    outlier = torch.isfinite(running) & ~((median - running).abs() <= reach_m)
    return torch.where(outlier, running, median).unsqueeze(-1)


def _stray_detections(observed_px: Tensor, observed: Tensor, measured: Tensor, has_depth: Tensor, focal: Tensor,
                      reach_m: float) -> Tensor:
    """``(F, H, 21)`` bool: detections farther from the median of their hand's detections than
    twice ``reach_m`` at the hand's depth (:func:`_hand_depth`); none where the hand has no depth.

    Twice: a detector that mixes up the hands puts part of one hand's keypoints on the other,
    and the median can fall among the wrong ones, 0.3-0.45 m from the right ones (simulated
    hand swaps at 1.5 m); only points no hand could reach are taken out.

    Args:
        observed_px: ``(F, H, 21, 2)`` normalised coordinates x focal lengths. observed: ``(F, H, 21)``.
        measured: ``(F, H, 21)`` metres, NaN where not ``has_depth``. focal: ``(2,)`` pixels.
    """
    return _stray_at(observed_px, observed, _hand_depth(measured, has_depth, reach_m), focal, reach_m)


def _stray_at(observed_px: Tensor, observed: Tensor, hand_depth: Tensor, focal: Tensor, reach_m: float) -> Tensor:
    """:func:`_stray_detections` of frames whose hand depth ``(F, H, 1)`` is known (per frame)."""
    points = torch.where(observed.unsqueeze(-1), observed_px, float("nan"))
    centre = torch.nanmedian(points, dim=-2, keepdim=True).values  # (F, H, 1, 2)
    distance_m = torch.linalg.vector_norm((points - centre) / focal, dim=-1) * hand_depth
    return observed & (distance_m > 2 * reach_m)  # NaN (no depth) compares False


def _initial_depth(measured: Tensor, has_depth: Tensor, init_depth: Tensor | None, reach_m: float,
                   hand_depth: Tensor | None = None, warm_depth: Tensor | None = None) -> Tensor:
    """Start depth per joint: ``warm_depth`` (a warm start) where it lies within the hand's reach of
    the hand's depth in that frame (``hand_depth (F, H, 1)``, default :func:`_hand_depth` of these
    frames), else its measurement where that does, else the given start (e.g. exact ITP) where it
    does, else that depth."""
    nan = torch.full_like(measured, float("nan"))
    median = _hand_depth(measured, has_depth, reach_m) if hand_depth is None else hand_depth
    near = has_depth & ((measured - median).abs() <= reach_m)
    start = torch.where(near, measured, nan)
    if init_depth is not None:
        usable = torch.isfinite(init_depth) & ((init_depth - median).abs() <= reach_m)
        start = torch.where(torch.isfinite(start), start, torch.where(usable, init_depth, nan))
    if warm_depth is not None:
        start = torch.where(torch.isfinite(warm_depth) & ((warm_depth - median).abs() <= reach_m), warm_depth, start)
    return torch.where(torch.isfinite(start), start, median.expand_as(start))


def _initial_rays(observed_px: Tensor, observed: Tensor) -> Tensor:
    """Start ray per joint: the detection, else the parent's start (a joint without 2D sits on its
    parent until the bones and angles move it)."""
    rays = observed_px.clone()
    for j in range(1, NUM_KEYPOINTS):  # parents first (keypoint order)
        rays[..., j, :] = torch.where(observed[..., j, None], rays[..., j, :], rays[..., PARENT[j], :])
    return rays


def _chunks(frames: int, size: int, overlap: int) -> list[tuple[int, int]]:
    if frames <= size:
        return [(0, frames)]
    step = max(size - overlap, 1)
    starts = list(range(0, max(frames - overlap, 1), step))
    return [(s, min(s + size, frames)) for s in starts if s < frames]


#: frames of one contiguous run of the calibration sample (:func:`_calibration_frames`)
CALIBRATION_RUN_FRAMES = 128


def _calibration_frames(active: Tensor, size: int, run: int = CALIBRATION_RUN_FRAMES) -> Tensor:
    """Up to ``size`` frame indices where any hand is fitted: runs of ``run`` consecutive ones,
    spread evenly over the session.

    Consecutive, because the calibration reads the motion off the frames (the motion prior's
    scale, :func:`_motion_acceleration`, and the motion prior itself): single frames spread over
    a long session are seconds apart, and a hand's 3-5 Hz shake leaves no trace in their second
    differences (a 150 s shake: 6-7 m/s^2 from every other frame against 17-20 from consecutive
    ones, and its joints 6 mm worse).
    """
    candidates = torch.nonzero(active.any(-1)).flatten()
    if candidates.numel() <= size:
        return candidates
    runs = max(size // run, 1)
    length = size // runs
    starts = torch.linspace(0, candidates.numel() - length, runs, device=candidates.device).round().long()
    pick = (starts.unsqueeze(-1) + torch.arange(length, device=candidates.device)).flatten()
    return candidates[pick]


def _chain_start(rays_px: Tensor, depth_units: Tensor, replace_joint: Tensor, problem: _Problem,
                 lengths: Tensor) -> Tensor:
    """New start depths for the joints the data do not place (occluded or unmeasured).

    Walks each finger from its first joint outwards, as ITP does: the joint lies on its ray at its
    bone length from its parent, a quadratic in ``z`` with two mirror roots. A finger takes the
    root that bends it towards the palm (the larger :func:`palm_side_bend`), the thumb the root
    nearer its current depth; a ray that misses the bone's sphere takes its closest point.

    Args:
        rays_px, depth_units: ``(F, H, 21, 2)`` and ``(F, H, 21)`` the current solution.
        replace_joint: ``(F, H, 21)`` bool, joints to re-place.
        lengths: ``(H, E)`` metres.

    Returns:
        ``(F, H, 21)`` depth units.
    """
    depth_units = depth_units.clone()
    rays = torch.cat((rays_px / problem.focal, torch.ones_like(rays_px[..., :1])), dim=-1)  # z = 1 rays
    for step in (1, 2, 3):
        joints = [1 + 4 * finger + step for finger in range(5)]
        parents = [PARENT[j] for j in joints]
        z = depth_units * problem.z_unit
        points = rays * z.unsqueeze(-1)
        ray = rays[..., joints, :]
        parent = points[..., parents, :]
        bone = lengths[:, [j - 1 for j in joints]]  # (H, 5)
        a = (ray ** 2).sum(-1)
        b = (ray * parent).sum(-1)
        c = (parent ** 2).sum(-1) - bone ** 2
        root = torch.sqrt((b * b - a * c).clamp(min=0))
        candidates = torch.stack(((b - root) / a, (b + root) / a), dim=0)  # (2, F, H, 5)
        bends = []
        for candidate in candidates:
            trial = points.clone()
            trial[..., joints, :] = ray * candidate.unsqueeze(-1)
            bend = palm_side_bend(trial, problem.handedness) if problem.handedness is not None else None
            bends.append(None if bend is None else bend[..., [FLEXION_JOINTS.index(j) for j in joints[1:]]])
        nearer_second = (candidates[1] - z[..., joints]).abs() < (candidates[0] - z[..., joints]).abs()
        pick_second = nearer_second.clone()
        if bends[0] is not None:
            pick_second[..., 1:] = bends[1] > bends[0]
        chosen = torch.where(pick_second, candidates[1], candidates[0])
        chosen = torch.where(chosen > 0.05, chosen, z[..., joints])
        new = torch.where(replace_joint[..., joints], chosen / problem.z_unit, depth_units[..., joints])
        depth_units[..., joints] = new
    return depth_units


def _unplaced(points: Tensor, problem: _Problem, w: FitWeights) -> Tensor:
    """``(F, H, 21)`` joints whose measured depth is not their own surface (occluded, missing, background)."""
    residual = (points[..., 2] - problem.measured) / w.depth_sigma_m
    own = problem.has_depth & (residual <= _occluder_k(problem, w)) & (residual >= -w.background_sigmas)
    return ~own


def _observed_handedness(points: Tensor, active: Tensor, labelled: Tensor) -> Tensor:
    """``(H,)`` +1 / -1: the side the fingers flex to in a fit without the flexion prior.

    A detector's left/right label, a mirrored image or a mirrored hand model would otherwise turn
    the prior against the data; a hand whose fingers hardly bend (median bend under 0.1) keeps
    its label.
    """
    bend = palm_side_bend(points, torch.ones(points.shape[-3], dtype=points.dtype, device=points.device))
    bend = torch.where(active.unsqueeze(-1), bend, float("nan"))  # (F, H, J)
    typical = torch.nanmedian(bend.movedim(-2, 0).reshape(points.shape[-3], -1), dim=-1).values  # (H,)
    decided = torch.isfinite(typical) & (typical.abs() >= 0.1)
    return torch.where(decided, torch.sign(typical), labelled)


def _residual_depth_noise(points: Tensor, problem: _Problem, w: FitWeights) -> float:
    """Robust depth noise (1.4826 x MAD) of a fit's residuals over the joints whose measured depth
    is their own surface; ``w.depth_sigma_m`` when fewer than 20 such joints."""
    residual = (points[..., 2] - problem.measured) / w.depth_sigma_m
    own = problem.has_depth & problem.active.unsqueeze(-1)
    own = own & (residual <= _occluder_k(problem, w)) & (residual >= -w.background_sigmas)
    values = (points[..., 2] - problem.measured)[own]
    if values.numel() < 20:
        return w.depth_sigma_m
    return 1.4826 * float((values - values.median()).abs().median())

def _motion_acceleration(problem: _Problem, points: Tensor, sigma_px: Tensor, floor_m_s2: float) -> Tensor:
    """Per-hand scale of the motion prior from the detections themselves, ``(H,)`` m/s^2.

    A hand that flaps at 5 Hz accelerates at tens of m/s^2 and a slow inspection at a few: one
    fixed scale either smooths the first away or lets the second's noise through. The 2D tracks
    say which: the second differences of a joint's detections over three frames hold the motion
    plus the detector's noise, whose part is known from its 2D noise ``sigma_px`` (per hand, from
    :func:`_moment_lengths`; white noise, an upper bound for a detector's correlated errors).
    Taken to metres at the joint's depth and to 3D (the depth axis moving like one image axis),
    their mean square (the largest 10 % left out: detector outliers) less the noise's is the
    motion's; the configured scale is the floor.

    Args:
        problem: the solve's data. points: ``(F, H, 21, 3)`` a fit's joints (their depths scale
            pixels to metres). sigma_px: ``(H,)`` 2D noise. floor_m_s2: the configured scale.
    """
    t = problem.timestamps.to(points.dtype)
    F = points.shape[0]
    floor = torch.full((points.shape[1],), floor_m_s2, dtype=points.dtype, device=points.device)
    if F < 3:
        return floor
    dt0 = (t[1:-1] - t[:-2]).view(-1, 1, 1)
    dt1 = (t[2:] - t[1:-1]).view(-1, 1, 1)
    forward = (dt0 > 0) & (dt1 > 0)  # (F - 2, 1, 1): a repeated or out-of-order time has no sample
    dt0, dt1 = torch.where(forward, dt0, 1.0), torch.where(forward, dt1, 1.0)
    u = problem.observed_px
    seen = (problem.weight > 0) & problem.active.unsqueeze(-1)
    ok = seen[:-2] & seen[1:-1] & seen[2:] & forward
    a = 2 * ((u[2:] - u[1:-1]) / dt1.unsqueeze(-1) - (u[1:-1] - u[:-2]) / dt0.unsqueeze(-1)) / (dt0 + dt1).unsqueeze(-1)
    # white 2D noise of sigma per axis: var(a) per axis = sigma^2 (2 / (dt0 + dt1))^2 (1/dt0^2 + (1/dt0 + 1/dt1)^2 + 1/dt1^2)
    gain = (2 / (dt0 + dt1)) ** 2 * (1 / dt0 ** 2 + (1 / dt0 + 1 / dt1) ** 2 + 1 / dt1 ** 2)
    noise = 2 * gain * sigma_px.to(points.dtype).view(1, -1, 1) ** 2
    to_metres = (points[1:-1, ..., 2] / problem.focal.mean()).clamp(min=0) ** 2 * 1.5  # px^2 -> m^2, 2D -> 3D
    H = points.shape[1]
    observed = torch.where(ok, (a ** 2).sum(-1) * to_metres, float("inf")).transpose(0, 1).reshape(H, -1)
    count = ok.sum(dim=(0, 2))  # (H,)
    # trimmed (detector outliers); the noise is subtracted from the trimmed mean, so the motion
    # comes out, if anything, low (a smoother hand)
    keep = (0.9 * count.to(points.dtype)).floor().long().clamp(min=1)
    rank = torch.arange(observed.shape[-1], device=points.device).unsqueeze(0)
    trimmed = torch.where(rank < keep.unsqueeze(-1), torch.sort(observed, dim=-1).values, 0.0).sum(-1) / keep
    noise_sq = torch.where(ok, noise * to_metres, 0.0).sum(dim=(0, 2)) / count.clamp(min=1)
    mean_sq = (trimmed - noise_sq).clamp(min=0)
    scale = torch.where(count >= 30, mean_sq.sqrt(), floor)
    return torch.maximum(scale, floor)


#: how well the grid search of :func:`_moment_lengths` knows the detector's 2D noise, pixels
NOISE_LEVEL_UNCERTAINTY_PX = 1.0


def _moment_lengths(problem: _Problem, sigma_m: float, fitted_points: Tensor, fitted_log: Tensor,
                    w: FitWeights) -> tuple[Tensor, Tensor]:
    """Per-hand edge lengths ``(H, E)`` (log metres) from the measured joints, noise removed.

    For every edge whose two ends were detected and whose measured depths are their own surfaces
    (per the first fit), the squared distance of the measured points is its square length plus
    the trace of the noise covariance of both ends: 2D noise across the ray (``sigma_px`` at the
    joint's depth) and depth noise along it (``sigma_m``). Averaged over frames (the 10 % largest
    left out: detector outliers), the noise is removed. The 2D noise is not known (a detector's
    error depends on the hand's size in the image; the fit's residuals understate it): it is
    chosen as the value that makes the hand most like a table hand (short bones, inflated most
    by noise, fall in line with long ones), on a grid of 0-8 px, per hand. The result is weighed
    against the table prior times the hand's scale (median over the long edges) by the spread of
    the samples; edges with too few samples keep the prior.

    Returns:
        ``log_lengths (H, E)`` and the chosen 2D noise ``sigma_px (H,)``.
    """
    z = problem.measured
    rays = torch.cat((problem.observed_px / problem.focal, torch.ones_like(z).unsqueeze(-1)), dim=-1)
    measured_points = rays * z.unsqueeze(-1)
    residual = (fitted_points[..., 2] - problem.measured) / w.depth_sigma_m
    own = (problem.weight > 0) & problem.has_depth & problem.active.unsqueeze(-1)
    own = own & (residual <= _occluder_k(problem, w)) & (residual >= -w.background_sigmas)
    lateral = 2 * (z / problem.focal.mean()) ** 2  # one end's lateral variance per px^2 of 2D noise
    along = sigma_m ** 2 * (rays ** 2).sum(-1)  # one end's variance from depth noise
    a = [e[0] for e in EDGES]
    b = [e[1] for e in EDGES]
    both = own[..., a] & own[..., b]  # (F, H, E)
    squared = ((measured_points[..., a, :] - measured_points[..., b, :]) ** 2).sum(-1)
    per_px = lateral[..., a] + lateral[..., b]
    fixed = along[..., a] + along[..., b]
    # trimmed means over frames: the largest 10 % of each edge's squared distances left out
    count = both.sum(0)  # (H, E)
    order = torch.sort(torch.where(both, squared, float("inf")), dim=0).indices
    keep = (0.9 * count.to(squared.dtype)).floor().long().clamp(min=1)
    kept = torch.arange(squared.shape[0], device=squared.device).view(-1, 1, 1) < keep

    def trimmed_mean(value: Tensor) -> Tensor:
        ranked = torch.gather(value, 0, order)
        return torch.where(kept, ranked, 0.0).sum(0) / keep

    mean_sq, mean_px, mean_fixed = trimmed_mean(squared), trimmed_mean(per_px), trimmed_mean(fixed)
    spread = trimmed_mean((squared - mean_sq) ** 2)
    table = torch.exp(problem.log_prior)
    enough = count >= 10
    long_edges = table >= 0.04
    grid = torch.linspace(0.0, 8.0, 33, dtype=squared.dtype, device=squared.device)  # 0.25 px steps
    length_sq = mean_sq - grid.view(-1, 1, 1) ** 2 * mean_px - mean_fixed  # (G, H, E)
    usable = enough & (length_sq > (0.5 * table) ** 2)
    log_ratio = 0.5 * torch.log(length_sq.clamp(min=1e-10)) - problem.log_prior
    ratio = torch.where(usable & long_edges, log_ratio, float("nan"))
    scale = torch.nanmedian(ratio, dim=-1).values  # (G, H)
    deviation = torch.where(usable, (log_ratio - scale.unsqueeze(-1)) ** 2, 0.0)
    # an edge a noise level cannot explain (its square length would be below a quarter of the
    # table's) counts as a large deviation, so the noise is not pushed past the shortest bones
    deviation = torch.where(enough & ~usable, 1.0, deviation)
    cost = torch.where(torch.isfinite(scale), deviation.sum(-1), float("inf"))  # (G, H)
    best = cost.argmin(0)  # (H,)
    hands = torch.arange(best.numel(), device=best.device)
    sigma_px = grid[best]
    chosen_sq = length_sq[best, hands]  # (H, E)
    chosen_usable = usable[best, hands]
    log_moment = 0.5 * torch.log(chosen_sq.clamp(min=1e-10))
    # var(log L) = var(L^2) / (4 L^4 n), plus what the uncertain noise level does to it: the
    # chosen 2D noise is known to about NOISE_LEVEL_UNCERTAINTY_PX, and d log L / d sigma^2 =
    # -mean_px / (2 L^2) is largest for the short bones, which the noise inflates most
    sampling = spread / (4 * chosen_sq.clamp(min=1e-10) ** 2 * keep)
    sigma_sq_var = (2 * sigma_px.unsqueeze(-1) * NOISE_LEVEL_UNCERTAINTY_PX) ** 2 + NOISE_LEVEL_UNCERTAINTY_PX ** 4
    level = (mean_px / (2 * chosen_sq.clamp(min=1e-10))) ** 2 * sigma_sq_var
    # and a bias that no number of frames removes: the skin-to-centre offset of each joint is a
    # model (finger radius 7-11 mm, knuckles more) and detectors place joints off their centres
    # in their own way, off by about offset_sigma_m per end for one person
    # (the palm spans join two knuckles of one offset model, whose biases cancel: not for them)
    # an end's offset error lies along its viewing ray, so it changes the length by its component
    # along the bone: (u . ray)^2 of it in variance, u the bone's direction (the first fit's, the
    # mean over the frames used). A bone across the line of sight is hardly touched by it; taken
    # as fully along (the worst case), it made every moment count a tenth of the table's prior
    # and each bone came out the table's times one scale however long the session
    bone = fitted_points[..., b, :] - fitted_points[..., a, :]
    middle = 0.5 * (fitted_points[..., a, :] + fitted_points[..., b, :])
    along_sq = ((bone * middle).sum(-1) ** 2 / ((bone ** 2).sum(-1) * (middle ** 2).sum(-1)).clamp(min=1e-18))
    along_sq = torch.where(both, along_sq, 0.0).sum(0) / both.sum(0).clamp(min=1)  # (H, E)
    systematic = 2 * w.offset_sigma_m ** 2 * along_sq / chosen_sq.clamp(min=1e-10)
    systematic[..., NUM_KEYPOINTS - 1:] = 0.0
    var_log = (sampling + level + systematic).clamp(min=1e-8)
    # the person's scale is itself a measurement: the long edges' median, weighted by what each
    # edge says about it, known to about (pi / 2) / (sum of weights) (a median's efficiency), and
    # weighed against the scale prior. Taken as exact, a short or self-occluded clip whose palm
    # joints sit on their own fingers set the prior of every bone (HandSplay, 38 frames: 0.58 x
    # the table for a hand of 0.84). An edge's weight is what more frames sharpen (sampling and
    # noise level) plus the per-edge freedom, which holds its systematic offset too: with that
    # counted again, a long session's scale stayed a third of the way to the table and the joints
    # of every 12 s simulated session came out 0.1-0.6 mm worse
    ratio = log_ratio[best, hands]  # (H, E)
    edge_weight = torch.where(chosen_usable & long_edges,
                              1 / ((sampling + level).clamp(min=1e-8) + w.length_log_sigma ** 2), 0.0)
    log_scale, scale_var = _scale_posterior(ratio, edge_weight, w.scale_log_sigma)
    fallback = edge_weight.sum(-1) <= 0
    log_scale = torch.where(fallback, (fitted_log - problem.log_prior).median(-1).values, log_scale)
    scale_var = torch.where(fallback, 0.0, scale_var)
    prior = problem.log_prior + log_scale.unsqueeze(-1)
    prior_var = w.length_log_sigma ** 2 + scale_var.unsqueeze(-1)
    combined = (log_moment / var_log + prior / prior_var) / (1 / var_log + 1 / prior_var)
    return torch.where(chosen_usable, combined, prior), sigma_px


def _refine_lengths(calibration: _Problem, rays_px: Tensor, depth_units: Tensor, log_lengths: Tensor,
                    w: FitWeights) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Alternate a fit at frozen lengths with the moments of the joints it places on their own surfaces.

    Step 2b of :func:`fit_hands`: at most ``w.length_iterations`` rounds, stopping once no edge
    changes by more than ``w.length_tolerance_log``; each round re-places the unplaced joints from
    their chains (:func:`_chain_start`) before its fit.

    Returns:
        the last fit's ``rays_px``, ``depth_units``, the lengths ``(H, E)`` (log metres) and the
        lengths that fit was solved at.
    """
    solved_at = log_lengths
    for _ in range(w.length_iterations):
        solved_at = log_lengths
        depth_units = _chain_start(rays_px, depth_units, _unplaced(_points(rays_px, depth_units, calibration), calibration, w),
                                   calibration, torch.exp(log_lengths))
        rays_px, depth_units, _ = _minimise(calibration, rays_px, depth_units, log_lengths,
                                            replace(w, iterations=w.iterations // 2), False)
        points = _points(rays_px, depth_units, calibration)
        sigma_m = _residual_depth_noise(points, calibration, w)
        updated, _ = _moment_lengths(calibration, sigma_m, points, log_lengths, w)
        change = float((updated - log_lengths).abs().max()) if updated.numel() else 0.0
        log_lengths = updated
        if change < w.length_tolerance_log:
            break
    return rays_px, depth_units, log_lengths, solved_at


def _scale_posterior(log_ratio: Tensor, weight: Tensor, prior_sigma: float) -> tuple[Tensor, Tensor]:
    """A hand's log scale from its edges' log ratios to the table, weighed against a zero-mean prior.

    The edges' weighted median (robust: one edge on an occluder does not move it), taken as a
    measurement of variance ``(pi / 2) / sum(weight)`` (a median's efficiency against the mean's),
    combined with the prior ``N(0, prior_sigma^2)``.

    Args:
        log_ratio: ``(H, E)`` log(edge length / table length). weight: ``(H, E)`` each edge's
            precision as a measurement of the scale (0: not used). prior_sigma: the scale prior's sd (log).

    Returns:
        ``log_scale (H,)`` posterior means and ``variance (H,)`` (the prior's where no edge has weight).
    """
    observed = _weighted_median(torch.where(weight > 0, log_ratio, 0.0), weight)
    precision = weight.sum(-1) / (math.pi / 2)
    total = precision + 1 / prior_sigma ** 2
    return observed * precision / total, 1 / total


def _weighted_median(values: Tensor, weights: Tensor) -> Tensor:
    """``(..., N)`` values and non-negative weights -> ``(...)`` weighted medians (0 where all weights are 0)."""
    order = torch.sort(values, dim=-1)
    ranked = torch.gather(weights, -1, order.indices)
    cumulative = ranked.cumsum(-1)
    half = 0.5 * cumulative[..., -1:]
    index = (cumulative < half).sum(-1, keepdim=True).clamp(max=values.shape[-1] - 1)
    return torch.gather(order.values, -1, index).squeeze(-1)


def fit_hands(
    uv: Tensor,
    confidence: Tensor,
    measured_depth: Tensor,
    timestamps: Tensor,
    camera: PinholeCamera,
    prior_lengths: Tensor,
    angle_limits: Tensor,
    weights: FitWeights = FitWeights(),
    init_depth: Tensor | None = None,
    lengths: Tensor | None = None,
    handedness: Tensor | None = None,
    motion_sigma: Tensor | None = None,
    compiled: bool = False,
    out: dict | None = None,
    allocate=None,
    occluder_k: Tensor | None = None,
    warm_depth: Tensor | None = None,
) -> HandFit:
    """Fit the hand model to every frame and hand at once (see the module docstring).

    Args:
        uv: ``(F, H, 21, 2)`` detected pixels (column, row), NaN where missing; frames in time order.
        confidence: ``(F, H, 21)`` detector confidence; below ``weights.min_confidence`` = missing.
        measured_depth: ``(F, H, 21)`` joint-centre depth at each keypoint, metres, NaN where none
            (``tensorpipe.hand.keypoint_depths``).
        timestamps: ``(F,)`` seconds, increasing.
        camera: intrinsics of the image ``uv`` refers to (distortion handled through its rays).
        prior_lengths: ``(E,)`` table edge lengths, metres (:func:`edge_lengths_from_bones`).
        angle_limits: ``(21, 2)`` radians, per joint (``tensorpipe.hand.angle_limits_tensor``).
        weights: noise scales and solver settings.
        init_depth: ``(F, H, 21)`` optional start depths (e.g. exact ITP), NaN where none.
        lengths: ``(H, E)`` metres to use as they are (frozen); None = fit them.
        handedness: ``(H,)`` +1 for a right hand, -1 for a left one: fingers then flex towards
            the palm (:func:`flexion_energy`); None = no such prior (mirror solutions stay open).
            Unless ``motion_sigma`` is given too, the side the fingers are seen to flex to
            overrides the label (:func:`_observed_handedness`).
        motion_sigma: ``(H,)`` m/s^2, the motion prior's scale per hand (a previous fit's
            ``HandFit.motion_sigma_m_s2``); None = read off the detections
            (:func:`_motion_acceleration`). With ``lengths`` and ``motion_sigma`` both given the
            calibration solve is skipped (:class:`OnlineHandFit`'s frames).
        compiled: evaluate the energy through :func:`compiled_energy` (for many solves of one shape).
        occluder_k: ``(H, 21)`` the depth mixture's switch point per hand and joint to use as it is
            (a previous fit's ``HandFit.occluder_k``); None = estimated in the calibration
            (:func:`_occlusion_prior`), or ``weights.occluder_sigmas`` where nothing calibrates.
        warm_depth: ``(F, H, 21)`` depths to start from where finite and within the hand's reach,
            before the measured ones (a warm start: :class:`OnlineHandFit` starts a joint its last
            solve found hidden from where that solve left it); NaN where none.
        out: where the per-frame results go (a sink), one array per name of
            :data:`PER_FRAME_FIELDS` with :class:`HandFit`'s shapes and dtypes (``x[a:b] = rows``;
            e.g. a file-backed ``tensorpipe.process.spool.DiskRows``): each block of
            ``weights.chunk_frames`` frames is summarised and written as soon as no later chunk
            changes it (its overlap blended), so the whole-session result is never in memory;
            None: tensors, returned.
        allocate: ``(name, shape, dtype) -> array`` for the whole-session float32 working
            arrays (detections, weights, depths and masks, the start and the solution: ~1.3 kB per
            frame; e.g. ``spool.WorkSpool.allocator()``: files, read and written a block or a
            chunk of frames at a time); None: tensors.

    ``uv``, ``confidence``, ``measured_depth`` and ``init_depth`` may also be arrays read a block
    of frames at a time (``x[a:b]`` a tensor of their dtype and device, as a ``DiskRows`` or a
    converting view of one): only their float32 working copies are whole-session.

    Returns:
        :class:`HandFit` in ``uv``'s dtype and device; with ``out``, its per-frame fields are the
        arrays of ``out``. The same numbers, bit for bit, whatever the inputs and the sink.
    """
    timestamps = torch.as_tensor(timestamps, device=uv.device)
    _check(uv, confidence, measured_depth, timestamps, init_depth)
    if warm_depth is not None and warm_depth.shape != measured_depth.shape:
        raise ValueError(f"warm_depth must have the shape of measured_depth {tuple(measured_depth.shape)}, "
                         f"got {tuple(warm_depth.shape)}")
    F, H = uv.shape[:2]
    # solved in float32 whatever the inputs (0.1 um at 1 m; twice the speed of float64), returned
    # in the inputs' dtype
    out_dtype, dtype, device = uv.dtype, torch.float32, uv.device
    timestamps = timestamps.to(torch.float64)
    focal = torch.tensor([camera.fx, camera.fy], dtype=dtype, device=device)
    # the session's float32 working arrays are built chunk_frames frames at a time (every step is
    # per joint and frame: the numbers of one whole-session expression, without its float64
    # temporaries), the inputs read a block at a time and dropped once used (where fit_hands
    # holds their only reference)
    blocks = [slice(first, first + weights.chunk_frames) for first in range(0, F, max(weights.chunk_frames, 1))]
    if allocate is None:
        def allocate(name, shape, kind, fill=None):
            return torch.empty(shape, dtype=kind, device=device)
    joints = tuple(uv.shape[:-1])
    observed = allocate("fit_observed", joints, torch.bool)
    observed_px = allocate("fit_observed_px", tuple(uv.shape), dtype)
    weight = allocate("fit_weight", joints, dtype)
    measured = allocate("fit_measured", joints, dtype)
    has_depth = allocate("fit_has_depth", joints, torch.bool)
    uv_rows = confidence_rows = measured_rows = None
    for rows in blocks:
        uv_rows, confidence_rows = uv[rows], confidence[rows]
        seen = torch.isfinite(uv_rows).all(-1) & (confidence_rows >= weights.min_confidence)
        measured_rows = measured_depth[rows].to(dtype)
        observed[rows] = seen
        observed_px[rows] = _observed_px(uv_rows, seen, camera, focal)
        weight[rows] = torch.where(seen, confidence_rows.to(dtype).clamp(0, 1), 0.0).to(dtype)
        measured[rows] = measured_rows
        has_depth[rows] = seen & torch.isfinite(measured_rows) & (measured_rows > 0)
    del uv, confidence, measured_depth, uv_rows, confidence_rows, measured_rows
    reach = 1.3 * float(prior_lengths[:NUM_KEYPOINTS - 1].max() + prior_lengths[1:4].sum())

    def hand_depth_now() -> Tensor:
        """(F, H, 1) :func:`_hand_depth` of the session (its running median looks across blocks)."""
        median = torch.empty((F, H), dtype=dtype, device=device)
        for rows in blocks:
            median[rows] = _frame_hand_depth(torch.where(has_depth[rows], measured[rows], float("nan")), has_depth[rows])
        return _running_hand_depth(median, reach)

    # a detection farther from its hand's other detections than a hand reaches (a corrupt file, a
    # detector's stray point) is not of this hand: it would start the joint there, where its robust
    # losses are flat, and keep it metres away; it is taken as missing (a running median over
    # frames: on the whole session; the masks then applied a block at a time)
    hand_depth = hand_depth_now()
    active = torch.empty((F, H), dtype=torch.bool, device=device)
    for rows in blocks:
        seen, px, w_rows, depth_ok = observed[rows], observed_px[rows], weight[rows], has_depth[rows]
        stray = _stray_at(px, seen, hand_depth[rows], focal, reach)
        seen = seen & ~stray
        depth_ok = depth_ok & seen
        observed[rows], observed_px[rows] = seen, px.masked_fill_(stray.unsqueeze(-1), 0.0)
        weight[rows], has_depth[rows] = w_rows.masked_fill_(stray, 0.0), depth_ok
        measured[rows] = measured[rows].masked_fill_(~depth_ok, 0.0)
        active[rows] = (seen.sum(-1) >= weights.min_keypoints) & (depth_ok.sum(-1) >= weights.min_depths)

    # the start: depths (then in units of z_unit, in place) and rays, a block at a time
    depth_out = allocate("fit_depth", joints, dtype)
    hand_depth = hand_depth_now()
    for rows in blocks:
        z = _initial_depth(torch.where(has_depth[rows], measured[rows], float("nan")), has_depth[rows],
                           None if init_depth is None else init_depth[rows].to(dtype), reach, hand_depth[rows],
                           None if warm_depth is None else warm_depth[rows].to(device=device, dtype=dtype))
        depth_out[rows] = torch.where(active[rows].unsqueeze(-1), z, torch.ones_like(z))
    del init_depth, warm_depth, hand_depth
    if bool(active.any()):  # the active hands' start depths, in frame order (one whole-session index)
        typical_z = float(torch.nanmedian(torch.cat([depth_out[rows][active[rows]] for rows in blocks])))
    else:
        typical_z = 1.0
    z_unit = torch.tensor(typical_z / float(camera.fx), dtype=dtype, device=device)
    rays_out = allocate("fit_rays", tuple(observed_px.shape), dtype)
    for rows in blocks:
        depth_out[rows] = depth_out[rows] / z_unit
        rays_out[rows] = _initial_rays(observed_px[rows], observed[rows])
    start_rays = rays_out
    log_prior = torch.log(prior_lengths.to(dtype=dtype, device=device))
    limits = angle_limits.to(dtype=dtype, device=device)
    hands = None
    if handedness is not None:
        hands = torch.as_tensor(handedness, dtype=dtype, device=device)
        if hands.shape != (H,):
            raise ValueError(f"handedness must have shape ({H},) (+1 right, -1 left), got {tuple(hands.shape)}")

    if motion_sigma is not None:
        motion_sigma = torch.as_tensor(motion_sigma, dtype=dtype, device=device).expand(H).clone()
    calibrate = lengths is None or motion_sigma is None
    # motion_sigma None: the motion prior's scale per hand, once the calibration gave the 2D noise

    occ_k = None if occluder_k is None else torch.as_tensor(occluder_k, dtype=dtype, device=device).expand(H, -1)

    def problem(rows: Tensor, with_hands: bool = True, hands_now=None, motion_now=None) -> _Problem:
        """The session's problem over ``rows``; the palm sides and motion scales those of the final
        solve unless given (the calibration's own while it runs)."""
        hands_now = hands if hands_now is None else hands_now
        motion_now = motion_sigma if motion_now is None else motion_now
        return _Problem(observed_px[rows], weight[rows], measured[rows], has_depth[rows], timestamps[rows],
                        active[rows], focal, z_unit, limits, log_prior, hands_now if with_hands else None,
                        motion_now, occ_k)

    def calibration_fit(rows: Tensor, start_depth: Tensor) -> _Calibration:
        """Steps 1-2 below on the frames ``rows``, from ``start_depth`` (depth units)."""
        # 1. a first fit (the lengths free unless given) tells which measured depths are the
        #    joints' own surfaces and how noisy the detections and depths are (its residuals); on
        #    frames spread over the session when it is longer than one chunk
        # (without the flexion prior: which side is the palm is read off these frames below)
        # (half the iterations: what this solve gives, the evidence classes and the residuals,
        # settles before the slow temporal modes that the final solve must converge)
        first = problem(rows, False)
        r, d, fitted_log = _minimise(first, start_rays[rows], start_depth, log_lengths,
                                     replace(weights, iterations=weights.iterations // 2), free_lengths)
        hands_c, motion_c, log_c = hands, motion_sigma, log_lengths
        if hands_c is not None:
            hands_c = _observed_handedness(_points(r, d, first), active[rows], hands_c)
        # 2. the lengths themselves by the method of moments, which the joint fit cannot give:
        #    a length fitted to noisy endpoints comes out long by about the noise (|d + n|^2 =
        #    |d|^2 + tr cov n on average), most of all for the 2-3 cm finger-tip bones; and the
        #    detections' 2D noise, which sets the motion prior's scale (also for given lengths)
        calibration = problem(rows, True, hands_c)
        points = _points(r, d, calibration)
        sigma_m = _residual_depth_noise(points, calibration, weights)
        moment_log, sigma_px = _moment_lengths(calibration, sigma_m, points, fitted_log, weights)
        if free_lengths:
            log_c = moment_log
        if motion_c is None:
            motion_c = _motion_acceleration(calibration, points, sigma_px, weights.acceleration_sigma_m_s2)
        calibration = problem(rows, True, hands_c, motion_c)  # now with the motion prior's scale
        if free_lengths and weights.length_iterations > 0:
            # 2b. the first fit let the lengths bend to the measured depths, so a joint hidden behind
            #     a surface 1-3 cm in front (a wrist behind its own palm, a finger behind the next)
            #     sat on that surface and counted as its own; its edges' moments came out short
            #     (a Leap hand seen from above: metacarpals 0.6x). With the lengths frozen such a
            #     joint is pushed behind its occluder and classified as occluded, so alternating a
            #     fit at the current lengths with the moments of the joints it finds on their own
            #     surfaces (an EM: classes, then lengths) drops those samples; until the lengths
            #     change by less than length_tolerance_log
            r, d, log_c, solved_at = _refine_lengths(calibration, r, d, log_c, weights)
        else:
            solved_at = fitted_log
        # the energy the start is judged by: of the last fit at the lengths it was solved at,
        # before the occlusion odds (which would favour the start that hides more joints)
        energy = _frame_energy(r, d, solved_at, calibration, weights).sum(0)
        k_c = occ_k
        if k_c is None:
            # 2c. how often each joint is hidden, from the last of these fits: a joint hidden in
            #     most frames (a wrist behind its own palm and fingers, seen from above) has its
            #     depth mixture's occluder branch made likelier (_occlusion_prior) for the final fit
            k_c = _occlusion_prior(r, d, calibration, weights)
        return _Calibration(r, d, log_c, hands_c, motion_c, k_c, energy)

    energy_fn = compiled_energy() if compiled else _energy
    # rays_out and depth_out are written in place chunk by chunk, after the calibration has read its rows
    chunks = _chunks(F, weights.chunk_frames, weights.chunk_overlap)
    first_pass_done = False
    free_lengths = lengths is None
    if lengths is not None:
        log_lengths = torch.log(torch.as_tensor(lengths, dtype=dtype, device=device).expand(H, -1))
    else:
        log_lengths = log_prior.expand(H, -1).clone()
    rows = _calibration_frames(active, weights.chunk_frames) if len(chunks) > 1 else torch.arange(F, device=device)
    far_wrist = None  # (H,) bool: which start each hand's calibration kept
    if calibrate and rows.numel() > 0:
        start = depth_out[rows]
        result = calibration_fit(rows, start)
        far_wrist = torch.zeros(H, dtype=torch.bool, device=device)
        if weights.far_wrist_start:
            # a wrist hidden behind its own fingers (a hand pointing at the camera) starts on the
            # fingers' surface, in front of its knuckles, and the fit keeps it there: the mirror
            # of the true palm, which the data alone hardly tell apart. Each hand is calibrated
            # a second time from the wrist behind its knuckles (_far_wrist_depth), and the start
            # whose fit has the lower energy is kept, per hand
            far = _far_wrist_depth(observed_px[rows], observed[rows], start, focal, z_unit, prior_lengths.to(dtype))
            other = calibration_fit(rows, far)
            far_wrist = other.energy < result.energy  # (H,)
            result = result.choose(far_wrist, other)
            if len(chunks) > 1 and bool(far_wrist.any()):
                # the chunks' own first solves start from the far wrist too, for the hands it won
                for block in blocks:
                    here = depth_out[block]
                    alternative = _far_wrist_depth(observed_px[block], observed[block], here, focal, z_unit,
                                                   prior_lengths.to(dtype))
                    depth_out[block] = torch.where(far_wrist.view(1, -1, 1), alternative, here)
        if len(chunks) == 1:
            rays_out, depth_out, first_pass_done = result.rays_px, result.depth_units, True
        log_lengths, hands, motion_sigma, occ_k = result.log_lengths, result.handedness, result.motion_sigma, result.occluder_k
    lengths_m = torch.exp(log_lengths)

    # the result, chunk_frames frames at a time: into the sink as soon as no later chunk changes them
    energy = torch.zeros((F, H), dtype=dtype, device=device)
    summary = _Summary(rays_out, depth_out, problem, observed, torch.exp(log_lengths), weights, out_dtype, out)
    previous_stop = 0
    for index, (start, stop) in enumerate(chunks):
        # the frames before the next chunk's are final once this chunk is solved (and blended)
        final = chunks[index + 1][0] if index + 1 < len(chunks) else F
        rows = torch.arange(start, stop, device=device)
        if not bool(active[rows].any()):
            previous_stop = stop
            if out is not None:
                summary.up_to(final)
            continue
        chunk = problem(rows)
        r, d = rays_out[rows], depth_out[rows]
        if not first_pass_done:
            # the calibration's first solve (no flexion prior, half the iterations) on this chunk:
            # from the measured depths, the flexion prior can tip a whole hand into a worse basin
            # that no later step leaves (the first 1024 frames of a 10-minute session came out at
            # 24.9 mm, against 18.0 mm when the same frames were solved as a session of their own)
            r, d, _ = _minimise(problem(rows, False), r, d, log_lengths, replace(weights, iterations=weights.iterations // 2),
                                False, energy_fn)
        # 3. the joints the data did not place start again from their chains (a first fit can
        #    settle on a finger's mirror solution, which no small step leaves), then the final fit
        d = _chain_start(r, d, _unplaced(_points(r, d, chunk), chunk, weights), chunk, lengths_m)
        r, d, _ = _minimise(chunk, r, d, log_lengths, weights, False, energy_fn)
        with torch.no_grad():
            energy[rows] = _frame_energy(r, d, log_lengths, chunk, weights)
        # the overlap with the previous chunk: blend linearly so the two solutions meet without a step
        overlap = max(previous_stop - start, 0)
        if overlap > 0:
            blend = torch.linspace(0, 1, overlap + 2, dtype=dtype, device=device)[1:-1].view(-1, 1, 1)
            r[:overlap] = (1 - blend.unsqueeze(-1)) * rays_out[start:start + overlap] + blend.unsqueeze(-1) * r[:overlap]
            d[:overlap] = (1 - blend) * depth_out[start:start + overlap] + blend * d[:overlap]
        rays_out[rows], depth_out[rows] = r, d
        previous_stop = stop
        if out is not None:
            summary.up_to(final)

    result = summary.up_to(F)
    used_sigma = motion_sigma if motion_sigma is not None else torch.full((H,), weights.acceleration_sigma_m_s2)
    used_hands = hands if hands is not None else torch.zeros(H)
    used_k = occ_k if occ_k is not None else torch.full((H, NUM_KEYPOINTS), weights.occluder_sigmas)
    return result._replace(motion_sigma_m_s2=used_sigma.to(device=device, dtype=out_dtype),
                           handedness=used_hands.to(device=device, dtype=out_dtype),
                           occluder_k=used_k.to(device=device, dtype=out_dtype), far_wrist=far_wrist,
                           energy=energy.to(out_dtype))


class _Summary:
    """:func:`_summarise` of the whole session ``w.chunk_frames`` frames at a time, each block
    converted to ``out_dtype`` straight into the result (every output is per joint and frame: the
    same numbers as one whole-session call, without its float32 temporaries next to the result).

    ``problem(rows)`` is the session's :class:`_Problem` over the frames ``rows`` (a slice);
    ``out``: the arrays the blocks go into (``fit_hands``' sink; None: new tensors). The solution
    ``rays_px`` / ``depth_units`` is read when a block is summarised (:meth:`up_to`)."""

    def __init__(self, rays_px: Tensor, depth_units: Tensor, problem, observed: Tensor, lengths: Tensor,
                 w: FitWeights, out_dtype: torch.dtype, out: dict | None = None):
        F, H = rays_px.shape[:2]
        device = rays_px.device
        self.rays_px, self.depth_units, self.problem, self.observed, self.lengths, self.w = (
            rays_px, depth_units, problem, observed, lengths, w)
        if out is not None:
            missing = [name for name in PER_FRAME_FIELDS if name not in out]
            if missing:
                raise ValueError(f"out needs an array for every per-frame field; missing {missing}")
            arrays = {name: out[name] for name in PER_FRAME_FIELDS}
        else:
            arrays = dict(
                points=torch.empty((F, H, NUM_KEYPOINTS, 3), dtype=out_dtype, device=device),
                valid=torch.empty((F, H, NUM_KEYPOINTS), dtype=torch.bool, device=device),
                evidence=torch.empty((F, H, NUM_KEYPOINTS), dtype=torch.int8, device=device),
                residual_px=torch.empty((F, H, NUM_KEYPOINTS), dtype=out_dtype, device=device),
                residual_depth_m=torch.empty((F, H, NUM_KEYPOINTS), dtype=out_dtype, device=device),
                sigma_m=torch.empty((F, H, NUM_KEYPOINTS), dtype=out_dtype, device=device),
                fitted=torch.empty((F, H), dtype=torch.bool, device=device),
            )
        self.result = HandFit(**arrays, lengths=lengths.to(out_dtype),
                              motion_sigma_m_s2=torch.zeros(0),  # set by fit_hands
                              handedness=torch.zeros(0))
        self.frames, self.done, self.out_dtype = F, 0, out_dtype

    def up_to(self, final: int) -> HandFit:
        """Summarise and write every block of frames that lies before ``final`` (all at the
        session's end); the result (complete once ``final`` is the frame count)."""
        step = max(self.w.chunk_frames, 1)
        while self.done < self.frames and (self.done + step <= final or final >= self.frames):
            rows = slice(self.done, self.done + step)
            block = self.problem(rows)
            piece = _summarise(_points(self.rays_px[rows], self.depth_units[rows], block), self.rays_px[rows], block,
                               self.observed[rows], self.lengths, self.w)
            for name in PER_FRAME_FIELDS:
                value = getattr(piece, name)
                target = getattr(self.result, name)
                if isinstance(target, Tensor):
                    target[rows] = value
                else:  # a sink's array: the rows in its dtype, as a tensor's assignment converts them
                    target[rows] = value.to(self.out_dtype if value.is_floating_point() else value.dtype)
            self.done = min(self.frames, self.done + step)
        return self.result


def _summarise(points: Tensor, rays_px: Tensor, problem: _Problem, observed: Tensor, lengths: Tensor, w: FitWeights) -> HandFit:
    nan = float("nan")
    valid = observed & problem.active.unsqueeze(-1)
    residual_px = torch.linalg.vector_norm(rays_px - problem.observed_px, dim=-1)
    residual_depth = points[..., 2] - problem.measured
    r = residual_depth / w.depth_sigma_m
    evidence = torch.full(valid.shape, EVIDENCE_UNMEASURED, dtype=torch.int8, device=points.device)
    k = _occluder_k(problem, w)
    evidence = torch.where(problem.has_depth & (r > k), EVIDENCE_OCCLUDED, evidence)
    evidence = torch.where(problem.has_depth & (r < -w.background_sigmas), EVIDENCE_BACKGROUND, evidence)
    core = problem.has_depth & (r <= k) & (r >= -w.background_sigmas)
    evidence = torch.where(core, EVIDENCE_MEASURED, evidence).to(torch.int8)
    evidence = torch.where(valid, evidence, torch.zeros_like(evidence))
    # a joint on its own surface is known to the depth noise; one placed by the model carries the
    # bones' freedom as well (a bone's length scale, about one finger segment's 15 %, ~ 5 mm per link)
    sigma = torch.where(evidence == EVIDENCE_MEASURED, w.depth_sigma_m, 2.5 * w.depth_sigma_m).to(points.dtype)
    # and a joint the fit put away from its detection is one whose evidence disagrees: the
    # residual in units of the detector's noise widens it (sigma x sqrt(1 + (e / sigma_px)^2); on
    # the trajectory stage's palm fit this ranks the frames' real orientation error, the flat
    # sigma did not: scripts/bench_palm_sources.py)
    sigma = sigma * torch.sqrt(1 + (torch.nan_to_num(residual_px) / w.pixel_sigma_px) ** 2).to(points.dtype)
    return HandFit(
        points=torch.where(valid.unsqueeze(-1), points, nan),
        valid=valid,
        evidence=evidence,
        residual_px=torch.where(valid, residual_px, nan),
        residual_depth_m=torch.where(valid & problem.has_depth, residual_depth, nan),
        sigma_m=torch.where(valid, sigma, nan),
        lengths=lengths,
        fitted=problem.active,
        motion_sigma_m_s2=torch.zeros(0),  # set by fit_hands
        handedness=torch.zeros(0),
    )


def far_wrist_depths(uv: Tensor, depth_m: Tensor, camera: PinholeCamera, prior_lengths: Tensor) -> Tensor:
    """Depths with the wrist (and thumb CMC) behind the knuckles: :func:`_far_wrist_depth` in pixels and metres.

    Args:
        uv: ``(*, H, 21, 2)`` detections, NaN where missing. depth_m: ``(*, H, 21)`` the knuckles'
            (and the rest's) depths, metres. prior_lengths: ``(E,)`` metres.

    Returns:
        ``(*, H, 21)`` metres: ``depth_m`` with the wrist and CMC moved where the far root is defined.
    """
    seen = torch.isfinite(uv).all(-1)
    focal = torch.tensor([camera.fx, camera.fy], dtype=depth_m.dtype, device=depth_m.device)
    one = torch.ones((), dtype=depth_m.dtype, device=depth_m.device)
    return _far_wrist_depth(_observed_px(uv, seen, camera, focal), seen, depth_m, focal, one, prior_lengths.to(depth_m))


#: the wrist and the thumb CMC: the joints the far wrist start moves (:func:`_far_wrist_depth`)
_WRIST_CMC = torch.tensor([j in (0, 1) for j in range(NUM_KEYPOINTS)])


class OnlineHandFit:
    """The fit frame by frame, for live use: bone lengths calibrated once, then frozen.

    Every new frame is solved together with the ``window - 1`` frames before it (their detections
    and depths are kept; the motion prior needs them), with ``weights.iterations`` L-BFGS
    iterations (by ``weights.solver``; the calibration fits use the offline defaults' solver and
    iterations); only the newest frame is returned, so nothing waits for the future. Each joint
    starts from its measured depth, where it has none from where the previous solve left it
    (starting every joint of the frames solved before from their previous solutions changed
    nothing measurable: the newest frame's convergence is the limit).

    The wrist and the thumb CMC are solved from two starts per hand, in one batch, and the one
    with the lower energy over the window is kept (:meth:`_solve_from_starts`): from their
    measured depths, and from where the previous solves found them hidden (``warm_depth``;
    frames without their detection carry the last solved depth on), so a wrist hidden behind
    its own fingers stays behind them and one that a solve pushed behind a surface that is its
    own comes back.

    Until ``calibration_frames`` frames with a fitted hand have been seen the table lengths are
    used; then the lengths are fitted once on those frames (as :func:`fit_hands` does offline,
    both calibration wrist starts included) and frozen, and the hands whose calibration kept the
    wrist behind the knuckles (``HandFit.far_wrist``) start their next solve's wrist there
    (:func:`far_wrist_depths`). That choice is made early as well: after ``wrist_check_frames``
    frames the same two-start calibration fit runs on them for the wrist start alone (a hand
    held out to the camera would otherwise keep the palm's mirror, the wrist ~10 cm in front of
    the knuckles, until the calibration; a second check at twice the frames changed nothing
    measurable and slowed the steps while it ran); the calibration decides again with all its
    frames. ``revision`` counts, per hand, the changes of model (wrist start, lengths), so that
    what is built from the joints (a palm template) can start again.

    Args:
        camera, prior_lengths, angle_limits, handedness: as :func:`fit_hands` (``H`` hands).
        weights: noise scales; ``iterations`` per frame (default 10 here: a warm start needs few).
        window: frames solved together (>= 3 for the motion prior).
        calibration_frames: frames kept for the one-off length fit.
        wrist_check_frames: frames with a fitted hand after which the wrist start is chosen
            early (0, or not below ``calibration_frames``: at the calibration only).
        compile: solve every window compiled, in the full window's shape (a window not yet full
            padded with empty frames): :func:`compiled_energy`, or with ``weights.solver ==
            "batched"`` :func:`compiled_hand_energies_and_gradient` and the compiled L-BFGS update
            (about 10x faster per step once compiled; call :meth:`warm_up` before the first frame,
            or the first frame waits for the compilation).
        background: run the calibration fits (the wrist check, the lengths) beside the steps, which
            go on with what they have until a fit is done (live: no step takes the whole fit, ~1 s):
            "process" in a worker process of its own (started at :meth:`warm_up`, or at the first
            fit; :mod:`kernels.background`), "thread" on a worker thread (it shares the
            interpreter's lock with the steps, which then take ~3x as long), False: in the step
            that completes the frames (True means "thread"). :meth:`close` stops the worker.
        background_nice: the worker process's niceness (POSIX): at 19 the scheduler gives the
            cores to the steps first and the fit what is left (a machine whose cores the live
            loop fills calibrates late).
        lag: frames a result waits for (fixed-lag smoothing): :meth:`step` returns the frame
            ``lag`` steps back, solved with the frames after it as well. A frame seen from both
            sides in time is placed nearer to where the offline fit puts it (one frame: the
            joints' median distance to the offline fit 6.5 -> 5.7 mm at 10 iterations, 4.5 ->
            3.1 at 20, on a simulated 8 s traction), at ``lag`` frame periods of latency.
    """

    def __init__(self, camera: PinholeCamera, prior_lengths: Tensor, angle_limits: Tensor,
                 weights: FitWeights = FitWeights(iterations=10), handedness: Tensor | None = None,
                 window: int = 6, calibration_frames: int = 150, compile: bool = False,
                 background: bool | str = False, lag: int = 0, wrist_check_frames: int = 30,
                 background_nice: int = 19) -> None:
        if window < 3:
            raise ValueError(f"window must be >= 3 frames, got {window}")
        if not 0 <= lag < window:
            raise ValueError(f"lag must be in [0, window), got {lag} for a window of {window}")
        self.camera, self.prior_lengths, self.angle_limits = camera, prior_lengths, angle_limits
        self.weights, self.handedness, self.window = weights, handedness, window
        background = "thread" if background is True else background
        if background not in (False, *BACKGROUND_MODES):
            raise ValueError(f"background must be False, True or one of {BACKGROUND_MODES}, got {background!r}")
        self.calibration_frames, self.compile, self.background = calibration_frames, compile, background
        self._worker = BackgroundWorker(background, "handfit-calibration", nice=background_nice) if background else None
        self.lag, self.wrist_check_frames = lag, wrist_check_frames
        self._steps = 0
        self._last: HandFit | None = None  # the last window's solve
        self.lengths: Tensor | None = None  # (H, E) once calibrated
        # (H,) the motion prior's scale, and (H,) the palm side, from the calibration (the
        # weights' floor and the given labels until then)
        self.motion_sigma: Tensor | None = None
        self.occluder_k: Tensor | None = None  # (H, 21) once calibrated
        # (kind, concurrent.futures.Future) of a fit on the worker: "wrist" (the early wrist check) or "lengths"
        self._pending: tuple[str, object] | None = None
        self._wrist_checked = not 0 < wrist_check_frames < calibration_frames  # (or none to run)
        self.far_wrist: Tensor | None = None  # (H,) the wrist start in use: behind the knuckles, or measured
        self.revision: Tensor | None = None  # (H,) int64, +1 per change of a hand's wrist start or lengths
        # per frame of the window: uv, confidence, measured depth, time, the last solve's depths and
        # which joints it found hidden (None before the first solve)
        self._recent: list[tuple[Tensor, Tensor, Tensor, float, Tensor | None, Tensor | None]] = []
        self._restart: Tensor | None = None  # (H,) hands whose next solve starts the wrist and CMC afresh
        self._calibration: list[tuple[Tensor, Tensor, Tensor, float]] = []
        self._calibration_seen = 0  # frames of ``_calibration`` with a detected hand

    @property
    def calibrated(self) -> bool:
        return self.lengths is not None

    @property
    def calibrating(self) -> bool:
        """A calibration fit (the wrist check, the lengths) runs on the background worker now."""
        return self._pending is not None

    def step(self, uv: Tensor, confidence: Tensor, measured_depth: Tensor, timestamp: float) -> HandFit | None:
        """One frame: ``uv (H, 21, 2)``, ``confidence (H, 21)``, ``measured_depth (H, 21)`` metres, its time in seconds.

        Returns:
            :class:`HandFit` of one frame (``points (1, H, 21, 3)`` ...): this one, or with ``lag``
            the one ``lag`` steps before it (None for the first ``lag`` steps; :meth:`flush`
            gives the last ones at the end).
        """
        if uv.dim() != 3 or uv.shape[-2:] != (NUM_KEYPOINTS, 2):
            raise ValueError(f"uv must have shape (H, 21, 2), got {tuple(uv.shape)}")
        self._steps += 1
        previous = self._recent[-1] if self._recent else (None,) * 6
        self._recent.append((uv, confidence, measured_depth, float(timestamp), previous[4], previous[5]))
        self._recent = self._recent[-self.window:]
        if self.revision is None:
            self.revision = torch.zeros(uv.shape[0], dtype=torch.int64)
        if self._pending is not None and self._pending[1].done():
            kind, future = self._pending
            self._pending = None
            self._adopt(self._worker.result(future), lengths=kind == "lengths")  # re-raises the worker's error
        if not self.calibrated and (self._pending is None or self._pending[0] == "wrist"):
            self._calibration.append((uv, confidence, measured_depth, float(timestamp)))
            self._calibration_seen += bool(confidence.gt(0).any())
        # with ``compile`` a window not yet full is padded at its start with frames without
        # detections (no hand fitted there: they add no term), so every step is the compiled solve
        # of the full window's shape; solved plainly instead, each of the first frames took 2-4x a
        # compiled step (32-56 ms at 10-15 iterations, over a 30 fps camera's frame interval)
        pad = self.window - len(self._recent) if self.compile else 0
        empty = (torch.full_like(uv, float("nan")), torch.zeros_like(confidence), torch.full_like(measured_depth, float("nan")))
        stack = lambda i: torch.stack([empty[i]] * pad + [frame[i] for frame in self._recent])  # noqa: E731
        first_time = self._recent[0][3]
        times = torch.tensor([first_time - (pad - k) / 30.0 for k in range(pad)] + [frame[3] for frame in self._recent],
                             dtype=torch.float64)
        start = torch.stack([empty[2]] * pad + [frame[4] if frame[4] is not None else torch.full_like(frame[2], float("nan"))
                                                for frame in self._recent])
        hidden = torch.stack([torch.zeros_like(confidence, dtype=torch.bool)] * pad +
                             [frame[5] if frame[5] is not None else torch.zeros_like(frame[1], dtype=torch.bool)
                              for frame in self._recent])
        lengths = self.lengths if self.calibrated else self.prior_lengths.expand(uv.shape[0], -1)
        motion = self.motion_sigma if self.calibrated else self._floor(uv.shape[0])
        # always a tensor, so a compiled solve keeps one signature before and after calibrating
        occluder = self.occluder_k if self.occluder_k is not None else self._default_k(uv.shape[0], uv.dtype)
        compiled = self.compile  # (the window's one shape, one compilation)
        # a joint starts from its measured depth; the wrist and the CMC, where the last solve found
        # that surface not their own (occluded, or the background past them), from where that solve
        # left them as well: a wrist hidden behind its fingers stays behind them from frame to
        # frame, where the measured start would sit it on them (warm-starting every hidden joint
        # as the only start cost the fingers behind the leather ~1 mm)
        wrist_cmc = _WRIST_CMC.to(hidden.device)
        warm = torch.where(hidden & wrist_cmc, start, float("nan"))
        if self._restart is not None:
            # the wrist start changed for these hands: the window starts their wrist and CMC once
            # behind the knuckles (from its measured depth it would keep the palm's mirror), or
            # back at the measured depth
            far = far_wrist_depths(stack(0), torch.where(torch.isfinite(start), start, stack(2)), self.camera,
                                   self.prior_lengths)
            fresh = torch.where(self.far_wrist.to(warm.device).view(1, -1, 1), far, float("nan"))
            warm = torch.where(self._restart.to(warm.device).view(1, -1, 1) & wrist_cmc, fresh, warm)
            self._restart = None
        # solved from that start and from the measured depths, the lower energy kept per hand:
        # either alone settles wrongly on real motion (the measured one keeps a hidden wrist on the
        # fingers in front of it, the palm's mirror; the warm one keeps a wrist that a solve once
        # pushed behind the surface there while it is in view). A third start with every hidden
        # joint warm won on some scenes and lost on others (this online fit alone on bench_scenes'
        # inputs, all joints of frames 30-150: clap 25.5 -> 23.6 mm, paddle 20.1 -> 18.4, pinch
        # 29.9 -> 30.1, confidence-demo 15.8 -> 16.1), so it is not used. (Two starts even where no
        # hand has a warm one: one compiled shape; a single solve there saved ~2 % of the time.)
        warms = [warm, torch.full_like(warm, float("nan"))]
        result = _frames(self._solve_from_starts(stack(0), stack(1), stack(2), times, start, warms, lengths, motion,
                                                 occluder, compiled), slice(pad, None))
        depth = torch.where(result.valid, result.points[..., 2], float("nan"))
        hidden_now = (result.evidence == EVIDENCE_OCCLUDED) | (result.evidence == EVIDENCE_BACKGROUND)
        # a wrist or CMC this solve left out (not detected in that frame) keeps what its frame started
        # from, so a hidden wrist stays behind the knuckles across a frame without its detection
        carry = ~torch.isfinite(depth) & wrist_cmc
        self._recent = [frame[:4] + ((depth[i], hidden_now[i]) if frame[4] is None else
                                     (torch.where(carry[i], frame[4], depth[i]), torch.where(carry[i], frame[5], hidden_now[i])))
                        for i, frame in enumerate(self._recent)]
        self._last = result
        if not self.calibrated and self._pending is None:
            if self._calibration_seen >= self.calibration_frames:
                frames, self._calibration, self._calibration_seen = self._calibration, [], 0
                self._run("lengths", frames)
            elif not self._wrist_checked and self._calibration_seen >= self.wrist_check_frames:
                self._wrist_checked = True
                self._run("wrist", list(self._calibration))
        if self._steps <= self.lag:
            return None
        return _frame_of(result, -1 - self.lag)

    def flush(self) -> list[HandFit]:
        """At the end of the stream: the ``lag`` frames :meth:`step` still holds, oldest first, from the last solve."""
        if self._last is None or self.lag == 0:
            return []
        held = min(self.lag, self._steps)
        return [_frame_of(self._last, i) for i in range(-held, 0)]

    def warm_up(self, hands: int, dtype: torch.dtype = torch.float64) -> bool:
        """Compile the full window's solve before the first frame (with ``compile``), on a made-up window.

        Two solves (of ``2H`` hands: the window's two starts): the compiler specialises on the
        first call's inputs and generalises on the second. Where compiling fails (no C++ compiler
        for inductor, an unsupported platform) ``compile`` is switched off with a warning and the
        plain energy is used.

        Args:
            hands: ``H`` of the frames :meth:`step` will get. dtype: their dtype.

        Returns:
            True when the compiled solve is in use.
        """
        if self._worker is not None:
            self._worker.start()  # a worker process imports torch meanwhile
        if not self.compile:
            return False
        camera = self.camera
        joints = torch.arange(NUM_KEYPOINTS, dtype=dtype)
        uv = torch.stack((camera.cx + 3.0 * joints, camera.cy + 2.0 * (joints % 5)), dim=-1).expand(self.window, hands, -1, -1)
        confidence = torch.ones(self.window, hands, NUM_KEYPOINTS, dtype=dtype)
        lengths = self.prior_lengths.to(dtype).expand(hands, -1)
        try:
            for depth in (0.8, 0.9):
                measured = (depth + 0.002 * joints).expand(self.window, hands, -1)
                times = torch.arange(self.window, dtype=torch.float64) / 30.0 + depth
                nowhere = torch.full_like(measured, float("nan"))
                self._solve_from_starts(uv, confidence, measured, times, nowhere, [nowhere] * 2, lengths,
                                        self._floor(hands), self._default_k(hands, dtype), compiled=True)
        except Exception as exc:  # inductor's failures have no common base class
            import warnings

            warnings.warn(f"torch.compile of the online fit failed ({type(exc).__name__}: {exc}); "
                          "using the plain energy", RuntimeWarning, stacklevel=2)
            self.compile = False
        return self.compile

    def _solve_from_starts(self, uv: Tensor, confidence: Tensor, measured_depth: Tensor, times: Tensor, start: Tensor,
                           warms: list[Tensor], lengths: Tensor, motion: Tensor, occluder: Tensor,
                           compiled: bool) -> HandFit:
        """The window solved from several starts per hand in one batch, kept per hand by the lowest energy.

        Args:
            uv, confidence, measured_depth, times: the window (``(W, H, 21, ...)``, ``(W,)``), as
                :func:`fit_hands`. start: ``(W, H, 21)`` metres where the measured depth is missing.
            warms: ``S`` starts, each ``(W, H, 21)`` metres, NaN where the joint starts from its
                measurement (``fit_hands``' ``warm_depth``); solved as ``S * H`` hands.
            lengths: ``(H, E)``. motion: ``(H,)``. occluder: ``(H, 21)``. compiled: as :func:`fit_hands`.
        """
        H, S = uv.shape[1], len(warms)
        frames_repeated = lambda x: torch.cat((x,) * S, dim=1)  # noqa: E731
        hands_repeated = lambda x: torch.cat((x,) * S, dim=0)  # noqa: E731
        handedness = None if self.handedness is None else hands_repeated(torch.as_tensor(self.handedness))
        every = fit_hands(frames_repeated(uv), frames_repeated(confidence), frames_repeated(measured_depth), times,
                          self.camera, self.prior_lengths, self.angle_limits, self.weights,
                          init_depth=frames_repeated(start), lengths=hands_repeated(lengths), handedness=handedness,
                          motion_sigma=hands_repeated(motion), compiled=compiled, occluder_k=hands_repeated(occluder),
                          warm_depth=torch.cat(warms, dim=1))
        best = every.energy.sum(0).view(S, H).argmin(0)  # (H,) the start kept per hand

        def pick(value: Tensor, axis: int) -> Tensor:
            solves = torch.stack(value.split(H, dim=axis))  # (S, ...)
            index = best.to(value.device).view([1] + [H if d == axis else 1 for d in range(value.dim())])
            return solves.gather(0, index.expand((1,) + solves.shape[1:]))[0]

        per_hand = ("lengths", "motion_sigma_m_s2", "handedness", "occluder_k")
        return every._replace(**{name: pick(getattr(every, name), 1) for name in PER_FRAME_FIELDS + ("energy",)},
                              **{name: pick(getattr(every, name), 0) for name in per_hand})

    def _default_k(self, hands: int, dtype: torch.dtype) -> Tensor:
        return torch.full((hands, NUM_KEYPOINTS), self.weights.occluder_sigmas, dtype=dtype)

    def _floor(self, hands: int) -> Tensor:
        return torch.full((hands,), self.weights.acceleration_sigma_m_s2, dtype=self.prior_lengths.dtype)

    def close(self) -> None:
        """Stop the background worker (a fit in flight is abandoned); the steps go on without it."""
        if self._worker is not None:
            self._worker.close()
        self._pending = None

    def _run(self, kind: str, frames: list[tuple[Tensor, Tensor, Tensor, float]]) -> None:
        """The calibration fit of ``frames``, on the worker with ``background``; ``kind`` "wrist"
        adopts its wrist start only, "lengths" all of it."""
        stack = lambda i: torch.stack([frame[i] for frame in frames]).cpu().numpy()  # noqa: E731
        times = torch.tensor([frame[3] for frame in frames], dtype=torch.float64).numpy()
        handedness = None if self.handedness is None else torch.as_tensor(self.handedness).cpu().numpy()
        job = (self.camera, self.prior_lengths.cpu().numpy(), self.angle_limits.cpu().numpy(),
               replace(self.weights, iterations=FitWeights().iterations, solver=FitWeights().solver), handedness, stack(0), stack(1), stack(2), times)
        if self._worker is not None:
            self._pending = (kind, self._worker.submit(calibration_job, *job))
        else:
            self._adopt(calibration_job(*job), lengths=kind == "lengths")

    def _adopt(self, found: dict, lengths: bool = True) -> None:
        """Take the calibration fit's wrist start per hand, and with ``lengths`` freeze the rest of
        what it found: the lengths, the motion prior's scale, the palm side, how often each joint
        is hidden (the depth mixture's switch points). ``found``: :func:`calibration_job`'s arrays."""
        device = self.prior_lengths.device
        calibration = {name: None if value is None else torch.from_numpy(value).to(device) for name, value in found.items()}
        picked = calibration["far_wrist"]
        if picked is not None:
            picked = picked.cpu()
            now = self.far_wrist if self.far_wrist is not None else torch.zeros_like(picked)
            changed = picked != now
            self.far_wrist = picked
            self._restart = changed if bool(changed.any()) else None
            self.revision = self.revision + changed
        if not lengths:
            return
        self.revision = self.revision + 1
        self.lengths, self.motion_sigma = calibration["lengths"], calibration["motion_sigma_m_s2"]
        self.occluder_k = calibration["occluder_k"]
        if self.handedness is not None:
            found_side = calibration["handedness"]
            self.handedness = torch.where(found_side != 0, found_side, torch.as_tensor(self.handedness).to(found_side))


#: what :meth:`OnlineHandFit._adopt` takes from a calibration fit
CALIBRATION_FIELDS = ("far_wrist", "lengths", "motion_sigma_m_s2", "occluder_k", "handedness")


def calibration_job(camera: PinholeCamera, prior_lengths, angle_limits, weights: FitWeights, handedness,
                    uv, confidence, measured_depth, timestamps) -> dict:
    """The online fit's calibration: the offline fit of its frames (as :func:`fit_hands` calibrates
    a session), in numpy arrays both ways, so that it runs as well in a worker process
    (:class:`OnlineHandFit` with ``background="process"``) as in the caller's.

    Args:
        camera, weights: as :func:`fit_hands`. prior_lengths ``(E,)``, angle_limits ``(21, 2)``,
            handedness ``(H,)`` or None, uv ``(F, H, 21, 2)``, confidence ``(F, H, 21)``,
            measured_depth ``(F, H, 21)`` metres, timestamps ``(F,)`` seconds: numpy arrays.

    Returns:
        ``{name: array or None}`` of the :class:`HandFit` fields in :data:`CALIBRATION_FIELDS`.
    """
    tensor = torch.from_numpy
    fit = fit_hands(tensor(uv), tensor(confidence), tensor(measured_depth), tensor(timestamps), camera,
                    tensor(prior_lengths), tensor(angle_limits), weights,
                    handedness=None if handedness is None else tensor(handedness))
    return {name: None if getattr(fit, name) is None else getattr(fit, name).cpu().numpy() for name in CALIBRATION_FIELDS}
