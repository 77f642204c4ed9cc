"""`tensorpipe demo --force` deletes only what a finished demo wrote (issue 16)."""

from __future__ import annotations

import json

import click
import pytest

from handtraj.tensorpipe.demo import DEMO_MARKER, _demo_files, _prepare


def _finished_demo(out):
    (out / "session").mkdir(parents=True)
    (out / "session" / "session.json").write_text("{}")
    (out / "trajectories").mkdir()
    (out / "trajectories" / "trajectory_left.csv").write_text("t\n")
    (out / DEMO_MARKER).write_text(json.dumps({"motion": "periodic", "files": _demo_files(out)}))


def test_force_replaces_a_finished_demo(tmp_path):
    out = tmp_path / "demo"
    _finished_demo(out)
    with pytest.raises(click.ClickException, match="--force"):
        _prepare(out, force=False)
    _prepare(out, force=True)
    assert out.is_dir() and not any(out.iterdir())


def test_force_never_deletes_a_users_file(tmp_path):
    out = tmp_path / "demo"
    _finished_demo(out)
    (out / "trajectories" / "my_notes.txt").write_text("mine")
    with pytest.raises(click.ClickException, match=r"my_notes\.txt was not written by the demo"):
        _prepare(out, force=True)
    assert (out / "trajectories" / "my_notes.txt").read_text() == "mine"
    assert (out / "session" / "session.json").exists()  # nothing deleted at all


def test_force_refuses_an_unfinished_demo_and_a_changed_file(tmp_path):
    out = tmp_path / "demo"
    _finished_demo(out)
    (out / "trajectories" / "trajectory_left.csv").write_text("edited by the user\n")
    with pytest.raises(click.ClickException, match="changed since"):
        _prepare(out, force=True)
    (out / DEMO_MARKER).write_text(json.dumps({"motion": "periodic"}))
    with pytest.raises(click.ClickException, match="did not finish"):
        _prepare(out, force=True)
