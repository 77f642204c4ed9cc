"""Articulated 21-keypoint hand holding the leather in the grasp of thesis Figure 37.

The hand is built in a local frame, then placed so that its *pinch frame* (where the leather
passes between the thumb and the index finger) follows the motion. Everything is vectorised over
time ``T`` with numpy (float64); the renderer turns the result into capsules.

Local coordinates of both hands (right-handed): x distal (wrist towards the middle MCP, which
lies exactly on +x), z palmar (out of the palm), y ulnar for the right hand and radial for the
left hand, so the left hand is the mirror image of the right one and both are placed with proper
rotations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handtraj.kernels.hand_model import FINGER_CHAINS, FINGER_NAMES, LEFT, NUM_KEYPOINTS, PARENT
from handtraj.tensorpipe.config import HandConfig

from .config import SimHandConfig


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def person_bone_lengths(model: HandConfig, sim: SimHandConfig, rng: np.random.Generator) -> np.ndarray:
    """This simulated person's bones: the generic table, one overall scale, then every bone on its own.

    Real hands differ from an anthropometric table bone by bone, not by one factor (measured on
    real annotated hands: true / table ratios per bone of 0.69-1.38 after scaling). So the
    person's size is a log-normal factor (``person_scale_sd``) times ``bone_scale``, and each bone
    is a further log-normal factor of ``person_bone_sd``, clipped to ``bone_ratio_limits`` (what
    is anatomically possible for a bone relative to the scaled table).

    Returns:
        ``(5, 4)`` metres, fingers in FINGER_NAMES order, bones from the wrist outwards.
    """
    generic = np.array([model.bone_lengths_m[f] for f in FINGER_NAMES], dtype=np.float64)
    scale = sim.bone_scale * np.exp(sim.person_scale_sd * rng.standard_normal())
    low, high = sim.bone_ratio_limits
    factors = np.clip(np.exp(sim.person_bone_sd * rng.standard_normal(generic.shape)), low, high)
    return generic * scale * factors


@dataclass
class GraspAngles:
    """Joint flexion over time, radians: ``mcp``, ``pip``, ``dip`` each ``(T, 4)`` (index..little)."""

    mcp: np.ndarray
    pip: np.ndarray
    dip: np.ndarray


@dataclass(frozen=True)
class GripWobble:
    """Random parameters of the slow grip changes (drawn once, evaluated at any times)."""

    frequency_hz: np.ndarray  #: (3 joints, 3 sinusoids, 4 fingers)
    phase: np.ndarray  #: same shape, radians

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "GripWobble":
        return cls(frequency_hz=rng.uniform(0.05, 0.35, size=(3, 3, 4)), phase=rng.uniform(0, 2 * np.pi, size=(3, 3, 4)))


def grasp_angles(sim: SimHandConfig, times: np.ndarray, wobble: GripWobble) -> GraspAngles:
    """The Figure 37 grasp with slow, smooth variations of the grip (sums of sinusoids).

    Args:
        times: ``(T,)`` seconds.

    Returns:
        flexion angles, never negative (no hyperextension in this grasp).
    """
    times = np.asarray(times, dtype=np.float64)
    amp = np.radians(sim.flexion_variation_deg) / np.sqrt(3.0)
    out = []
    for joint, base_deg in enumerate((sim.mcp_flexion_deg, sim.pip_flexion_deg, sim.dip_flexion_deg)):
        base = np.radians(np.asarray(base_deg, dtype=np.float64))
        wave = np.sin(2 * np.pi * wobble.frequency_hz[joint][None] * times[:, None, None] + wobble.phase[joint][None]).sum(axis=1)
        out.append(np.maximum(base[None] + amp * wave, 0.0))
    return GraspAngles(*out)


def _thumb_chain(cmc: np.ndarray, target: np.ndarray, lengths: np.ndarray, knuckle_side: np.ndarray) -> np.ndarray:
    """Planar 3-link thumb from the CMC to ``target`` with equal bends at MCP and IP.

    Args:
        cmc, target, knuckle_side: ``(T, 3)``; the bent joints bulge towards ``knuckle_side``.
        lengths: ``(3,)`` CMC->MCP, MCP->IP, IP->tip.

    Returns:
        ``(T, 3, 3)`` MCP, IP and tip positions (the tip is on ``target`` when it is in reach).
    """
    span = target - cmc
    reach = np.linalg.norm(span, axis=-1)
    u = span / reach[:, None]
    side = knuckle_side - (knuckle_side * u).sum(-1, keepdims=True) * u
    side = _unit(side)
    steps = np.arange(3)

    def first_angle(bend):
        # the chain's end lies on u: sum l_i sin(alpha - i*bend) = 0
        return np.arctan2((lengths * np.sin(steps * bend[:, None])).sum(-1), (lengths * np.cos(steps * bend[:, None])).sum(-1))

    def chain_reach(bend):
        alpha = first_angle(bend)
        return (lengths * np.cos(alpha[:, None] - steps * bend[:, None])).sum(-1)

    low = np.zeros_like(reach)
    high = np.full_like(reach, 1.3)
    for _ in range(40):  # reach decreases with the bend: bisection
        mid = 0.5 * (low + high)
        too_long = chain_reach(mid) > reach
        low = np.where(too_long, mid, low)
        high = np.where(too_long, high, mid)
    bend = 0.5 * (low + high)
    alpha = first_angle(bend)
    angles = alpha[:, None] - steps * bend[:, None]  # (T, 3)
    dirs = np.cos(angles)[..., None] * u[:, None] + np.sin(angles)[..., None] * side[:, None]
    return cmc[:, None] + np.cumsum(lengths[None, :, None] * dirs, axis=1)


#: the palm arches: the outer metacarpals lie slightly palmar of the middle one (index..little)
PALM_ARCH = np.array([0.06, 0.0, 0.07, 0.16])


def _fingers(keypoints: np.ndarray, bones: np.ndarray, angles: GraspAngles, sim: SimHandConfig, hand: int) -> None:
    """Fill the four fingers' keypoints (5..20) of ``(T, 21, 3)`` local ``keypoints`` in place.

    Each metacarpal leaves the wrist at its splay angle; flexion at MCP, PIP and DIP turns the
    finger from the metacarpal direction towards the palm (local +z), in one plane per finger.
    """
    T = keypoints.shape[0]
    x, _, z = np.eye(3)
    y = np.array([0.0, 1.0 if hand == LEFT else -1.0, 0.0])  # radial
    splay = np.radians(np.asarray(sim.metacarpal_splay_deg, dtype=np.float64))
    for k, chain in enumerate(FINGER_CHAINS[1:]):
        lengths = bones[k + 1]
        meta = _unit(np.cos(splay[k]) * x + np.sin(splay[k]) * y + PALM_ARCH[k] * z)
        side = _unit(z - (z @ meta) * meta)
        mcp = lengths[0] * meta
        keypoints[:, chain[0]] = mcp
        total = np.zeros(T)
        position = np.broadcast_to(mcp, (T, 3)).copy()
        for step, flex in enumerate((angles.mcp[:, k], angles.pip[:, k], angles.dip[:, k])):
            total = total + flex
            direction = np.cos(total)[:, None] * meta + np.sin(total)[:, None] * side
            position = position + lengths[step + 1] * direction
            keypoints[:, chain[step + 1]] = position


@dataclass
class LocalHand:
    """A hand in its local frame (see the module docstring), all ``(T, ...)`` metres.

    Attributes:
        keypoints: ``(T, 21, 3)`` joint centres.
        pinch_origin: ``(T, 3)`` mid-surface of the leather between thumb tip and index finger.
        pinch_finger: ``(T, 3)`` unit direction of the index middle phalanx (along the leather).
        pinch_normal: ``(T, 3)`` unit palmar normal of that phalanx (towards the thumb).
    """

    keypoints: np.ndarray
    pinch_origin: np.ndarray
    pinch_finger: np.ndarray
    pinch_normal: np.ndarray


def local_hand(
    bones: np.ndarray, angles: GraspAngles, sim: SimHandConfig, hand: int, leather_thickness_m: float
) -> LocalHand:
    """Joint centres of one hand holding the leather (thesis Figure 37 grasp).

    Args:
        bones: ``(5, 4)`` bone lengths, metres.
        angles: flexion over ``T`` frames.
        hand: LEFT or RIGHT (sets the mirror side of the thumb).
        leather_thickness_m: the thumb presses the leather onto the index finger.
    """
    T = angles.mcp.shape[0]
    radial = 1.0 if hand == LEFT else -1.0  # local +y is radial for the left hand, ulnar for the right
    x = np.array([1.0, 0.0, 0.0])
    y = np.array([0.0, radial, 0.0])  # radial direction
    z = np.array([0.0, 0.0, 1.0])  # palmar
    keypoints = np.zeros((T, NUM_KEYPOINTS, 3))
    _fingers(keypoints, bones, angles, sim, hand)
    # pinch frame on the index middle phalanx (keypoints 6 -> 7)
    pip, dip = keypoints[:, 6], keypoints[:, 7]
    finger = _unit(dip - pip)
    normal = _unit(z - (finger @ z)[:, None] * finger)
    origin = 0.5 * (pip + dip) + normal * (sim.radius_middle_m + 0.5 * leather_thickness_m)
    # thumb: CMC beside the wrist, tip on the other face of the leather
    thumb = bones[0]
    cmc = thumb[0] * _unit(0.62 * x + 0.62 * y + 0.30 * z)
    keypoints[:, 1] = cmc
    target = origin + normal * (0.5 * leather_thickness_m + sim.radius_thumb_m[3])
    knuckle = np.broadcast_to(_unit(y - 0.4 * z), (T, 3))
    keypoints[:, 2:5] = _thumb_chain(np.broadcast_to(cmc, (T, 3)), target, thumb[1:], knuckle)
    return LocalHand(keypoints=keypoints, pinch_origin=origin, pinch_finger=finger, pinch_normal=normal)


def pinch_basis(finger: np.ndarray, normal: np.ndarray, hand: int) -> np.ndarray:
    """``(T, 3, 3)`` rotation whose columns are (finger, normal, inward) of a pinch frame.

    ``inward`` points from the index towards the little finger (across the leather, towards the
    other hand); its sign follows the hand so that both hands' bases are proper rotations.
    """
    inward = np.cross(finger, normal) if hand == LEFT else np.cross(normal, finger)
    return np.stack((finger, normal, _unit(inward)), axis=-1)


def place_hand(local: LocalHand, hand: int, world_finger: np.ndarray, world_normal: np.ndarray,
               world_origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move a local hand so its pinch frame matches the given camera-frame pinch frame.

    Args:
        world_finger, world_normal: ``(T, 3)`` unit, orthogonal (finger direction along the
            leather, normal towards the thumb side).
        world_origin: ``(T, 3)`` pinch point, metres.

    Returns:
        keypoints ``(T, 21, 3)``, hand rotation ``(T, 3, 3)`` (camera <- local) and translation ``(T, 3)``.
    """
    local_basis = pinch_basis(local.pinch_finger, local.pinch_normal, hand)
    world_basis = pinch_basis(world_finger, world_normal, hand)
    rotation = world_basis @ np.swapaxes(local_basis, -1, -2)
    translation = world_origin - np.einsum("tij,tj->ti", rotation, local.pinch_origin)
    keypoints = np.einsum("tij,tkj->tki", rotation, local.keypoints) + translation[:, None]
    return keypoints, rotation, translation


def thesis_frame(keypoints: np.ndarray, triple: tuple[int, int, int] = (0, 9, 12)) -> np.ndarray:
    """Hand orientation from three keypoints (thesis eq. 4.1-4.5 with the final choice 0, 9, 12).

    z = v(o, b) normalised, x = v(o, c) x v(o, b) normalised, y = z x x; R = [x y z].

    Args:
        keypoints: ``(*, 21, 3)`` metres.

    Returns:
        ``(*, 3, 3)`` rotation matrices (columns x, y, z).
    """
    o, b, c = triple
    z = _unit(keypoints[..., b, :] - keypoints[..., o, :])
    x = _unit(np.cross(keypoints[..., c, :] - keypoints[..., o, :], keypoints[..., b, :] - keypoints[..., o, :]))
    y = np.cross(z, x)
    return np.stack((x, y, z), axis=-1)


def bone_radii(sim: SimHandConfig) -> np.ndarray:
    """``(21,)`` capsule radius of each bone (indexed by its child keypoint; entry 0 unused)."""
    radii = np.zeros(NUM_KEYPOINTS)
    radii[1:5] = sim.radius_thumb_m
    for chain in FINGER_CHAINS[1:]:
        radii[chain[0]] = sim.radius_metacarpal_m
        radii[chain[1]] = sim.radius_proximal_m
        radii[chain[2]] = sim.radius_middle_m
        radii[chain[3]] = sim.radius_distal_m
    return radii


def incident_bones(joint: int) -> tuple[int, ...]:
    """Bones (by child keypoint) that touch ``joint``: its own bone and the ones leaving it."""
    own = (joint,) if joint > 0 else ()
    return own + tuple(j for j in range(1, NUM_KEYPOINTS) if PARENT[j] == joint)


@dataclass
class FreeAngles:
    """Pose of a free (not grasping) hand over ``T`` frames, radians.

    Attributes:
        fingers: :class:`GraspAngles` of the four fingers (flexion, >= 0).
        thumb: ``(T, 3)`` thumb flexion at CMC (opposition towards the palm), MCP and IP.
        wrist_flexion: ``(T,)`` palmar flexion (+) / extension (-) of the hand against the forearm.
    """

    fingers: GraspAngles
    thumb: np.ndarray
    wrist_flexion: np.ndarray


def _rotate(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: ``v`` ``(T, ..., 3)`` about the unit ``axis`` ``(3,)`` by ``angle`` ``(T,)``."""
    c = np.cos(angle).reshape(angle.shape + (1,) * (v.ndim - 1))
    s = np.sin(angle).reshape(angle.shape + (1,) * (v.ndim - 1))
    return v * c + np.cross(axis, v) * s + axis * (v @ axis)[..., None] * (1 - c)


def free_hand(bones: np.ndarray, angles: FreeAngles, sim: SimHandConfig, hand: int) -> np.ndarray:
    """Joint centres of a free hand in its forearm frame (wrist at the origin, forearm along -x).

    The fingers flex in their planes (as in the grasp); the thumb leaves its CMC radially and
    distally and flexes at all three joints towards the palm and the little finger (opposition);
    the wrist flexion turns the whole hand about the wrist's radio-ulnar axis, palm-wards for
    positive angles, while the forearm keeps the local -x direction.

    Args:
        bones: ``(5, 4)`` metres.
        hand: LEFT or RIGHT (local +y is radial for the left hand, ulnar for the right).

    Returns:
        ``(T, 21, 3)`` metres.
    """
    T = angles.thumb.shape[0]
    radial = np.array([0.0, 1.0 if hand == LEFT else -1.0, 0.0])
    x, _, z = np.eye(3)
    keypoints = np.zeros((T, NUM_KEYPOINTS, 3))
    _fingers(keypoints, bones, angles.fingers, sim, hand)
    thumb = bones[0]
    cmc_dir = _unit(0.62 * x + 0.62 * radial + 0.30 * z)
    keypoints[:, 1] = thumb[0] * cmc_dir
    # at rest the thumb points radially-distally; flexion turns it towards the palm and ulnarly
    rest = _unit(0.72 * x + 0.62 * radial + 0.30 * z)
    towards = _unit(z - 0.5 * radial)
    bend_axis = _unit(np.cross(rest, towards))
    total = np.zeros(T)
    position = keypoints[:, 1].copy()
    for step in range(3):
        total = total + angles.thumb[:, step]
        direction = _rotate(np.broadcast_to(rest, (T, 3)), bend_axis, total)
        position = position + thumb[step + 1] * direction
        keypoints[:, 2 + step] = position
    flex_axis = _unit(np.cross(x, z))  # turns distal (x) towards palmar (z)
    return _rotate(keypoints, flex_axis, angles.wrist_flexion)

