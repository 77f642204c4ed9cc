"""`tensorpipe record` from the command line: happy path and user errors without tracebacks."""

from __future__ import annotations

import json
import sys

from click.testing import CliRunner

from handtraj.tensorpipe.record.cli import record
from handtraj.tensorpipe.session import Session

FAKE = ["--device", "fake", "--size", "64x48", "--rate", "100", "--no-progress"]


def run(*args):
    return CliRunner().invoke(record, list(args))


def test_record_fake_frames(tmp_path):
    result = run(str(tmp_path / "s"), *FAKE, "--frames", "12", "--jitter", "1")
    assert result.exit_code == 0, result.output
    assert "12 frames written, 0 dropped of 12 offered" in result.output
    session = Session.open(tmp_path / "s")
    assert len(session) == 12 and session.manifest["device"]["jitter_ms"] == 1.0
    assert session.manifest["stop_reason"] == "frames"
    assert session.manifest["extra"]["record_settings"]["recorder"]["writers"] == 2


def test_refuses_existing_session_and_resumes_into_a_part(tmp_path):
    assert run(str(tmp_path / "s"), *FAKE, "--frames", "3").exit_code == 0
    before = (tmp_path / "s" / "frames.csv").read_bytes()
    again = run(str(tmp_path / "s"), *FAKE, "--frames", "3")
    assert again.exit_code == 1 and "refusing to overwrite" in again.output and "Traceback" not in again.output
    assert (tmp_path / "s" / "frames.csv").read_bytes() == before
    resumed = run(str(tmp_path / "s"), *FAKE, "--frames", "4", "--resume")
    assert resumed.exit_code == 0, resumed.output
    assert len(Session.open(tmp_path / "s")) == 7


def test_unwritable_folder(tmp_path):
    (tmp_path / "file").write_text("x")
    result = run(str(tmp_path / "file" / "s"), *FAKE, "--frames", "3")
    assert result.exit_code == 1 and "cannot create the session folder" in result.output


def test_unplugged_device_message(tmp_path):
    result = run(str(tmp_path / "s"), *FAKE, "--frames", "50", "--fake-fail-after", "5")
    assert result.exit_code == 1
    assert "unplugged after 5 frames" in result.output and "5 frames written are intact" in result.output
    assert json.loads((tmp_path / "s" / "session.json").read_text())["ended_cleanly"] is False


def test_kinect_without_driver(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pylibfreenect2", None)
    result = run(str(tmp_path / "s"), "--device", "kinect", "--frames", "3")
    assert result.exit_code == 1 and "pip install pylibfreenect2" in result.output
    assert not (tmp_path / "s").exists()


def test_bad_flags(tmp_path):
    assert "WIDTHxHEIGHT" in run(str(tmp_path / "s"), "--device", "fake", "--size", "big").output
    assert "--rate applies to the fake device" in run(str(tmp_path / "s"), "--device", "kinect", "--rate", "60").output
    result = run(str(tmp_path / "s"), *FAKE, "--frames", "3", "--writers", "0")
    assert result.exit_code == 1 and "writers" in result.output


def test_progress_bar_never_counts_past_its_total():
    from handtraj.tensorpipe.record.cli import _Progress

    bar = _Progress(90, enabled=False)
    for written in (10, 90, 92):
        bar({"written": written, "offered": written, "dropped": 0}, 0)
        assert bar.bar.n <= bar.bar.total
    assert bar.bar.total == 92
    bar.close()
