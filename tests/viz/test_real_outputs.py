"""The visual outputs on a folder written by the real `tensorpipe process` (not a hand-made fixture)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from handtraj.tensorpipe.keypoints import store
from handtraj.tensorpipe.process import pipeline
from handtraj.tensorpipe.viz import rerun_log
from handtraj.tensorpipe.viz.inputs import load_run
from handtraj.tensorpipe.viz.overlay_video import render_video
from handtraj.tensorpipe.viz.report import write_report

from .conftest import CAMERA, FRAMES, _write_session, keypoints_at


@pytest.fixture
def real_output(tmp_path):
    session = tmp_path / "session"
    stamps = _write_session(session)
    points = keypoints_at(stamps)
    uv = points[..., :2] / points[..., 2:] * CAMERA.fx + [CAMERA.cx, CAMERA.cy]
    keypoints = np.concatenate([uv, np.full((FRAMES, 2, 21, 1), 0.9)], axis=-1).astype(np.float32)
    store.write_keypoints(session, keypoints, np.arange(FRAMES), "openpose_json", {"note": "test"})
    out = tmp_path / "out"
    pipeline.run_process(session, out)
    return out


def test_report_render_and_view_on_a_real_process_output(real_output):
    run = load_run(real_output)
    assert run.session_path() == (real_output.parent / "session").resolve()
    assert set(run.trajectories) == {"left", "right"} and run.frame_name == "camera"
    page = write_report(real_output, progress=False).read_text()
    assert re.search(r"<h2 id='[^']+'>Frames</h2>", page) and "--lifting" in page
    result = render_video(real_output, still_positions=[0, FRAMES - 1], video=False, progress=False)
    assert len(result.stills) == 2 and result.problems == []
    pytest.importorskip("rerun")
    recording = rerun_log.write_recording(real_output, progress=False)
    assert recording.frames_logged == FRAMES and recording.problems == []
    assert "/world/camera/skeleton/left" in rerun_log.recording_entity_paths(recording.path)
