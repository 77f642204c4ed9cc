"""``tensorpipe simulate``: a whole inspection session with ground truth, in the recording format.

Writes ``SESSION/`` exactly as ``record`` does (manifest, frames.csv, JPG + depth ``.npy``), plus
``SESSION/openpose_json/`` (simulated detections as OpenPose ``--write_json`` files) and
``SESSION/ground_truth/`` (``vicon.csv``: a Nexus export at 60 Hz in another world frame and on
another clock; ``truth.npz``: exact camera-frame truth at the camera's frame times).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from handtraj.kernels.camera import PinholeCamera, project
from handtraj.kernels.hand_model import LEFT, NUM_KEYPOINTS, RIGHT
from handtraj.tensorpipe.config import HandConfig, load_processing_config, to_mapping
from handtraj.tensorpipe.evaluate.vicon import write_nexus_csv
from handtraj.tensorpipe.keypoints.openpose_json import write_openpose_json
from handtraj.tensorpipe.session import SessionWriter

from . import depth_render as R
from .config import SimulationConfig
from .detector import detect
from .motions import Performance, SceneState, sample_grid
from .depth_render import SceneRenderer, sensor_depth
from .rgb import Painter
from .timing import frame_timing
from .kinematics import bone_radii, incident_bones
from .leap import LeapPerformance, load_leap

log = logging.getLogger(__name__)

OPENPOSE_FOLDER = "openpose_json"
TRUTH_FOLDER = "ground_truth"
VICON_SUBJECT = "Volunteer"
#: noisy frames of the static scene drawn from for the far background
BACKGROUND_FRAMES = 8
#: own skin farther than the joint's radius plus this in front of its centre is a covering bone
OWN_SURFACE_MARGIN_M = 0.008


@dataclass
class SimulationResult:
    """Where everything went and what happened."""

    session: Path
    frames: int
    offered: int
    openpose_dir: Path
    vicon_csv: Path
    truth: Path
    seconds: float
    occluded_fraction: float


def world_from_camera(position, look_at) -> np.ndarray:
    """``(4, 4)`` Vicon world (Z up) <- camera (OpenCV) for a camera at ``position`` looking at ``look_at``."""
    position, look_at = np.asarray(position, float), np.asarray(look_at, float)
    z = look_at - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("the camera looks straight up or down; the Vicon transform is undefined")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, :3] = np.stack((x, y, z), axis=1)
    out[:3, 3] = position
    return out


def _seeds(seed: int) -> dict[str, np.random.Generator]:
    names = ("performance", "timing", "detector", "vicon", "rgb", "depth")
    children = np.random.SeedSequence(seed).spawn(len(names))
    return {name: np.random.default_rng(child) for name, child in zip(names, children)}


def joint_truth(state: SceneState, camera: PinholeCamera) -> np.ndarray:
    """``(T, 2, 21, 2)`` exact projections of the joint centres."""
    return project(torch.from_numpy(state.keypoints), camera).numpy()


def own_radii(sim) -> np.ndarray:
    """``(21,)`` the radius of each joint's own skin: its thickest incident capsule (forearm at the wrist)."""
    bones = bone_radii(sim)
    out = np.array([max(bones[j] for j in incident_bones(joint)) for joint in range(NUM_KEYPOINTS)])
    out[0] = max(sim.radius_forearm_m, sim.radius_carpal_m)
    return out


def joint_visibility(uv: np.ndarray, label: torch.Tensor, depth: torch.Tensor,
                     centres: np.ndarray | None = None, radii: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the camera sees at each joint's pixel.

    Args:
        uv: ``(T, 2, 21, 2)`` true projections.
        label, depth: ``(T, H, W)`` noise-free render.
        centres, radii: ``(T, 2, 21, 3)`` joint centres and ``(21,)`` :func:`own_radii`; with them,
            own skin more than radius + ``OWN_SURFACE_MARGIN_M`` in front of the centre counts as
            covered by the hand itself (kind 1).

    Returns:
        occluder kind ``(T, 2, 21)`` int8 (0 = the joint's own skin, see ``render.occluder_kind``),
        the rendered depth there ``(T, 2, 21)`` metres (0 = nothing / outside), and the label.
    """
    T, H, W = label.shape
    pixel = np.rint(np.nan_to_num(uv, nan=-1e6)).astype(np.int64)  # an absent hand (NaN) lies outside
    inside = (pixel[..., 0] >= 0) & (pixel[..., 0] < W) & (pixel[..., 1] >= 0) & (pixel[..., 1] < H)
    u = np.clip(pixel[..., 0], 0, W - 1)
    v = np.clip(pixel[..., 1], 0, H - 1)
    frames = np.arange(T)[:, None, None]
    seen = label[torch.from_numpy(np.broadcast_to(frames, u.shape).copy()), torch.from_numpy(v), torch.from_numpy(u)].long()
    seen = torch.where(torch.from_numpy(inside), seen, torch.zeros_like(seen))
    surface = depth[torch.from_numpy(np.broadcast_to(frames, u.shape).copy()), torch.from_numpy(v), torch.from_numpy(u)].numpy()
    surface = np.where(inside, surface, 0.0)
    kind = np.zeros(u.shape, dtype=np.int8)
    for hand in (LEFT, RIGHT):
        for joint in range(NUM_KEYPOINTS):
            kind[:, hand, joint] = R.occluder_kind(seen[:, hand, joint], hand, joint).numpy()
    # the joint's own bone can still hide it: a finger flexed towards the camera covers its
    # knuckle. Own skin counts only within a thick radius of the centre.
    if centres is not None and radii is not None:
        covered = (kind == 0) & (surface < centres[..., 2] - radii - OWN_SURFACE_MARGIN_M)
        kind[covered] = 1
    return kind, surface.astype(np.float64), seen.numpy()


def vicon_markers(state: SceneState, config: SimulationConfig) -> dict[str, np.ndarray]:
    """Marker centres in the camera frame, metres: ``{name: (N, 3)}``.

    Hand markers sit on the skin of the back of the hand (a marker radius above it), so they are
    not the joint centres the pipeline estimates: RFIN/LFIN over the index MCP (thesis Figure 57),
    WRA/WRB on the radial and ulnar side of the wrist. Ten leather markers LEA1..LEA10 on the
    camera side of the piece: LEA1..LEA5 along the grasp row from the left hand to the right hand,
    LEA6..LEA10 below them (thesis Figure 53).
    """
    sim, leather, vicon = config.hand, config.leather, config.vicon
    lift = vicon.marker_radius_m
    markers: dict[str, np.ndarray] = {}
    for hand, prefix in ((LEFT, "L"), (RIGHT, "R")):
        k = state.keypoints[:, hand]
        dorsal = -state.palmar[:, hand]
        radial = state.radial[:, hand]
        markers[prefix + "FIN"] = k[:, 5] + dorsal * (sim.radius_metacarpal_m + lift)
        markers[prefix + "WRA"] = k[:, 0] + radial * 0.024 + dorsal * (0.012 + lift)
        markers[prefix + "WRB"] = k[:, 0] - radial * 0.024 + dorsal * (0.012 + lift)
    if state.sheet is None:  # free hands: no leather, no leather markers
        return markers
    grasp_row = leather.top_margin_m / leather.height_m
    rows = np.array([grasp_row, min(0.95, grasp_row + 0.55)])
    edge = min(0.45, (leather.side_margin_m + 0.02) / leather.width_m)
    columns = np.linspace(1.0 - edge, edge, leather.marker_columns)  # sheet column 1 is the left hand
    rr = np.repeat(rows[: leather.marker_rows] if leather.marker_rows <= 2 else np.linspace(grasp_row, 0.95, leather.marker_rows), len(columns))
    cc = np.tile(columns, leather.marker_rows)
    points = sample_grid(state.sheet, rr, cc)
    normals = sample_grid(state.sheet_normal, rr, cc)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    points = points + normals * (0.5 * leather.thickness_m + lift)
    for i in range(points.shape[1]):
        markers[f"LEA{i + 1}"] = points[:, i]
    return markers


def _gaps(n: int, probability: float, rng: np.random.Generator) -> np.ndarray:
    """``(n,)`` bool: samples where a marker is hidden (gaps of 3-30 samples)."""
    hidden = np.zeros(n, dtype=bool)
    starts = np.flatnonzero(rng.random(n) < probability)
    for s in starts:
        hidden[s: s + int(rng.integers(3, 31))] = True
    return hidden


def write_ground_truth_vicon(path: Path, perf: Performance, config: SimulationConfig, duration_s: float,
                             transform: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The Nexus CSV (60 Hz, world frame, Vicon clock); returns the exact Vicon-frame truth."""
    vicon = config.vicon
    n = int(np.ceil((vicon.clock_offset_s + duration_s + vicon.lead_s) * vicon.rate_hz)) + 1
    vicon_times = np.arange(n) / vicon.rate_hz
    state = perf.state(vicon_times - vicon.clock_offset_s, drape_sheet=False)
    rotation, translation = transform[:3, :3], transform[:3, 3]

    def to_world(points: np.ndarray) -> np.ndarray:
        return points @ rotation.T + translation

    markers_mm = {}
    for name, points in vicon_markers(state, config).items():
        world = to_world(points) + rng.normal(0.0, vicon.noise_m, points.shape)
        world[_gaps(n, vicon.gap_probability, rng)] = np.nan
        markers_mm[name] = world * 1000.0
    hand_rotation_world = np.einsum("ij,thjk->thik", rotation, state.hand_rotation)
    segments = {}
    for hand, name in ((LEFT, "LHand"), (RIGHT, "RHand")):
        if not state.present[hand]:
            continue
        rotvec_deg = np.degrees(Rotation.from_matrix(hand_rotation_world[:, hand]).as_rotvec())
        segments[name] = (rotvec_deg, to_world(state.keypoints[:, hand, 0]) * 1000.0)
    write_nexus_csv(path, vicon.rate_hz, markers_mm, subject=VICON_SUBJECT, segments=segments, first_frame=1)
    return {
        "vicon_times": vicon_times,
        "vicon_keypoints3d": to_world(state.keypoints),
        "vicon_position": to_world(state.keypoints[:, :, 5]),
        "vicon_rotation": hand_rotation_world,
    }


def _bone_table(bones: np.ndarray) -> np.ndarray:
    """``(5, 4)`` finger bone lengths to the ``(21,)`` per-bone layout (entry 0 unused = 0)."""
    out = np.zeros(NUM_KEYPOINTS)
    out[1:] = bones.reshape(-1)
    return out


def simulate_session(
    out: str | Path,
    config: SimulationConfig,
    camera: PinholeCamera | None = None,
    hand_model: HandConfig | None = None,
    progress: bool = False,
    leap: str | Path | None = None,
) -> SimulationResult:
    """Simulate one inspection recording into the session folder ``out`` (must not exist / be empty).

    Deterministic given ``config`` (including ``config.seed``) and the camera.

    Args:
        leap: a Leap Motion recording (``*.json.lz``, see :mod:`.leap`) whose real hand motion
            replaces ``config.motion``; it is placed by ``config.leap`` and lasts as long as the
            recording (``config.duration_s`` is ignored).
    """
    # The tensors here are mid-sized and many: torch's intra-op threads cost more in
    # synchronisation than they give, so run single-threaded.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _simulate(out, config, camera, hand_model, progress, leap)
    finally:
        torch.set_num_threads(threads)


def _simulate(out, config: SimulationConfig, camera, hand_model, progress: bool, leap=None) -> SimulationResult:

    started = time.perf_counter()
    camera = camera or PinholeCamera.thesis_kinect_v2()
    hand_model = hand_model or load_processing_config().hand
    rngs = _seeds(config.seed)
    if leap is not None:
        recording = load_leap(leap, hand_model)
        left = recording.duration_s - config.leap.start_s
        if left < 0.2:
            raise ValueError(f"{leap}: leap.start_s = {config.leap.start_s} s leaves {max(left, 0):.2f} s of a "
                             f"{recording.duration_s:.2f} s recording (needs >= 0.2 s)")
        duration = left if config.leap.duration_s is None else min(left, config.leap.duration_s)
        # the static scene (body, wall) stands behind the hand at the recording's distance
        config = replace(config, duration_s=duration,
                         scene=replace(config.scene, distance_m=config.leap.distance_m))
        perf = LeapPerformance(recording, config)
    else:
        perf = Performance(config, hand_model, rngs["performance"])
    timing = frame_timing(config.timing, config.duration_s, rngs["timing"])
    state = perf.state(timing.timestamps)
    uv = joint_truth(state, camera)
    renderer = SceneRenderer(camera, config)
    painter = Painter(camera.height, camera.width, rngs["rgb"])
    generator = torch.Generator().manual_seed(int(rngs["depth"].integers(2**62)))
    static = renderer.static_result()
    background = torch.cat([sensor_depth(static, config.depth, generator) for _ in range(BACKGROUND_FRAMES)])
    static_rgb = painter.paint(static.label, static.cos_incidence)[0]
    F_ = len(timing.timestamps)
    radii = own_radii(config.hand)
    kind = np.zeros((F_, 2, NUM_KEYPOINTS), dtype=np.int8)
    surface = np.zeros((F_, 2, NUM_KEYPOINTS))
    seen = np.zeros((F_, 2, NUM_KEYPOINTS), dtype=np.int16)
    extra = {
        "simulated": True,
        "openpose_coordinates": "registered",
        "simulation": to_mapping(config),
        "scene": f"leap recording {Path(leap).name}" if leap is not None else f"motion {config.motion}",
        "ground_truth": f"{TRUTH_FOLDER}/vicon.csv",
        "openpose_json": OPENPOSE_FOLDER,
    }
    device = {"model": "simulated Kinect v2", "serial": f"sim-{config.seed}"}
    with SessionWriter(out, camera, nominal_rate_hz=config.timing.device_rate_hz, depth_unit="uint16_mm",
                       device=device, extra=extra) as writer, ThreadPoolExecutor(max_workers=2) as pool:
        session_path = writer.path
        pending = []
        for start, stop, result in renderer.chunks(state):
            k, s, l = joint_visibility(uv[start:stop], result.label, result.depth, state.keypoints[start:stop], radii)
            kind[start:stop], surface[start:stop], seen[start:stop] = k, s, l
            depth_m = sensor_depth(result, config.depth, generator, background)
            depth_mm = torch.round(depth_m * 1000.0).clamp(0, 65535).to(torch.int32).numpy().astype(np.uint16)
            rgb = painter.paint_frames(result, static_rgb)
            for pending_future in pending:
                pending_future.result()
            pending = [pool.submit(writer.write_frame, rgb[i - start], depth_mm[i - start], float(timing.timestamps[i]), index=writer.reserve_index())
                       for i in range(start, stop)]
            if progress:
                log.info("simulated %d/%d frames", stop, F_)
        for pending_future in pending:
            pending_future.result()
        writer.update_counters({"offered": timing.offered, "written": F_, "dropped": timing.dropped})
    # the indices were reserved in order, so frame i of the timing is session index i
    occluded = kind != 0
    detections = detect(uv, occluded, camera.width, camera.height, config.detector, rngs["detector"])
    openpose_dir = session_path / OPENPOSE_FOLDER
    name = session_path.name
    for i in range(F_):
        hands = []
        for hand in (LEFT, RIGHT):
            points = detections.keypoints[i, hand]
            hands.append(None if not np.any(points[:, 2] > 0) else points)
        write_openpose_json(openpose_dir, i, hands[0], hands[1], prefix=name)
    truth_dir = session_path / TRUTH_FOLDER
    truth_dir.mkdir(parents=True, exist_ok=True)
    transform = world_from_camera(config.vicon.camera_position_m, config.vicon.camera_look_at_m)
    vicon_truth = write_ground_truth_vicon(truth_dir / "vicon.csv", perf, config, config.duration_s, transform, rngs["vicon"])
    truth_path = truth_dir / "truth.npz"
    np.savez_compressed(
        truth_path,
        timestamps=timing.timestamps,
        positions=np.arange(F_),
        device_frames=timing.device_frames,
        keypoints3d=state.keypoints,
        uv=uv,
        occluded=occluded,
        occluder_kind=kind,
        surface_depth=surface,
        seen_label=seen,
        position=state.keypoints[:, :, 5],
        rotation=state.hand_rotation,
        palm_rotation=state.palm_rotation,
        present=state.present,
        moving=state.moving,
        bone_lengths=np.stack([_bone_table(perf.bones[h]) for h in (LEFT, RIGHT)]),
        detections=detections.keypoints,
        detection_swapped=detections.swapped,
        detection_outlier=detections.outlier,
        detection_finger_swapped=detections.finger_swapped,
        world_from_camera=transform,
        clock_offset_s=np.float64(config.vicon.clock_offset_s),
        vicon_rate_hz=np.float64(config.vicon.rate_hz),
        **vicon_truth,
    )
    return SimulationResult(
        session=session_path, frames=F_, offered=timing.offered, openpose_dir=openpose_dir,
        vicon_csv=truth_dir / "vicon.csv", truth=truth_path, seconds=time.perf_counter() - started,
        occluded_fraction=float(occluded.mean()),
    )
