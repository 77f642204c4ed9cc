"""``tensorpipe view OUT``: a Rerun recording (``.rrd``) of a processed session, written headless.

Everything sits on one timeline, ``time`` (seconds, the clock of the trajectories and
keypoints3d.npz). Entity layout (the world is the output frame of metadata.json ``frame``; the
camera sits in it, identity when the output is in the camera frame)::

    world                                       view coordinates; annotation context (hand skeletons)
    world/camera                                camera -> output frame (static)
    world/camera/image                          pinhole of the registered frame (static)
    world/camera/image/rgb                      registered RGB (JPEG), per frame
    world/camera/image/depth                    depth, 16-bit PNG millimetres, per frame
    world/camera/image/keypoints/<hand>         2D keypoints (skeleton lines from the context)
    world/camera/skeleton/<hand>                3D skeleton of the lifting, camera frame
    world/camera/ground_truth/<hand>/skeleton   simulator ground truth keypoints, when present
    world/hands/<hand>/frame                    orientation frame arrows (x red, y green, z blue)
    world/hands/<hand>/position                 current position
    world/hands/<hand>/trajectory               the whole valid trajectory (static line strips)
    world/ground_truth/<hand>/...               ground truth position, frame and trajectory
    plots/<hand>/position/{x,y,z}, plots/<hand>/rpy/{roll,pitch,yaw}, plots/<hand>/valid

Open it with ``rerun OUT/recording.rrd`` (``pip install rerun-sdk`` provides the viewer).
"""

from __future__ import annotations

import logging
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from handtraj.kernels.hand_model import HAND_NAMES, KEYPOINT_NAMES, NUM_KEYPOINTS
from handtraj.tensorpipe.viz.config import VizConfig, load_viz_config
from handtraj.tensorpipe.viz.drawing import BONES
from handtraj.tensorpipe.process.outputs import Trajectory
from handtraj.tensorpipe.viz.inputs import GroundTruth, ProcessedRun, VizInputError, load_run

log = logging.getLogger(__name__)

TIMELINE = "time"
AXIS_COLORS_RGB = ((230, 40, 40), (40, 200, 40), (40, 90, 255))


def import_rerun():
    """The ``rerun`` module, or an error saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise VizInputError("the Rerun SDK is not installed: `pip install rerun-sdk` "
                            "(or `pip install handtraj[viz]`) to write .rrd recordings") from None
    return rerun


@dataclass
class RecordingResult:
    path: Path
    frames_logged: int = 0
    problems: list[str] = field(default_factory=list)


def _segments(points: np.ndarray, valid: np.ndarray) -> list[np.ndarray]:
    """Runs of consecutive valid samples of ``points`` ``(T, 3)`` as separate strips (gaps stay gaps)."""
    edges = np.diff(np.concatenate([[0], valid.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [points[a:b] for a, b in zip(starts, stops) if b - a >= 2]


def _log_pose_columns(rr, rec, entity: str, t: np.ndarray, position: np.ndarray, rotation: np.ndarray | None,
                      valid: np.ndarray, color: tuple[int, int, int], axis_length: float) -> None:
    """Position point and orientation arrows for every sample, as columns (no per-sample Python logging).

    position ``(T, 3)`` metres, rotation ``(T, 3, 3)`` columns = axes or None, valid ``(T,)`` bool;
    invalid samples log an empty batch so the viewer shows nothing rather than a stale pose.
    """
    times = rr.TimeColumn(TIMELINE, duration=t)
    lengths = valid.astype(np.int64)
    rec.send_columns(f"{entity}/position", indexes=[times],
                     columns=rr.Points3D.columns(positions=position[valid], colors=np.tile(color, (int(valid.sum()), 1)),
                                                 radii=np.full(int(valid.sum()), 0.008)).partition(lengths))
    if rotation is None:
        return
    ok = valid & np.isfinite(rotation).all(axis=(1, 2))
    origins = np.repeat(position[ok], 3, axis=0)
    vectors = axis_length * np.swapaxes(rotation[ok], 1, 2).reshape(-1, 3)
    colors = np.tile(np.asarray(AXIS_COLORS_RGB), (int(ok.sum()), 1))
    rec.send_columns(f"{entity}/frame", indexes=[times],
                     columns=rr.Arrows3D.columns(origins=origins, vectors=vectors, colors=colors).partition(3 * ok.astype(np.int64)))


def _log_trajectory(rr, rec, hand: str, trajectory: Trajectory, color, axis_length: float) -> None:
    valid = trajectory.valid & np.isfinite(trajectory.position).all(axis=1)
    if valid.sum() >= 2:
        rec.log(f"world/hands/{hand}/trajectory", rr.LineStrips3D(_segments(trajectory.position, valid), colors=[color],
                                                                 radii=[0.002]), static=True)
    if len(trajectory) == 0:
        return
    _log_pose_columns(rr, rec, f"world/hands/{hand}", trajectory.t, trajectory.position, trajectory.rotation_matrices(),
                      valid, color, axis_length)
    times = [rr.TimeColumn(TIMELINE, duration=trajectory.t)]
    for axis, name in enumerate("xyz"):
        rec.send_columns(f"plots/{hand}/position/{name}", indexes=times,
                         columns=rr.Scalars.columns(scalars=np.where(valid, trajectory.position[:, axis], np.nan)))
    for axis, name in enumerate(("roll", "pitch", "yaw")):
        rec.send_columns(f"plots/{hand}/rpy/{name}", indexes=times,
                         columns=rr.Scalars.columns(scalars=np.where(valid, trajectory.rpy[:, axis], np.nan)))
    rec.send_columns(f"plots/{hand}/valid", indexes=times, columns=rr.Scalars.columns(scalars=trajectory.valid.astype(np.float64)))


def _log_ground_truth(rr, rec, truth: GroundTruth, in_camera_frame: bool, axis_length: float) -> None:
    base = "world/camera/ground_truth" if in_camera_frame else "world/ground_truth"
    for hand, name in enumerate(HAND_NAMES):
        position = truth.position[:, hand]
        valid = np.isfinite(position).all(axis=1)
        if not valid.any():
            continue
        if valid.sum() >= 2:
            rec.log(f"{base}/{name}/trajectory", rr.LineStrips3D(_segments(position, valid), colors=[(255, 255, 255)],
                                                                radii=[0.0015]), static=True)
        rotation = None if truth.rotation is None else truth.rotation[:, hand]
        _log_pose_columns(rr, rec, f"{base}/{name}", truth.t, position, rotation, valid, (255, 255, 255), axis_length)
        times = [rr.TimeColumn(TIMELINE, duration=truth.t)]
        for axis, axis_name in enumerate("xyz"):
            rec.send_columns(f"plots/{name}/position/{axis_name}_truth", indexes=times,
                             columns=rr.Scalars.columns(scalars=position[:, axis]))


def _annotation_context(rr, config: VizConfig):
    classes = []
    for hand, name in enumerate(HAND_NAMES):
        classes.append(rr.ClassDescription(
            info=rr.AnnotationInfo(id=hand, label=name, color=config.hand_colors.rgb(hand)),
            keypoint_annotations=[rr.AnnotationInfo(id=j, label=KEYPOINT_NAMES[j]) for j in range(NUM_KEYPOINTS)],
            keypoint_connections=list(BONES)))
    classes.append(rr.ClassDescription(
        info=rr.AnnotationInfo(id=2, label="ground truth", color=(255, 255, 255)),
        keypoint_annotations=[rr.AnnotationInfo(id=j, label=KEYPOINT_NAMES[j]) for j in range(NUM_KEYPOINTS)],
        keypoint_connections=list(BONES)))
    return rr.AnnotationContext(classes)


def default_blueprint(run: ProcessedRun):
    """The layout the viewer opens with: the 3D scene, the image with its keypoints, and the plots."""
    import rerun.blueprint as rrb

    plots = [rrb.TimeSeriesView(origin=f"plots/{hand}/position", name=f"{hand} position (m)") for hand in run.trajectories]
    plots += [rrb.TimeSeriesView(origin=f"plots/{hand}/rpy", name=f"{hand} roll-pitch-yaw (rad)") for hand in run.trajectories]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="3D"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="world/camera/image", name="registered RGB + keypoints",
                                  contents=["$origin/rgb", "$origin/keypoints/**"]),
                rrb.Spatial2DView(origin="world/camera/image", name="depth", contents=["$origin/depth"]),
            ),
            rrb.Grid(*plots) if plots else rrb.TextLogView(origin="/", name="log"),
            column_shares=[3, 2, 2],
        ),
        collapse_panels=False,
    )


def write_recording(out_dir: str | Path, rrd_path: str | Path | None = None, *, every: int = 1,
                    with_images: bool = True, config: VizConfig | None = None, progress: bool = True) -> RecordingResult:
    """Write ``OUT/recording.rrd`` (or ``rrd_path``).

    Args:
        out_dir: processing output folder.
        every: log every n-th processed frame's images and keypoints (trajectories stay complete).
        with_images: False leaves RGB and depth out (when the session is not at hand: a session
            that cannot be opened also leaves them out, with a problem noted).

    Raises:
        VizInputError: the output folder cannot be read, or rerun-sdk is missing.
    """
    rr = import_rerun()
    config = config or load_viz_config()
    if every < 1:
        raise VizInputError(f"every must be >= 1, got {every}")
    run = load_run(out_dir)
    result = RecordingResult(path=Path(rrd_path) if rrd_path is not None else Path(out_dir) / "recording.rrd")
    result.problems.extend(run.warnings)
    session = None
    if with_images:
        try:
            session = run.open_session()
        except VizInputError as exc:
            result.problems.append(f"RGB and depth left out: {exc}")

    result.path.parent.mkdir(parents=True, exist_ok=True)
    temporary = result.path.with_name(f".{result.path.stem}.partial.rrd")
    rec = rr.RecordingStream("handtraj", recording_id=uuid.uuid4())
    rec.save(temporary, default_blueprint=default_blueprint(run))
    try:
        _log_run(rr, rec, run, session, config, every, result, progress)
    finally:
        rec.flush()
        rec.disconnect()
    os.replace(temporary, result.path)
    for problem in result.problems:
        log.warning("view: %s", problem)
    return result


def _log_run(rr, rec, run: ProcessedRun, session, config: VizConfig, every: int, result: RecordingResult, progress: bool) -> None:
    in_camera = run.camera_to_frame is None
    rec.log("world", rr.ViewCoordinates.RDF if in_camera else rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world", _annotation_context(rr, config), static=True)
    if not in_camera:
        matrix = run.camera_to_frame
        rec.log("world/camera", rr.Transform3D(translation=matrix[:3, 3], mat3x3=matrix[:3, :3]), static=True)
    camera = session.camera if session is not None else None
    if camera is not None:
        rec.log("world/camera/image", rr.Pinhole(focal_length=[camera.fx, camera.fy], principal_point=[camera.cx, camera.cy],
                                                 resolution=[camera.width, camera.height], camera_xyz=rr.ViewCoordinates.RDF,
                                                 image_plane_distance=0.3), static=True)

    for hand, name in enumerate(HAND_NAMES):
        if name in run.trajectories:
            _log_trajectory(rr, rec, name, run.trajectories[name], config.hand_colors.rgb(hand), config.axis_length_m)
    truth = run.ground_truth()
    if truth is not None:
        _log_ground_truth(rr, rec, truth, in_camera_frame=truth.in_camera_frame or in_camera, axis_length=config.axis_length_m)

    keypoints = run.keypoints
    if keypoints is None:
        return
    positions = run.frame_positions(session) if session is not None else np.full(len(keypoints), -1)
    truth_rows = None
    if truth is not None and truth.keypoints is not None and len(truth.t):
        truth_rows = np.clip(np.searchsorted(truth.t, keypoints.t), 0, len(truth.t) - 1)
    quality = [int(cv2.IMWRITE_JPEG_QUALITY), config.rerun.jpeg_quality]
    joint_ids = np.arange(NUM_KEYPOINTS)
    for count, row in enumerate(tqdm(range(0, len(keypoints), every), desc="view", unit="frame", disable=not progress)):
        rec.set_time(TIMELINE, duration=float(keypoints.t[row]))
        position = int(positions[row])
        if session is not None and position >= 0:
            try:
                ok, jpeg = cv2.imencode(".jpg", session.rgb(position), quality)
                if ok:
                    rec.log("world/camera/image/rgb", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
                if count % config.rerun.depth_every == 0:
                    # 16-bit PNG: lossless millimetres at a fraction of the raw size
                    depth_mm = np.round(session.depth(position) * 1000.0).clip(0, 65535).astype(np.uint16)
                    ok, png = cv2.imencode(".png", depth_mm)
                    if ok:
                        rec.log("world/camera/image/depth", rr.EncodedDepthImage(png.tobytes(), media_type="image/png", meter=1000.0))
            except Exception as exc:  # FrameError names frame and file; the rest of the recording goes on
                result.problems.append(f"position {position}: {exc}")
        elif session is not None:
            result.problems.append(f"row {row} (t = {keypoints.t[row]:.3f} s): no session frame with this time")
        for hand, name in enumerate(HAND_NAMES):
            uv = keypoints.uv[row, hand]
            seen = np.isfinite(uv[:, :2]).all(axis=1) & (np.nan_to_num(uv[:, 2]) > 0)
            rec.log(f"world/camera/image/keypoints/{name}",
                    rr.Points2D(uv[seen, :2], class_ids=np.full(int(seen.sum()), hand), keypoint_ids=joint_ids[seen], radii=2.0))
            lifted = keypoints.valid[row, hand] & np.isfinite(keypoints.keypoints[row, hand]).all(axis=1)
            rec.log(f"world/camera/skeleton/{name}",
                    rr.Points3D(keypoints.keypoints[row, hand][lifted], class_ids=np.full(int(lifted.sum()), hand),
                                keypoint_ids=joint_ids[lifted], radii=0.004))
            if truth_rows is not None:
                points = truth.keypoints[truth_rows[row], hand]
                ok = np.isfinite(points).all(axis=1)
                rec.log(f"world/camera/ground_truth/{name}/skeleton",
                        rr.Points3D(points[ok], class_ids=np.full(int(ok.sum()), 2), keypoint_ids=joint_ids[ok], radii=0.003))
        result.frames_logged += 1


def recording_entity_paths(path: str | Path) -> list[str]:
    """Entity paths stored in an ``.rrd`` file (read back with the SDK's reader)."""
    import_rerun()
    from rerun.chunk import RrdReader

    return sorted(RrdReader(str(path)).store().schema().entity_paths())
