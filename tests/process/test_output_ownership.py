"""Process outputs are owned and written as a whole (issue 16): no silent replacement, no mix."""

from __future__ import annotations

import errno
import json
import shutil

import pytest

from handtraj.tensorpipe.output_guard import MANIFEST_NAME, STAGING_PREFIX
from handtraj.tensorpipe.process import outputs
from handtraj.tensorpipe.process.pipeline import run_process


@pytest.fixture()
def two_sessions(session_dir, tmp_path):
    other = tmp_path / "session_b"
    shutil.copytree(session_dir, other)
    return session_dir, other


def test_process_b_does_not_silently_replace_session_a(two_sessions, tmp_path):
    session_a, session_b = two_sessions
    out = tmp_path / "O"
    run_process(session_a, out)
    before = (out / "trajectory_left.csv").read_bytes()
    with pytest.raises(outputs.OutputError, match=r"O/metadata\.json exists \(written by `process` from .*session.*--force"):
        run_process(session_b, out)
    assert (out / "trajectory_left.csv").read_bytes() == before
    run_process(session_b, out, force=True)
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert manifest["runs"]["process"]["state"] == "complete"
    assert manifest["runs"]["process"]["source"] == str(session_b.resolve())
    assert outputs.read_process_output(out).metadata["session"]["path"] == str(session_b.resolve())


def test_a_users_file_is_never_replaced_even_with_force(session_dir, tmp_path):
    out = tmp_path / "O"
    out.mkdir()
    (out / "trajectory_left.csv").write_text("my own\n")
    with pytest.raises(outputs.OutputError, match=r"trajectory_left\.csv exists and was not written by tensorpipe"):
        run_process(session_dir, out, force=True)
    assert (out / "trajectory_left.csv").read_text() == "my own\n"


def test_disk_full_leaves_the_previous_run_whole(session_dir, tmp_path, monkeypatch):
    out = tmp_path / "O"
    run_process(session_dir, out)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def full_disk(path, arrays):
        with open(path, "wb") as handle:
            handle.write(b"PK partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(outputs, "write_keypoints3d", full_disk)
    with pytest.raises(outputs.OutputError) as info:
        run_process(session_dir, out, force=True)
    message = str(info.value)
    assert "No space left on device" in message and "keypoints3d.npz" in message and "\n" not in message
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert after == before  # the old run, whole: trajectories and metadata of one run
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(STAGING_PREFIX)]
    outputs.read_process_output(out)


def test_reader_refuses_a_mix_of_two_runs(session_dir, tmp_path):
    out = tmp_path / "O"
    run_process(session_dir, out)
    outputs.read_process_output(out)
    text = (out / "trajectory_right.csv").read_text()
    (out / "trajectory_right.csv").write_text(text[:-2] + ("1" if text[-2] != "1" else "2") + "\n")  # one cell changed
    with pytest.raises(outputs.OutputError, match=r"trajectory_right\.csv is not the file `process` wrote"):
        outputs.read_process_output(out)
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    manifest["runs"]["process"]["state"] = "replacing"  # a run cut off between its renames
    (out / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(outputs.OutputError, match="cut off while replacing"):
        outputs.read_process_output(out)
