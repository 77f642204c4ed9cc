"""Synthetic ground truth with a known clock offset, rotation, translation and scale.

The hand moves along smooth, non-periodic curves (sums of sines with incommensurate periods)
so the speed profile has a single best lag.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from handtraj.kernels.orientation import rotation_to_quaternion, rotation_to_rpy
from handtraj.tensorpipe.evaluate.vicon import write_nexus_csv

HAND_BASE_M = {"left": np.array([-0.2, 1.0, 1.1]), "right": np.array([0.2, 1.0, 1.1])}


@dataclass
class Truth:
    offset_s: float  # t_vicon = t_ours + offset
    rotation: np.ndarray  # camera -> vicon
    translation: np.ndarray  # metres
    scale: float  # p_vicon = scale * R p_cam + t


def hand_position(t: np.ndarray, hand: str) -> np.ndarray:
    """``(N, 3)`` metres in the Vicon frame."""
    phase = 0.0 if hand == "right" else 1.3
    x = 0.08 * np.sin(2 * np.pi * t / 3.1 + phase) + 0.03 * np.sin(2 * np.pi * t / 1.37)
    y = 0.05 * np.sin(2 * np.pi * t / 4.3 + 0.5 * phase) + 0.02 * np.cos(2 * np.pi * t / 0.91)
    z = 0.06 * np.cos(2 * np.pi * t / 2.3 + phase) + 0.01 * t
    return HAND_BASE_M[hand] + np.stack([x, y, z], axis=1)


def hand_rotation(t: np.ndarray, hand: str) -> np.ndarray:
    """``(N, 3, 3)`` hand-to-Vicon rotations."""
    angles = np.stack([0.4 * np.sin(2 * np.pi * t / 3.7), 0.3 * np.cos(2 * np.pi * t / 2.9), 0.5 + 0.2 * t / 10], axis=1)
    return Rotation.from_rotvec(angles).as_matrix()


def write_our_trajectory(path: Path, t: np.ndarray, p_cam: np.ndarray, R_cam: np.ndarray, valid: np.ndarray) -> None:
    q = rotation_to_quaternion(torch.from_numpy(R_cam)).numpy()
    rpy = rotation_to_rpy(torch.from_numpy(R_cam)).numpy()
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["t", "x", "y", "z", "qw", "qx", "qy", "qz", "roll", "pitch", "yaw", "valid"])
        for i in range(len(t)):
            if valid[i]:
                writer.writerow([f"{t[i]:.6f}", *(f"{v:.9f}" for v in p_cam[i]), *(f"{v:.9f}" for v in q[i]),
                                 *(f"{v:.9f}" for v in rpy[i]), 1])
            else:
                writer.writerow([f"{t[i]:.6f}"] + [""] * 10 + [0])


def make_case(folder: Path, truth: Truth, hands=("left", "right"), our_rate_hz=15.0, duration_s=14.0,
              vicon_rate_hz=60.0, lead_after_s=1.5, noise_m=0.0, gap_rows=(), invalid_rows=(), segments=True,
              hand_markers=False, leather=None, seed=0, marker_lever_m=None) -> tuple[Path, Path]:
    """Write ``folder/out`` (our trajectories, camera frame) and ``folder/vicon.csv``.

    Our clock runs from 0 to ``duration_s``; Vicon time (from its first exported frame) is
    ``t_vicon = t_ours + truth.offset_s``; the motion at our time ``t`` is ``hand_position(t)``.
    ``leather(motion_times) -> {marker: (N, 3) mm}`` adds surface markers. ``marker_lever_m``:
    the position markers (RFIN/LFIN) sit this far from the tracked point, ``(3,)`` in the hand
    frame (a marker on the back of the hand); None: on the point itself.

    Returns ``(out_dir, vicon_path)``.
    """
    rng = np.random.default_rng(seed)
    out = folder / "out"
    out.mkdir(parents=True)
    t_ours = np.arange(0.0, duration_s, 1.0 / our_rate_hz)
    n_vicon = int((duration_s + truth.offset_s + lead_after_s) * vicon_rate_hz)
    motion_t = np.arange(n_vicon) / vicon_rate_hz - truth.offset_s  # motion time of each Vicon frame
    markers, segs = {}, {}
    for hand in hands:
        p_vicon = hand_position(motion_t, hand)
        R_vicon = hand_rotation(motion_t, hand)
        side = "R" if hand == "right" else "L"
        marker = p_vicon if marker_lever_m is None else p_vicon + R_vicon @ np.asarray(marker_lever_m, float)
        xyz = marker * 1000.0
        xyz[list(gap_rows)] = np.nan
        markers[f"{side}FIN"] = xyz
        if hand_markers:  # back-of-hand markers whose frame (origin WRB, z to FIN, plane WRA) is R_vicon
            markers[f"{side}WRB"] = (p_vicon - 0.08 * R_vicon[:, :, 2]) * 1000.0
            markers[f"{side}WRA"] = (p_vicon - 0.08 * R_vicon[:, :, 2] + 0.05 * R_vicon[:, :, 1]) * 1000.0
        segs[f"{side}Hand"] = (np.degrees(Rotation.from_matrix(R_vicon).as_rotvec()), xyz.copy())
        p_world = hand_position(t_ours, hand) + noise_m * rng.standard_normal((len(t_ours), 3))
        p_cam = ((p_world - truth.translation) @ truth.rotation) / truth.scale
        R_cam = truth.rotation.T @ hand_rotation(t_ours, hand)
        valid = np.ones(len(t_ours), bool)
        valid[list(invalid_rows)] = False
        write_our_trajectory(out / f"trajectory_{hand}.csv", t_ours, p_cam, R_cam, valid)
    if leather is not None:
        markers.update(leather(motion_t))
    vicon = folder / "vicon.csv"
    write_nexus_csv(vicon, vicon_rate_hz, markers, subject="Volunteer", segments=segs if segments else None)
    return out, vicon
