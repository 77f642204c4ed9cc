"""An exact synthetic scene for the processing tests: two articulated hands rendered into depth.

Each hand is a chain of capsules (finger radius 9 mm, a 20 mm sphere at the wrist) built from the
configured bone lengths with fixed flexion angles, moved and turned over time. Depth is rendered
by ray-sphere intersection (a union of spheres along every bone) over a background plane, with an
optional occluding plate in front of the finger tips (the leather of thesis Figure 39). The 2D
keypoints are the exact projections of the joint centres (optional pixel noise). Ground truth: the
joint centres, so the skin-to-centre offsets of ``configs/default.yaml`` are exact here.

This is a test fixture, not the simulator (``tensorpipe/simulate``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from handtraj.kernels.camera import PinholeCamera, project
from handtraj.kernels.hand_model import FINGER_CHAINS, FINGER_NAMES, NUM_KEYPOINTS, PARENT
from handtraj.tensorpipe.config import load_processing_config

FINGER_RADIUS_M = 0.009
WRIST_RADIUS_M = 0.02
BACKGROUND_M = 1.6
#: flexion at the MCP, PIP, DIP of each finger (radians): bent, inside the default ranges
FLEXION = (math.radians(25), math.radians(30), math.radians(15))


@dataclass
class Scene:
    """Ground truth of a synthetic session.

    Attributes:
        t: ``(F,)`` s; points: ``(F, 2, 21, 3)`` joint centres, metres, camera frame;
        uv: ``(F, 2, 21, 2)`` their exact pixels; bone_lengths: ``(21,)`` metres.
    """

    t: np.ndarray
    points: np.ndarray
    uv: np.ndarray
    bone_lengths: np.ndarray


def random_lifting_inputs(frames: int, dtype: torch.dtype, seed: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """Random detections and depths for comparing two forms of the lifting (not a hand):
    ``(F, 2, 21, 3)`` float32 pixels + confidence and ``(F, 2, 21)`` joint depths in ``dtype``,
    metres, a fifth of them missing (NaN); CPU."""
    g = torch.Generator().manual_seed(seed)
    keypoints = torch.empty(frames, 2, 21, 3)
    keypoints[..., 0] = 200 + 60 * torch.rand(frames, 2, 21, generator=g)
    keypoints[..., 1] = 150 + 60 * torch.rand(frames, 2, 21, generator=g)
    keypoints[..., 2] = torch.rand(frames, 2, 21, generator=g)
    measured = (0.9 + 0.2 * torch.rand(frames, 2, 21, generator=g)).to(dtype)
    measured[torch.rand(frames, 2, 21, generator=g) < 0.2] = float("nan")
    return keypoints, measured


def local_hand(bone_lengths: np.ndarray, mirror: bool) -> np.ndarray:
    """``(21, 3)`` keypoints in the hand's frame: fingers along +z, spread in y, flexing towards -x."""
    spread = np.radians([40.0, 12.0, 0.0, -10.0, -20.0])  # thumb out to the side
    points = np.zeros((NUM_KEYPOINTS, 3))
    for finger, chain in enumerate(FINGER_CHAINS):
        direction = np.array([0.0, math.sin(spread[finger]), math.cos(spread[finger])])
        base = direction * bone_lengths[chain[0]]
        points[chain[0]] = base
        heading = direction.copy()
        position = base
        for step, joint in enumerate(chain[1:]):
            # flex about the axis perpendicular to the finger in the palm plane
            axis = np.cross(heading, np.array([1.0, 0.0, 0.0]))
            axis /= np.linalg.norm(axis)
            heading = Rotation.from_rotvec(-FLEXION[step] * axis).apply(heading)
            position = position + heading * bone_lengths[joint]
            points[joint] = position
    if mirror:
        points[:, 1] *= -1
    return points


def make_scene(frames: int = 60, rate_hz: float = 15.0, seed: int = 0, jitter: float = 0.2) -> Scene:
    """Both hands moving for ``frames`` frames at about ``rate_hz`` (timestamps jittered)."""
    rng = np.random.default_rng(seed)
    config = load_processing_config()
    lengths = np.full(NUM_KEYPOINTS, np.nan)
    for finger, chain in zip(FINGER_NAMES, FINGER_CHAINS):
        lengths[list(chain)] = config.hand.bone_lengths_m[finger]
    period = 1.0 / rate_hz
    t = 2.0 + np.cumsum(period * (1 + jitter * rng.uniform(-1, 1, size=frames)))
    points = np.zeros((frames, 2, NUM_KEYPOINTS, 3))
    # the hand frame in the camera: fingers (local z) up (camera -y), flexion side (local x) away
    # from the camera (camera +z): the palm faces the camera
    base = Rotation.from_matrix(np.stack([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], axis=1))
    phase = 2 * np.pi * 0.25 * (t - t[0])
    for hand, side in enumerate((-1.0, 1.0)):
        local = local_hand(lengths, mirror=hand == 0)
        wobble = Rotation.from_rotvec(
            np.stack([0.25 * np.sin(phase), 0.3 * np.sin(0.7 * phase + hand), 0.2 * np.cos(phase)], axis=1)
        )
        rotation = (wobble * base).as_matrix()  # (F, 3, 3)
        centre = np.stack(
            [side * 0.15 + 0.05 * np.sin(phase), 0.05 + 0.04 * np.cos(phase), 1.0 + 0.08 * np.sin(0.5 * phase)], axis=1
        )
        points[:, hand] = np.einsum("fij,kj->fki", rotation, local) + centre[:, None]
    camera = PinholeCamera.thesis_kinect_v2()
    uv = project(torch.from_numpy(points), camera).numpy()
    return Scene(t=t, points=points, uv=uv, bone_lengths=lengths)


def sphere_chain(points: np.ndarray, samples_per_bone: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Sphere centres ``(S, 3)`` and radii ``(S,)`` covering one hand's capsules and wrist."""
    centres, radii = [points[0][None]], [np.array([WRIST_RADIUS_M])]
    steps = np.linspace(0.0, 1.0, samples_per_bone)[:, None]
    for joint in range(1, NUM_KEYPOINTS):
        parent = points[PARENT[joint]]
        along = parent + steps * (points[joint] - parent)
        centres.append(along)
        radii.append(np.full(samples_per_bone, FINGER_RADIUS_M))
    return np.concatenate(centres), np.concatenate(radii)


def render_depth(points: np.ndarray, camera: PinholeCamera, occluder_row: int | None = None,
                 occluder_m: float = 0.85) -> np.ndarray:
    """``(H, W)`` float32 metres of both hands ``(2, 21, 3)`` over the background; 0 = no return.

    ``occluder_row``: a plate at ``occluder_m`` covering every row above it (the finger tips point up).
    """
    H, W = camera.height, camera.width
    depth = np.full((H, W), BACKGROUND_M, dtype=np.float64)
    if occluder_row is not None:
        depth[:occluder_row] = occluder_m
    centres, radii = zip(*(sphere_chain(points[h]) for h in range(points.shape[0])))
    centres, radii = np.concatenate(centres), np.concatenate(radii)
    half = int(math.ceil(camera.fx * WRIST_RADIUS_M / centres[:, 2].min())) + 1
    u = camera.fx * centres[:, 0] / centres[:, 2] + camera.cx
    v = camera.fy * centres[:, 1] / centres[:, 2] + camera.cy
    offsets = np.arange(-half, half + 1)
    cols = np.rint(u)[:, None, None].astype(int) + offsets[None, None, :]
    rows = np.rint(v)[:, None, None].astype(int) + offsets[None, :, None]
    cols, rows = np.broadcast_arrays(cols, rows)
    ray = np.stack([(cols - camera.cx) / camera.fx, (rows - camera.cy) / camera.fy, np.ones(cols.shape)], -1)
    c = centres[:, None, None, :]
    a = (ray * ray).sum(-1)
    b = (ray * c).sum(-1)
    disc = b * b - a * ((c * c).sum(-1) - radii[:, None, None] ** 2)
    hit = (disc >= 0) & (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
    z = np.where(hit, (b - np.sqrt(np.where(hit, disc, 0))) / a, np.inf)
    flat = depth.reshape(-1)
    np.minimum.at(flat, (rows[hit] * W + cols[hit]), z[hit])
    return flat.reshape(H, W).astype(np.float32)


def write_scene_session(path: Path, scene: Scene, occluder_row: int | None = None, pixel_noise: float = 0.0,
                        seed: int = 0, rgb: bool = True) -> Path:
    """Write ``scene`` as a session (float32 metres depth) with an exact keypoint store ("synthetic")."""
    from handtraj.tensorpipe.keypoints.store import write_keypoints
    from handtraj.tensorpipe.session import SessionWriter

    camera = PinholeCamera.thesis_kinect_v2()
    image = np.full((camera.height, camera.width, 3), 90, dtype=np.uint8)
    with SessionWriter(path, camera, nominal_rate_hz=15.0, depth_unit="float32_m",
                       device={"model": "synthetic", "serial": None}) as writer:
        for frame in range(len(scene.t)):
            writer.write_frame(image, render_depth(scene.points[frame], camera, occluder_row), float(scene.t[frame]))
    rng = np.random.default_rng(seed)
    keypoints = np.concatenate([scene.uv + pixel_noise * rng.standard_normal(scene.uv.shape),
                                np.full(scene.uv.shape[:-1] + (1,), 0.9)], axis=-1)
    write_keypoints(path, keypoints.astype(np.float32), np.arange(len(scene.t)), "synthetic", {"pixel_noise": pixel_noise})
    return path
