"""Fixtures: a processed synthetic session, and copies of it with the gripper columns and robot joints."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from ..process.synthetic import make_scene, write_scene_session
from .gripper import append_gripper_columns, strip_gripper_columns


@pytest.fixture(scope="session")
def processed_out(tmp_path_factory) -> Path:
    """``tensorpipe process`` output of a small exact synthetic session, its CSVs without gripper columns
    (the layout before them, which the export must still take)."""
    from handtraj.tensorpipe.process.pipeline import run_process

    root = tmp_path_factory.mktemp("export_source")
    session = write_scene_session(root / "session", make_scene(frames=30, seed=1))
    out = run_process(session, root / "out").out_dir
    strip_gripper_columns(out)
    return out


@pytest.fixture()
def gripper_out(tmp_path, processed_out) -> tuple[Path, dict]:
    """A copy of the processed output whose CSVs have the gripper columns."""
    out = tmp_path / "gripper_out"
    shutil.copytree(processed_out, out)
    return out, append_gripper_columns(out)
