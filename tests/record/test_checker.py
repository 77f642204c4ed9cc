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


# ---------------------------------------------------------------------------- issue 16
def _corrupt_middle(data: bytes) -> bytes:
    """Flip bytes in the entropy-coded data: OpenCV still decodes it, libjpeg warns."""
    corrupt = bytearray(data)
    start = len(data) // 2
    for k in range(start, start + 40):
        corrupt[k] ^= 0x55
    return bytes(corrupt)


def test_jpg_libjpeg_reports_corrupt_is_flagged(tmp_path):
    import cv2

    path = make_session(tmp_path / "s", n=3)
    jpg = path / "frames/000000/000001.jpg"
    rng = np.random.default_rng(0)
    noisy = cv2.GaussianBlur((rng.random((48, 64, 3)) * 255).astype(np.uint8), (5, 5), 1)
    ok, buffer = cv2.imencode(".jpg", noisy, [cv2.IMWRITE_JPEG_QUALITY, 95])
    damaged = _corrupt_middle(buffer.tobytes())
    assert cv2.imdecode(np.frombuffer(damaged, np.uint8), cv2.IMREAD_COLOR) is not None  # OpenCV accepts it
    jpg.write_bytes(damaged)
    cut = path / "frames/000000/000002.jpg"
    cut.write_bytes(cut.read_bytes()[:-2])  # no end-of-image marker
    report = check_session(path)
    bad = {b.index: b.why for b in report.bad_frames}
    assert report.status == DAMAGED and set(bad) == {1, 2}
    assert "libjpeg reports corrupt" in bad[1] and "extraneous bytes" in bad[1]
    assert "decodable" in bad[2] or "end-of-image" in bad[2]


def test_all_zero_and_all_nan_depth_are_flagged(tmp_path):
    from handtraj.tensorpipe.session import SessionWriter

    from .helpers import CAMERA, frame_arrays

    path = tmp_path / "s"
    with SessionWriter(path, CAMERA, nominal_rate_hz=30, depth_unit="float32_m") as writer:
        for k in range(3):
            rgb, depth = frame_arrays(k)
            depth = depth.astype(np.float32) / 1000
            if k == 1:
                depth[:] = 0
            if k == 2:
                depth[:] = np.nan
            writer.write_frame(rgb, depth, k / 30)
    report = check_session(path)
    assert report.status == DAMAGED
    assert {b.index: "no valid pixel" in b.why for b in report.bad_frames} == {1: True, 2: True}


def test_paths_leaving_the_session_are_bad_frames_not_reads(tmp_path):
    path = make_session(tmp_path / "s", n=3)
    (tmp_path / "X").mkdir()
    (tmp_path / "X" / "secret.npy").write_bytes((path / "frames/000000/000000.npy").read_bytes())
    text = (path / "frames.csv").read_text().replace("frames/000000/000001.npy", "../X/secret.npy")
    (path / "frames.csv").write_text(text.replace("frames/000000/000002.npy", "../X/absent.npy"))
    report = check_session(path)
    bad = {b.index: (b.file, b.why) for b in report.bad_frames}
    assert set(bad) == {1, 2} and all(f.endswith("frames.csv") for f, _ in bad.values())
    assert bad[1][1].replace("secret", "absent").replace("row 3", "row 4") == bad[2][1]


def test_fifo_frame_does_not_hang_check(tmp_path):
    import os
    import signal

    signal.alarm(60)
    path = make_session(tmp_path / "s", n=2)
    fifo = path / "frames/000000/000001.npy"
    fifo.unlink()
    os.mkfifo(fifo)
    report = check_session(path)
    signal.alarm(0)
    assert [(b.index, "not a regular file" in b.why) for b in report.bad_frames] == [(1, True)]
