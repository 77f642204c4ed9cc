"""The inspection movements of thesis Figure 56 and the scene they happen in.

A :class:`Performance` draws everything random about one recording once (the person's bones,
grip changes, sway) and can then be evaluated at any times: the camera's irregular frame times
and the motion-capture system's 60 Hz clock see the same movement.

Camera frame throughout (OpenCV: x right, y down, z forward, metres). The person faces the
camera, so their right hand (index 1) appears on the image's left (x < 0). Each hand pinches a
side edge of the leather (thesis Figure 37): thumb on the camera side, fingers behind the leather
pointing inwards, so the leather covers the fingers beyond the knuckles (thesis Figure 39).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from handtraj.kernels.hand_model import LEFT, PARENT, RIGHT
from handtraj.tensorpipe.config import HandConfig

from .config import FREE_MOTIONS, SimulationConfig
from .kinematics import (FreeAngles, GraspAngles, GripWobble, _rotate, bone_radii, free_hand, grasp_angles, local_hand,
                         person_bone_lengths, place_hand, thesis_frame)

#: side of each hand along the camera x axis (left hand on the image's right)
SIDE = {LEFT: 1.0, RIGHT: -1.0}
#: sheet coarse grid (rows down the leather, columns from the right hand to the left hand)
SHEET_ROWS, SHEET_COLUMNS = 40, 56
#: a finger this far behind the leather still presses against it
PRESS_DEPTH_M = 0.03
#: width of the slope of leather from a finger's crest down to the undisturbed sheet
TENT_M = 0.012


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass
class SceneState:
    """Everything that moves, at ``T`` times (camera frame, metres).

    Attributes:
        keypoints: ``(T, 2, 21, 3)`` joint centres, hands (left, right).
        hand_rotation: ``(T, 2, 3, 3)`` thesis frame from keypoints (0, 9, 12).
        palmar: ``(T, 2, 3)`` unit palmar normal of each hand (local z), for the markers.
        radial: ``(T, 2, 3)`` unit radial direction of each hand.
        elbow, shoulder: ``(T, 2, 3)`` arm joints.
        sheet: ``(T, R, C, 3)`` leather mid-surface on a coarse grid; None without leather.
        sheet_normal: ``(T, R, C, 3)`` unit normal towards the camera side (thumbs); None without leather.
        moving: ``(2,)`` bool, which hands perform the movement.
        palm_rotation: ``(T, 2, 3, 3)`` the hand's own frame, independent of the keypoints' thesis
            frame: columns x distal (wrist towards the middle MCP), y = z x x, z palmar.
        present: ``(2,)`` bool, hands in the scene (a one-hand recording leaves the other out;
            its arrays are NaN).
    """

    keypoints: np.ndarray
    hand_rotation: np.ndarray
    palmar: np.ndarray
    radial: np.ndarray
    elbow: np.ndarray
    shoulder: np.ndarray
    sheet: np.ndarray | None
    sheet_normal: np.ndarray | None
    moving: np.ndarray
    palm_rotation: np.ndarray | None = None
    present: np.ndarray = field(default_factory=lambda: np.ones(2, dtype=bool))


class Performance:
    """One person performing one movement; deterministic given the config and the generator."""

    def __init__(self, config: SimulationConfig, hand_model: HandConfig, rng: np.random.Generator):
        self.config = config
        self.bones = {h: person_bone_lengths(hand_model, config.hand, rng) for h in (LEFT, RIGHT)}
        # the same person: both hands share the bone deviations up to a small asymmetry
        self.bones[RIGHT] = self.bones[LEFT] * np.clip(1.0 + 0.01 * rng.standard_normal((5, 4)), 0.97, 1.03)
        self.wobble = {h: GripWobble.draw(rng) for h in (LEFT, RIGHT)}
        self.sway_frequency = rng.uniform(0.5, 1.5, size=(3, 3)) / config.scene.sway_period_s
        self.sway_phase = rng.uniform(0, 2 * np.pi, size=(3, 3))
        self.tremor_frequency = rng.uniform(0.8, 3.0, size=(2, 3, 3))
        self.tremor_phase = rng.uniform(0, 2 * np.pi, size=(2, 3, 3))
        self.moving = np.array([config.hands == 2, True])
        self.free = {h: FreeMotion.draw(config.motion, rng) for h in (LEFT, RIGHT)} if config.motion in FREE_MOTIONS else None
        if config.motion == "clap":  # both hands keep one beat
            self.free[LEFT] = self.free[RIGHT]

    # ------------------------------------------------------------------ pinch frames
    def _pinch_frames(self, times: np.ndarray, hand: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(T, 3)`` pinch point, finger direction and thumb-side normal of one hand."""
        cfg, scene, motion = self.config, self.config.scene, self.config.motions
        side = SIDE[hand]
        T = len(times)
        origin = np.tile([side * scene.hand_separation_m / 2 + scene.lateral_offset_m, scene.height_m, scene.distance_m], (T, 1))
        # fingers point inwards along the leather (slightly down), the thumb side faces the camera
        finger = np.tile(_unit(np.array([-side, 0.15, 0.1])), (T, 1))
        normal = np.tile(_unit(np.cross(np.cross(finger[0], [0.0, 0.0, -1.0]), finger[0])), (T, 1))
        rotvec = np.zeros((T, 3))
        if self.moving[hand]:
            if cfg.motion == "traction":
                phase = 0.5 - 0.5 * np.cos(2 * np.pi * times / motion.traction_period_s)
                origin[:, 0] += side * motion.traction_amplitude_m * phase
                rotvec[:, 2] = -side * np.radians(8.0) * phase  # wrists turn outwards while pulling
                rotvec[:, 0] = np.radians(5.0) * phase
            elif cfg.motion == "periodic":
                offset = np.pi if (hand == LEFT and cfg.hands == 2) else 0.0
                angle = 2 * np.pi * times / motion.periodic_period_s + offset
                origin[:, 1] += motion.periodic_amplitude_m * np.sin(angle)
                origin[:, 2] += motion.periodic_depth_amplitude_m * np.sin(angle + np.pi / 2)
                rotvec[:, 0] = np.radians(18.0) * np.sin(angle + np.pi / 3)  # the wave rolls the wrist
            else:  # torsion: opposite rotations about the axis between the hands
                angle = np.radians(motion.torsion_amplitude_deg) * np.sin(2 * np.pi * times / motion.torsion_period_s)
                rotvec[:, 0] = side * angle
                origin[:, 1] -= 0.02 * np.abs(np.sin(2 * np.pi * times / motion.torsion_period_s))
        # body sway (shared) and tremor (per hand), smooth sums of sinusoids
        sway = (np.sin(2 * np.pi * self.sway_frequency[None] * times[:, None, None] + self.sway_phase[None])).sum(1) / 3.0
        tremor = (np.sin(2 * np.pi * self.tremor_frequency[hand][None] * times[:, None, None] + self.tremor_phase[hand][None])).sum(1) / 3.0
        origin = origin + scene.sway_m * sway + 0.0015 * tremor
        rotvec = rotvec + np.radians(3.0) * tremor[:, ::-1]
        rotation = Rotation.from_rotvec(rotvec).as_matrix()
        finger = np.einsum("tij,tj->ti", rotation, finger)
        normal = np.einsum("tij,tj->ti", rotation, normal)
        return origin, finger, normal

    # ------------------------------------------------------------------ state
    def state(self, times: np.ndarray, drape_sheet: bool = True) -> SceneState:
        """The scene at ``times`` (``(T,)`` seconds from the start of the recording).

        ``drape_sheet=False`` skips laying the leather over the fingers (markers only need the
        sheet away from them; the renderer needs it).
        """
        times = np.asarray(times, dtype=np.float64)
        cfg = self.config
        if self.free is not None:
            return self._free_state(times)
        T = len(times)
        keypoints = np.zeros((T, 2, 21, 3))
        palmar = np.zeros((T, 2, 3))
        radial = np.zeros((T, 2, 3))
        palm_rotation = np.zeros((T, 2, 3, 3))
        pinch = {}
        for hand in (LEFT, RIGHT):
            angles = grasp_angles(cfg.hand, times, self.wobble[hand])
            local = local_hand(self.bones[hand], angles, cfg.hand, hand, cfg.leather.thickness_m)
            origin, finger, normal = self._pinch_frames(times, hand)
            keypoints[:, hand], rotation, _ = place_hand(local, hand, finger, normal, origin)
            palmar[:, hand] = rotation[:, :, 2]
            radial[:, hand] = rotation[:, :, 1] * (1.0 if hand == LEFT else -1.0)
            palm_rotation[:, hand] = rotation  # the local frame is the palm frame (kinematics module)
            pinch[hand] = (origin, finger, normal, rotation)
        elbow, shoulder = self._arms(keypoints)
        sheet, sheet_normal = self._sheet(pinch)
        if drape_sheet:
            sheet = drape(sheet, sheet_normal, keypoints, bone_radii(cfg.hand), cfg.leather.thickness_m)
            sheet_normal = self._grid_normals(sheet, sheet_normal[:, SHEET_ROWS // 2, SHEET_COLUMNS // 2])
        return SceneState(
            keypoints=keypoints, hand_rotation=thesis_frame(keypoints), palmar=palmar, radial=radial,
            elbow=elbow, shoulder=shoulder, sheet=sheet, sheet_normal=sheet_normal, moving=self.moving.copy(),
            palm_rotation=palm_rotation,
        )

    # ------------------------------------------------------------------ free hands
    def _slow(self, times: np.ndarray, hand: int) -> tuple[np.ndarray, np.ndarray]:
        """Body sway (shared) and tremor (per hand): ``(T, 3)`` each, smooth sums of sinusoids."""
        sway = (np.sin(2 * np.pi * self.sway_frequency[None] * times[:, None, None] + self.sway_phase[None])).sum(1) / 3.0
        tremor = (np.sin(2 * np.pi * self.tremor_frequency[hand][None] * times[:, None, None]
                         + self.tremor_phase[hand][None])).sum(1) / 3.0
        return sway, tremor

    def _free_state(self, times: np.ndarray) -> SceneState:
        """Flaps, grabs, claps and shakes: hands in free space in front of the body, no leather."""
        cfg, scene, sim = self.config, self.config.scene, self.config.hand
        T = len(times)
        keypoints = np.zeros((T, 2, 21, 3))
        palm_rotation = np.zeros((T, 2, 3, 3))
        elbow = np.zeros((T, 2, 3))
        shoulder = np.zeros((T, 2, 3))
        for hand in (LEFT, RIGHT):
            side = SIDE[hand]
            medial = -side
            motion = self.free[hand]
            moving = bool(self.moving[hand])
            phase, envelope = motion.phase(times) if moving else (np.zeros(T), np.zeros(T))
            angles = motion.angles(phase, envelope, T, cfg.motion if moving else "rest")
            local = free_hand(self.bones[hand], angles, sim, hand)
            # forearm frame in the camera: fingers up and towards the camera, palm towards the
            # camera and inwards (clap: palms facing each other across the midline)
            if cfg.motion == "clap":
                distal, palmar = np.array([0.0, -0.78, -0.55]), np.array([medial, 0.0, 0.0])
            else:
                distal, palmar = np.array([medial * 0.25, -0.8, -0.45]), np.array([medial * 0.45, 0.15, -0.9])
            distal = _unit(distal)
            palmar = _unit(palmar - (palmar @ distal) * distal)
            base = np.stack((distal, np.cross(palmar, distal), palmar), axis=-1)  # columns x, y, z
            sway, tremor = self._slow(times, hand)
            twist = np.radians(3.0) * tremor[:, ::-1]
            offset = np.zeros((T, 3))
            separation = np.full(T, scene.hand_separation_m)
            if moving and cfg.motion == "shake":
                offset[:, 0] = motion.amplitude_m * envelope * np.sin(phase)
                twist = twist + np.outer(motion.amplitude_rad * envelope * np.sin(phase + 0.4), distal)
            elif moving and cfg.motion == "clap":
                # the hands meet at the midline once per cycle: |sin| gives the sharp contact
                separation = CLAP_CONTACT_M + (scene.hand_separation_m - CLAP_CONTACT_M) * np.abs(np.sin(0.5 * phase)) ** 0.8
            rotation = Rotation.from_rotvec(twist).as_matrix() @ base
            across = side * separation / 2
            if cfg.motion == "clap" and moving and not self.moving[1 - hand]:  # one hand claps onto the still one
                across = -side * (scene.hand_separation_m / 2 - separation)
            wrist = np.stack((across + scene.lateral_offset_m, np.full(T, scene.height_m + 0.08),
                              np.full(T, scene.distance_m + 0.05)), -1)
            wrist = wrist + offset + scene.sway_m * sway + 0.0015 * tremor
            keypoints[:, hand] = np.einsum("tij,tkj->tki", rotation, local) + wrist[:, None]
            flex_axis = _unit(np.cross([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]))
            local_frame = _rotate(np.broadcast_to(np.eye(3).T, (T, 3, 3)).copy(), flex_axis, angles.wrist_flexion)
            palm_rotation[:, hand] = rotation @ np.swapaxes(local_frame, -1, -2)
            elbow[:, hand] = wrist - sim.forearm_length_m * rotation[:, :, 0]
            shoulder[:, hand] = [side * 0.19 + scene.lateral_offset_m, scene.height_m - 0.30,
                                 scene.distance_m + scene.body_behind_grasp_m + 0.08]
        palmar_dir = palm_rotation[..., 2]
        radial = palm_rotation[..., 1] * np.array([1.0, -1.0])[None, :, None]
        return SceneState(
            keypoints=keypoints, hand_rotation=thesis_frame(keypoints), palmar=palmar_dir, radial=radial,
            elbow=elbow, shoulder=shoulder, sheet=None, sheet_normal=None, moving=self.moving.copy(),
            palm_rotation=palm_rotation,
        )

    def _arms(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        scene, sim = self.config.scene, self.config.hand
        shoulder = np.zeros(keypoints.shape[:2] + (3,))
        elbow = np.zeros_like(shoulder)
        for hand in (LEFT, RIGHT):
            side = SIDE[hand]
            wrist = keypoints[:, hand, 0]
            hand_axis = _unit(keypoints[:, hand, 9] - wrist)
            shoulder[:, hand] = [side * 0.19 + scene.lateral_offset_m, scene.height_m - 0.30,
                                 scene.distance_m + scene.body_behind_grasp_m + 0.08]
            # the forearm leaves the wrist backwards (towards the body), down and a little outwards
            direction = _unit(-0.35 * hand_axis + np.array([side * 0.2, 0.45, 0.8]))
            elbow[:, hand] = wrist + sim.forearm_length_m * direction
        return elbow, shoulder

    def _sheet(self, pinch: dict) -> tuple[np.ndarray, np.ndarray]:
        """Leather mid-surface: spans the two grasped side edges, bows with slack, twists with the wrists."""
        leather = self.config.leather
        s = np.linspace(0.0, 1.0, SHEET_COLUMNS)
        t = np.linspace(0.0, 1.0, SHEET_ROWS)
        corners, downs, inwards, normals = {}, {}, {}, {}
        for hand, (origin, finger, normal, _) in pinch.items():
            # the third pinch axis (index -> little finger) points up in the rest pose
            ulnar = np.cross(finger, normal) if hand == LEFT else np.cross(normal, finger)
            down = -ulnar
            corners[hand] = origin - finger * leather.side_margin_m - down * leather.top_margin_m
            downs[hand], inwards[hand], normals[hand] = down, finger, normal
        # side edges (T, R, 3) hanging along each hand's finger direction
        edge_r = corners[RIGHT][:, None] + t[None, :, None] * leather.height_m * downs[RIGHT][:, None]
        edge_l = corners[LEFT][:, None] + t[None, :, None] * leather.height_m * downs[LEFT][:, None]
        span = np.linalg.norm(edge_l - edge_r, axis=-1, keepdims=True)  # (T, R, 1)
        # cubic Hermite across: leaves each hand along its own inward direction
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        tangent_r = inwards[RIGHT][:, None] * span
        tangent_l = -inwards[LEFT][:, None] * span
        sheet = (h00[None, None, :, None] * edge_r[:, :, None] + h10[None, None, :, None] * tangent_r[:, :, None]
                 + h01[None, None, :, None] * edge_l[:, :, None] + h11[None, None, :, None] * tangent_l[:, :, None])
        # slack bows the leather towards the camera (parabola of the same arc length)
        width = leather.width_m
        slack = np.sqrt(np.clip(3.0 * span * (width - span) / 8.0, 0.0, None))  # (T, R, 1)
        bow_dir = _unit(normals[RIGHT] + normals[LEFT])  # (T, 3)
        sheet = sheet + (4 * s * (1 - s))[None, None, :, None] * slack[:, :, None] * bow_dir[:, None, None]
        sheet_normal = self._grid_normals(sheet, bow_dir)
        return sheet, sheet_normal

    @staticmethod
    def _grid_normals(sheet: np.ndarray, towards: np.ndarray) -> np.ndarray:
        d_col = np.gradient(sheet, axis=2)
        d_row = np.gradient(sheet, axis=1)
        normal = _unit(np.cross(d_col, d_row))
        flip = (normal * towards[:, None, None]).sum(-1, keepdims=True) < 0
        return np.where(flip, -normal, normal)


#: palm-to-palm distance of the joint planes when the hands meet in a clap (two palm half-thicknesses)
CLAP_CONTACT_M = 0.03


@dataclass(frozen=True)
class FreeMotion:
    """Random parameters of one hand's fast movement (drawn once, evaluated at any times).

    Real fast hand motion is not a pure tone: the rate drifts and the amplitude breathes, so the
    phase carries a slow frequency modulation and an envelope scales the amplitude.
    """

    frequency_hz: float
    amplitude_rad: float
    amplitude_m: float
    modulation: tuple[float, float, float]  #: (depth rad, rate Hz, phase rad) of the frequency drift
    envelope: tuple[float, float, float]  #: (depth, rate Hz, phase rad) of the amplitude
    start_phase: float
    finger_lag: np.ndarray  #: (4,) rad, the little finger leads a grab
    rest_flexion_deg: np.ndarray  #: (3, 4) MCP, PIP, DIP at rest

    @classmethod
    def draw(cls, motion: str, rng: np.random.Generator) -> "FreeMotion":
        """Rates and sizes by movement, from what people do (flaps and shakes 2.5-5 Hz, grabs and claps 1.5-3 Hz)."""
        low, high = FREE_RATES_HZ[motion]
        amplitude_deg = {"flap": (25.0, 40.0), "shake": (10.0, 20.0)}.get(motion, (0.0, 0.0))
        return cls(
            frequency_hz=float(rng.uniform(low, high)), amplitude_rad=float(np.radians(rng.uniform(*amplitude_deg))),
            amplitude_m=float(rng.uniform(0.02, 0.04)),
            modulation=(float(rng.uniform(0.3, 0.8)), float(rng.uniform(0.08, 0.2)), float(rng.uniform(0, 2 * np.pi))),
            envelope=(float(rng.uniform(0.1, 0.25)), float(rng.uniform(0.1, 0.3)), float(rng.uniform(0, 2 * np.pi))),
            start_phase=float(rng.uniform(0, 2 * np.pi)), finger_lag=np.sort(rng.uniform(0.0, 0.5, 4)),
            rest_flexion_deg=rng.uniform([[10.0], [8.0], [4.0]], [[25.0], [20.0], [12.0]], (3, 4)),
        )

    def phase(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T,)`` phase (rad) and amplitude envelope (about 1)."""
        depth, rate, offset = self.modulation
        phase = 2 * np.pi * self.frequency_hz * times + depth * np.sin(2 * np.pi * rate * times + offset) + self.start_phase
        e_depth, e_rate, e_offset = self.envelope
        return phase, 1.0 + e_depth * np.sin(2 * np.pi * e_rate * times + e_offset)

    def angles(self, phase: np.ndarray, envelope: np.ndarray, T: int, motion: str) -> FreeAngles:
        """Joint angles of the movement (``rest`` = a relaxed, slightly flexed hand)."""
        rest = np.radians(self.rest_flexion_deg)
        flex = np.broadcast_to(rest[:, None, :], (3, T, 4)).copy()
        thumb = np.tile(np.radians([10.0, 10.0, 8.0]), (T, 1))
        wrist = np.zeros(T)
        if motion == "flap":
            wrist = self.amplitude_rad * envelope * np.sin(phase)
        elif motion == "grab":
            # closing fraction 0 (open) .. 1 (fist), the little finger slightly ahead
            close = np.clip(0.5 - 0.5 * envelope[:, None] * np.cos(phase[:, None] + self.finger_lag[::-1][None]), 0, 1)
            flex = rest[:, None, :] * (1 - close)[None] + np.radians([75.0, 95.0, 60.0])[:, None, None] * close[None]
            c = close.mean(-1, keepdims=True)
            thumb = np.radians([10.0, 10.0, 8.0]) * (1 - c) + np.radians([40.0, 45.0, 55.0]) * c
        elif motion == "clap":
            wrist = np.radians(10.0) * np.sin(phase)  # the hands swing in from the wrists too
        return FreeAngles(fingers=GraspAngles(*flex), thumb=thumb, wrist_flexion=wrist)


#: cycles per second of the fast movements (low, high)
FREE_RATES_HZ = {"flap": (2.5, 4.0), "grab": (1.5, 3.0), "clap": (1.5, 2.5), "shake": (3.5, 5.0)}


def sample_grid(grid: np.ndarray, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """Bilinear samples of a ``(T, R, C, 3)`` grid at fractional ``rows``/``columns`` in [0, 1].

    Returns:
        ``(T, K, 3)`` for ``K`` sample points.
    """
    R, C = grid.shape[1:3]
    r = np.clip(rows * (R - 1), 0, R - 1 - 1e-9)
    c = np.clip(columns * (C - 1), 0, C - 1 - 1e-9)
    r0, c0 = np.floor(r).astype(int), np.floor(c).astype(int)
    fr, fc = (r - r0)[None, :, None], (c - c0)[None, :, None]
    return ((1 - fr) * (1 - fc) * grid[:, r0, c0] + (1 - fr) * fc * grid[:, r0, c0 + 1]
            + fr * (1 - fc) * grid[:, r0 + 1, c0] + fr * fc * grid[:, r0 + 1, c0 + 1])


def drape(sheet: np.ndarray, normal: np.ndarray, keypoints: np.ndarray, radii: np.ndarray, thickness_m: float) -> np.ndarray:
    """Leather lies over the fingers instead of cutting through them.

    The fingers hold the leather from behind and the thumb from the front (thesis Figures 37,
    39): wherever a finger segment lies on the camera side of the sheet, or within a few
    centimetres behind it, the sheet moves along its normal to just in front of the segment (the
    finger presses a bump into the leather and stays covered); thumb segments push it backwards.

    Args:
        sheet, normal: ``(T, R, C, 3)`` grid points and unit normals (camera side), metres.
        keypoints: ``(T, 2, 21, 3)`` joint centres.
        radii: ``(21,)`` bone radii.

    Returns:
        ``(T, R, C, 3)`` draped grid.
    """
    T, Rr, Cc, _ = sheet.shape
    bones = [j for j in range(1, 21) if PARENT[j] != 0]  # finger and thumb segments
    radius = torch.tensor([radii[j] for j in bones], dtype=torch.float32) + 0.5 * thickness_m
    front = torch.tensor([j > 4 for j in bones])  # fingers press the sheet forwards, the thumb backwards
    out = sheet.copy()
    reach = max(1, int(np.ceil(0.4 * Cc)))  # fingers reach well under 40 % of the width inwards
    for hand, columns in ((1, slice(0, reach)), (0, slice(Cc - reach, Cc))):  # right hand at column 0
        kp = torch.from_numpy(keypoints[:, hand]).float()
        for start in range(0, T, 64):
            stop = min(T, start + 64)
            points = torch.from_numpy(sheet[start:stop, :, columns]).float().reshape(stop - start, -1, 3)
            n = torch.from_numpy(normal[start:stop, :, columns]).float().reshape(stop - start, -1, 3)
            a = kp[start:stop, [PARENT[j] for j in bones]]  # (t, K, 3)
            b = kp[start:stop, bones]
            ba = b - a
            along = torch.einsum("tpkd,tkd->tpk", points[:, :, None] - a[:, None], ba) / (ba * ba).sum(-1)[:, None]
            closest = a[:, None] + along.clamp(0, 1)[..., None] * ba[:, None]  # (t, P, K, 3)
            w = points[:, :, None] - closest
            w_n = (w * n[:, :, None]).sum(-1)  # > 0: the sheet point is in front of the segment
            w_t2 = (w * w).sum(-1) - w_n**2
            # leather is stiff: over the segment it lies on the skin, beside it it tents down
            # linearly over TENT_M, so it also covers the finger's sides and tip
            lateral = torch.sqrt(w_t2.clamp_min(0))
            target = torch.where(lateral < radius, torch.sqrt((radius**2 - w_t2).clamp_min(0)),
                                 radius * (1 - (lateral - radius) / TENT_M).clamp_min(0))
            across = lateral < radius + TENT_M
            push = torch.where(front, target - w_n, -target - w_n)
            reach_behind = PRESS_DEPTH_M + radius
            applies = across & torch.where(front, (w_n < target) & (w_n > -reach_behind), (w_n > -target) & (w_n < reach_behind))
            push = torch.where(applies, push, torch.zeros_like(push))
            index = push.abs().argmax(-1, keepdim=True)  # the deepest finger wins
            shift = push.gather(-1, index).squeeze(-1)
            moved = (points + shift[..., None] * n).double().numpy()
            out[start:stop, :, columns] = moved.reshape(stop - start, Rr, -1, 3)
    return out
