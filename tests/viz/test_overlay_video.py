from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from .conftest import CAMERA, FRAMES
from handtraj.kernels.camera import project
from handtraj.tensorpipe.session import Session
from handtraj.tensorpipe.viz.config import load_viz_config
from handtraj.tensorpipe.viz.inputs import VizInputError, load_run
from handtraj.tensorpipe.viz.overlay_video import OverlayRenderer, render_video


def test_video_has_every_frame_at_the_scaled_size(processed):
    result = render_video(processed, progress=False)
    assert result.video == processed / "render" / "overlay.mp4" and result.problems == []
    capture = cv2.VideoCapture(str(result.video))
    assert capture.isOpened()
    scale = load_viz_config().render.scale
    assert int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)) == CAMERA.width * scale
    assert int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)) == CAMERA.height * scale
    frames = 0
    while capture.read()[0]:
        frames += 1
    assert frames == FRAMES == result.frames_written
    assert len(result.stills) == load_viz_config().render.stills
    assert all(cv2.imread(str(p)) is not None for p in result.stills)


def test_video_is_h264_at_the_frames_own_times(processed):
    """Each video frame is shown at its session frame's timestamp (not at a nominal rate), in
    H.264, which browsers play."""
    av = pytest.importorskip("av")
    result = render_video(processed, progress=False)
    run = load_run(processed)
    expected = run.keypoints.t - run.keypoints.t[0]
    with av.open(str(result.video)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
        shown = np.array([float(frame.pts * frame.time_base) for frame in container.decode(stream)])
    np.testing.assert_allclose(np.sort(shown), expected, atol=1e-3)
    assert result.rate_hz == pytest.approx((len(expected) - 1) / expected[-1])


def test_video_at_a_constant_rate_when_asked(processed):
    av = pytest.importorskip("av")
    config = load_viz_config(overrides={"render": {"fps": 5.0}})
    result = render_video(processed, progress=False, config=config)
    with av.open(str(result.video)) as container:
        shown = np.sort([float(f.pts * f.time_base) for f in container.decode(container.streams.video[0])])
    np.testing.assert_allclose(np.diff(shown), 0.2, atol=1e-3)


def test_chosen_stills_only(processed):
    result = render_video(processed, still_positions=[2, 9], video=False, progress=False)
    assert result.video is None and not (processed / "render" / "overlay.mp4").exists()
    assert [p.name for p in result.stills] == ["frame_000002.png", "frame_000009.png"]
    image = cv2.imread(str(result.stills[0]))
    assert image.shape == (CAMERA.height * 2, CAMERA.width * 2, 3)


def test_unprocessed_still_is_an_error(processed):
    with pytest.raises(VizInputError, match="position 40 was not processed"):
        render_video(processed, still_positions=[40], video=False, progress=False)


def test_orientation_frame_drawn_at_the_position_keypoint(processed):
    """Known answer: each hand's frame origin projects onto the 2D position keypoint (5)."""
    run = load_run(processed)
    renderer = OverlayRenderer(run, Session.open(run.session_path()), load_viz_config())
    ok = np.isfinite(renderer.axes_uv[:, :, 0]).all(axis=-1)
    assert ok[:, 0].all() and not ok[5:7, 1].any()
    np.testing.assert_allclose(renderer.axes_uv[:, :, 0][ok], run.keypoints.uv[:, :, 5, :2][ok], atol=1e-6)
    # the z-axis tip goes where the camera sees a point 5 cm along the hand's z axis
    tip = run.keypoints.raw_position[0, 0] + 0.05 * run.keypoints.raw_rotation[0, 0][:, 2]
    np.testing.assert_allclose(renderer.axes_uv[0, 0, 3], project(torch.from_numpy(tip), CAMERA).numpy(), atol=1e-6)


def test_overlay_draws_the_skeleton_over_the_rgb(processed):
    run = load_run(processed)
    session = Session.open(run.session_path())
    config = load_viz_config()
    renderer = OverlayRenderer(run, session, config)
    image, problem = renderer.frame(0)
    assert problem is None
    wrist = run.keypoints.uv[0, 0, 0, :2]
    column, row = (np.round((wrist + 0.5) * config.render.scale - 0.5)).astype(int)
    np.testing.assert_array_equal(image[row, column], config.hand_colors.bgr(0))


def test_unreadable_frame_keeps_the_video_going(processed):
    run = load_run(processed)
    session = Session.open(run.session_path())
    session.file(3, "rgb").write_bytes(b"not a jpeg")
    result = render_video(processed, progress=False)
    assert result.frames_written == FRAMES
    assert any("position 3" in p for p in result.problems)


def test_missing_session_names_it(processed):
    import shutil

    shutil.rmtree(processed.parent / "session")
    with pytest.raises(VizInputError, match="session folder .*session.* does not exist"):
        render_video(processed, progress=False)
