"""`tensorpipe check`: damage reported by frame, exit status, JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from handtraj.tensorpipe.record.checker import DAMAGED, INCOMPLETE, OK, check_session
from handtraj.tensorpipe.record.cli import check

from .helpers import make_session


def test_intact_session(tmp_path):
    path = make_session(tmp_path / "s", n=6)
    report = check_session(path)
    assert report.status == OK and report.frames == 6 and not report.problems
    assert report.effective_rate_hz == np.float64(30.0) or abs(report.effective_rate_hz - 30.0) < 1e-6
    # 2 of 64 columns are invalid in every test frame.
    assert abs(report.invalid_depth_fraction["mean"] - 2 / 64) < 1e-9
    result = CliRunner().invoke(check, [str(path)])
    assert result.exit_code == 0 and "status: OK" in result.output


def test_damaged_frames_are_listed(tmp_path):
    path = make_session(tmp_path / "s", n=6)
    (path / "frames/000000/000001.jpg").write_bytes(b"\xff\xd8\xff garbage")
    npy = path / "frames/000000/000002.npy"
    npy.write_bytes(npy.read_bytes()[:100])
    (path / "frames/000003/000004.jpg").unlink()
    report = check_session(path)
    assert report.status == DAMAGED
    bad = {(b.index, b.file.rsplit("/", 1)[-1]): b.why for b in report.bad_frames}
    assert set(bad) == {(1, "000001.jpg"), (2, "000002.npy"), (4, "000004.jpg")}
    assert "not a decodable image" in bad[(1, "000001.jpg")]
    assert "truncated" in bad[(2, "000002.npy")]
    assert bad[(4, "000004.jpg")] == "file missing"
    result = CliRunner().invoke(check, [str(path)])
    assert result.exit_code == DAMAGED
    assert "frame 2 (position 2)" in result.output and "000004.jpg: file missing" in result.output
    data = json.loads(CliRunner().invoke(check, [str(path), "--json"]).output)
    assert data["status"] == DAMAGED and len(data["bad_frames"]) == 3


def test_timestamps_gaps_and_cut_off(tmp_path):
    path = make_session(tmp_path / "s", n=6)
    lines = (path / "frames.csv").read_text().splitlines()
    fields = lines[4].split(",")  # frame 3 arrives 5 periods late
    fields[1] = repr(10.0 + 8 / 30)
    lines[4] = ",".join(fields)
    (path / "frames.csv").write_text("\n".join(lines) + "\n5,10.1")  # torn last row
    report = check_session(path)
    assert report.frames == 6  # the torn row is not counted
    assert report.non_increasing == [4] and report.status == DAMAGED
    assert report.gaps[0]["position"] == 3
    assert any("last line incomplete" in p for p in report.problems)


def test_cut_off_only_is_incomplete(tmp_path):
    path = make_session(tmp_path / "s", n=3)
    manifest = json.loads((path / "session.json").read_text())
    manifest["ended_cleanly"] = False
    (path / "session.json").write_text(json.dumps(manifest))
    (path / "frames/000000/.000003.jpg.tmp").write_bytes(b"x")
    report = check_session(path)
    assert report.status == INCOMPLETE and not report.bad_frames
    assert any("temporary file" in p for p in report.problems)


def test_not_a_session(tmp_path):
    result = CliRunner().invoke(check, [str(tmp_path)])
    assert result.exit_code == DAMAGED and "session.json does not exist" in result.output


def test_a_session_stored_below_its_nominal_rate_has_no_gaps_but_its_real_holes(tmp_path):
    """A 30 fps device whose frames are stored at ~13 Hz (what `simulate` and the thesis' recorder
    write): the regular intervals are not gaps, a frame lost in between is; the effective rate is
    the mean rate, frames - 1 over the duration."""
    from handtraj.tensorpipe.session import SessionWriter

    from .helpers import CAMERA, frame_arrays

    rng = np.random.default_rng(0)
    intervals = rng.uniform(0.066, 0.1, 19)
    intervals[10] = 0.4  # a hole
    times = 10.0 + np.concatenate([[0.0], np.cumsum(intervals)])
    with SessionWriter(tmp_path / "s", CAMERA, nominal_rate_hz=30.0, frames_per_folder=50) as writer:
        for k, t in enumerate(times):
            writer.write_frame(*frame_arrays(k), float(t))
    report = check_session(tmp_path / "s")
    assert [g["position"] for g in report.gaps] == [11]
    assert report.effective_rate_hz == pytest.approx(19 / (times[-1] - times[0]))
