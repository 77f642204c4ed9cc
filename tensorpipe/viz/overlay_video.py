"""``tensorpipe render OUT``: an MP4 of the registered RGB with the 2D skeletons, each hand's
orientation frame and a small inset of the 3D skeletons, plus PNG stills of chosen frames.

The video has one frame per processed session frame, each shown at its own timestamp (the
recording rate is irregular: a session stored at about 13 Hz plays in real time, not at the nominal
30 fps), encoded as H.264 in MP4 (what browsers play) by PyAV, which carries its own FFmpeg
(``av``, in the ``viz`` extra). ``render.fps`` set: a constant rate instead. Without PyAV,
OpenCV's ``render.fourcc`` (mp4v, which browsers do not play) at the mean rate of the timestamps.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
from tqdm import tqdm

from handtraj.kernels.camera import project
from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.tensorpipe.viz.config import VizConfig, load_viz_config
from handtraj.tensorpipe.viz.drawing import (InsetView, draw_axes_2d, draw_label, draw_skeleton_2d,
                                             render_inset)
from handtraj.tensorpipe.viz.inputs import ProcessedRun, VizInputError, frame_poses_camera, load_run
from handtraj.tensorpipe.output_guard import OutputFolder

log = logging.getLogger(__name__)


@dataclass
class RenderResult:
    video: Path | None
    stills: list[Path] = field(default_factory=list)
    frames_written: int = 0
    #: "position N: why" for every frame drawn without its RGB
    problems: list[str] = field(default_factory=list)
    codec: str | None = None
    rate_hz: float | None = None  #: mean frame rate of the video


class OverlayRenderer:
    """Draws overlay frames of one processed run; holds what is shared by all frames."""

    def __init__(self, run: ProcessedRun, session, config: VizConfig | None = None):
        if run.keypoints is None:
            raise VizInputError(f"{run.out_dir / 'keypoints3d.npz'} is missing: nothing to draw")
        self.run = run
        self.session = session
        self.config = config or load_viz_config()
        self.keypoints = run.keypoints
        self.positions = run.frame_positions(session)
        self.pose_positions, self.pose_rotations = frame_poses_camera(run)
        self.colors = [self.config.hand_colors.bgr(hand) for hand in range(2)]
        camera = session.camera
        self.frame_size = (int(camera.width), int(camera.height))
        scale = self.config.render.scale
        self.video_size = (self.frame_size[0] * scale, self.frame_size[1] * scale)
        inset_width = int(round(self.video_size[0] * self.config.render.inset_fraction))
        self.inset_size = (inset_width, int(round(inset_width * 0.8)))
        elevation, azimuth = self.config.render.inset_view_deg
        points = np.where(self.keypoints.valid[..., None], self.keypoints.keypoints, np.nan)
        self.view = InsetView.fit(points, elevation, azimuth)
        self.axes_uv = self._project_axes(camera)
        self.truth = self._truth_at_frames()

    def _project_axes(self, camera) -> np.ndarray:
        """``(F, 2, 4, 2)`` pixels of each hand's frame origin and x, y, z axis tips (NaN if unknown)."""
        length = self.config.axis_length_m
        origin = self.pose_positions[:, :, None, :]
        tips = origin + length * np.swapaxes(self.pose_rotations, -1, -2)
        points = np.concatenate([origin, tips], axis=2)
        in_front = np.isfinite(points).all(axis=-1) & (np.nan_to_num(points[..., 2]) > 1e-3)
        safe = np.where(in_front[..., None], points, [0.0, 0.0, 1.0])
        uv = project(torch.from_numpy(safe), camera).numpy()
        uv[~in_front] = np.nan
        return uv

    def _truth_at_frames(self) -> np.ndarray | None:
        """``(F, 2, 3)`` ground-truth positions in the camera frame at each row's time, when known."""
        truth = self.run.ground_truth()
        if truth is None or len(truth.t) < 2:
            return None
        out = np.full((len(self.keypoints), 2, 3), np.nan)
        camera_positions = self.run.camera_truth_positions(truth)
        for hand in range(2):
            for axis in range(3):
                values = camera_positions[:, hand, axis]
                ok = np.isfinite(values)
                if ok.sum() >= 2:
                    out[:, hand, axis] = np.interp(self.keypoints.t, truth.t[ok], values[ok], left=np.nan, right=np.nan)
        return out

    def rows_for_positions(self, positions: Sequence[int]) -> list[int]:
        """Rows of keypoints3d.npz showing the given session positions; an error names those not processed."""
        rows = []
        for position in positions:
            match = np.flatnonzero(self.positions == position)
            if len(match) == 0:
                processed = self.positions[self.positions >= 0]
                span = f"{processed.min()}..{processed.max()}" if len(processed) else "none"
                raise VizInputError(f"session position {position} was not processed (processed positions: {span})")
            rows.append(int(match[0]))
        return rows

    def frame(self, row: int) -> tuple[np.ndarray, str | None]:
        """The overlay for one row of keypoints3d.npz: ``(H*s, W*s, 3)`` BGR and a problem (or None)."""
        config = self.config.render
        scale = config.scale
        position = int(self.positions[row])
        problem = None
        if position < 0:
            base = np.full((self.frame_size[1], self.frame_size[0], 3), 60, np.uint8)
            problem = f"row {row} (t = {self.keypoints.t[row]:.3f} s): no session frame with this time"
        else:
            try:
                base = self.session.rgb(position)
            except Exception as exc:  # FrameError names frame and file; keep rendering the others
                base = np.full((self.frame_size[1], self.frame_size[0], 3), 60, np.uint8)
                problem = f"position {position}: {exc}"
        image = cv2.resize(base, self.video_size, interpolation=cv2.INTER_LINEAR)
        for hand in range(2):
            draw_skeleton_2d(image, self.keypoints.uv[row, hand], self.colors[hand], scale=scale,
                             min_confidence=config.min_confidence, joint_valid=self.keypoints.valid[row, hand],
                             radius=config.joint_radius_px, thickness=config.bone_thickness_px)
            draw_axes_2d(image, self.axes_uv[row, hand, 0], self.axes_uv[row, hand, 1:], scale=scale,
                         thickness=config.bone_thickness_px)
        if self.inset_size[0] > 0:
            inset = render_inset(self.view, self.inset_size, self.keypoints.keypoints[row], self.keypoints.valid[row],
                                 self.colors, self.pose_positions[row], self.pose_rotations[row],
                                 self.config.axis_length_m, None if self.truth is None else self.truth[row])
            width, height = self.inset_size
            image[8:8 + height, -8 - width:-8] = inset
        # Labels keep their size relative to the picture (0.6 at the 1024 px of a scaled Kinect frame).
        font = max(0.3, 0.6 * self.video_size[0] / 1024)
        line = int(round(36 * font))
        valid_counts = self.keypoints.valid[row].sum(axis=1)
        text = f"t = {self.keypoints.t[row]:.3f} s   frame {position if position >= 0 else '-'}"
        draw_label(image, text, (10, image.shape[0] - line // 2), font_scale=font)
        for hand, name in enumerate(HAND_NAMES):
            draw_label(image, f"{name}: {valid_counts[hand]}/21 joints in 3D", (10, line * (hand + 1)),
                       color=self.colors[hand], font_scale=font)
        if problem is not None:
            draw_label(image, "RGB unreadable", (10, line * 3), color=(0, 0, 255), font_scale=font)
        return image, problem


def default_still_positions(renderer: OverlayRenderer, count: int) -> list[int]:
    """``count`` evenly spaced processed session positions, preferring frames where both hands are valid."""
    rows = np.flatnonzero(renderer.positions >= 0)
    if count <= 0 or len(rows) == 0:
        return []
    good = rows[renderer.keypoints.valid[rows].any(axis=2).all(axis=1)]
    pool = good if len(good) >= count else rows
    picks = np.unique(np.linspace(0, len(pool) - 1, count).round().astype(int))
    return [int(renderer.positions[pool[i]]) for i in picks]


def _atomic_imwrite(path: Path, image: np.ndarray) -> None:
    temporary = path.with_name(f".{path.stem}.partial{path.suffix}")
    if not cv2.imwrite(str(temporary), image):
        raise VizInputError(f"cannot write image {path}")
    os.replace(temporary, path)


class _AvWriter:
    """H.264 MP4 through PyAV: frames at the given times (millisecond time base), yuv420p,
    ``+faststart`` so a browser starts playing before the whole file has loaded."""

    def __init__(self, path: Path, size: tuple[int, int], codec: str, rate_hz: float):
        import av
        from fractions import Fraction

        self._av = av
        self.base = Fraction(1, 1000)
        self.container = av.open(str(path), "w", format="mp4", options={"movflags": "+faststart"})
        self.stream = self.container.add_stream(codec, rate=Fraction(rate_hz).limit_denominator(1000))
        self.stream.width, self.stream.height = size[0] - size[0] % 2, size[1] - size[1] % 2  # yuv420p: even sizes
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = self.base
        self.stream.codec_context.time_base = self.base
        self.stream.options = {"crf": "23", "preset": "veryfast"}
        self.last_pts = -1

    def write(self, image: np.ndarray, t_s: float) -> None:
        height, width = self.stream.height, self.stream.width
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(image[:height, :width]), format="bgr24")
        frame.pts = max(int(round(t_s * 1000)), self.last_pts + 1)  # strictly increasing
        frame.time_base = self.base
        self.last_pts = frame.pts
        for packet in self.stream.encode(frame):
            self.container.mux(packet)

    def release(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


class _CvWriter:
    """OpenCV's writer at a constant rate (no PyAV)."""

    def __init__(self, path: Path, size: tuple[int, int], fourcc: str, rate_hz: float):
        self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), rate_hz, size)
        if not self.writer.isOpened():
            raise VizInputError(f"OpenCV cannot write {fourcc!r} video to {path} (try render.fourcc: mp4v)")

    def write(self, image: np.ndarray, t_s: float) -> None:
        self.writer.write(image)

    def release(self) -> None:
        self.writer.release()


def video_times(t: np.ndarray, rows: Sequence[int], fps: float | None) -> tuple[np.ndarray, float]:
    """Presentation times (s from the first frame) of the video frames drawn from ``rows`` of the
    frame times ``t`` ``(F,)``, and their mean rate (Hz): the timestamps themselves, or a constant
    ``fps`` where given."""
    rows = np.asarray(rows, dtype=int)
    if fps:
        return np.arange(len(rows)) / float(fps), float(fps)
    times = np.asarray(t, dtype=float)[rows]
    times = times - times[0] if len(times) else times
    span = float(times[-1]) if len(times) > 1 else 0.0
    return times, ((len(times) - 1) / span if span > 0 else 30.0)


def render_video(out_dir: str | Path, video_path: str | Path | None = None, *, still_positions: Sequence[int] | None = None,
                 video: bool = True, every: int = 1, config: VizConfig | None = None,
                 progress: bool = True, force: bool = False) -> RenderResult:
    """Write ``OUT/render/overlay.mp4`` (or ``video_path``) and PNG stills ``OUT/render/frame_<position>.png``.

    Args:
        out_dir: processing output folder.
        still_positions: session positions to write as PNG; None: ``render.stills`` evenly spaced ones.
        video: False writes the stills only.
        every: draw every n-th processed frame in the video.

    Raises:
        VizInputError: the output or its session cannot be read, or a still position was not processed.
    """
    config = config or load_viz_config()
    if every < 1:
        raise VizInputError(f"every must be >= 1, got {every}")
    run = load_run(out_dir)
    session = run.open_session()
    renderer = OverlayRenderer(run, session, config)
    # Owned and written as a whole (output_guard): staged, then moved into OUT/render by commit().

    guards = [OutputFolder(Path(out_dir) / "render", "render", force=force, source=out_dir)]
    render_dir = guards[0].begin()
    if still_positions is None:
        still_positions = default_still_positions(renderer, config.render.stills)
    still_rows = renderer.rows_for_positions(still_positions)
    result = RenderResult(video=None)

    for position, row in zip(still_positions, still_rows):
        image, problem = renderer.frame(row)
        if problem:
            result.problems.append(problem)
        path = render_dir / f"frame_{int(position):06d}.png"
        _atomic_imwrite(path, image)
        result.stills.append(path)

    if video:
        if video_path is None or Path(video_path).parent.resolve() == guards[0].folder.resolve():
            video_path = render_dir / (Path(video_path).name if video_path is not None else "overlay.mp4")
        else:
            guards.append(OutputFolder(Path(video_path).parent, "render", force=force, source=out_dir))
            video_path = guards[-1].begin([Path(video_path).name]) / Path(video_path).name
        rows = range(0, len(renderer.keypoints), every)
        times, rate = video_times(renderer.keypoints.t, rows, config.render.fps)
        temporary = video_path.with_name(f".{video_path.stem}.partial{video_path.suffix or '.mp4'}")
        try:
            writer = _AvWriter(temporary, renderer.video_size, config.render.codec, rate)
            result.codec = config.render.codec
        except ImportError:
            log.warning("render: PyAV (pip install av) is not installed: writing %s with OpenCV at a constant "
                        "%.2f fps; browsers do not play it", config.render.fourcc, rate)
            writer = _CvWriter(temporary, renderer.video_size, config.render.fourcc, rate)
            result.codec = config.render.fourcc
        result.rate_hz = rate
        try:
            for row, t_s in tqdm(list(zip(rows, times)), desc="render", unit="frame", disable=not progress):
                image, problem = renderer.frame(row)
                if problem:
                    result.problems.append(problem)
                writer.write(image, float(t_s))
                result.frames_written += 1
        finally:
            writer.release()
        os.replace(temporary, video_path)
        result.video = video_path
    for guard in guards:
        guard.commit()
    result.stills = [guards[0].final(p) for p in result.stills]
    if result.video is not None:
        result.video = guards[-1].final(result.video)
    for problem in result.problems:
        log.warning("render: %s", problem)
    return result
