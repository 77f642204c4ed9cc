"""Fixtures: a few tiny exact synthetic sessions, built once per test session and copied per test."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from ..process.synthetic import make_scene, write_scene_session


@pytest.fixture(scope="session")
def template(tmp_path_factory) -> Path:
    return write_scene_session(tmp_path_factory.mktemp("batch_template") / "session", make_scene(frames=20, seed=1),
                               pixel_noise=0.5, rgb=False)


@pytest.fixture
def sessions(tmp_path, template) -> list[Path]:
    """Three copies of the template session (``copy2`` keeps modification times) under tmp_path/lab."""
    paths = []
    for name in ("s1", "s2", "s3"):
        paths.append(Path(shutil.copytree(template, tmp_path / "lab" / name, copy_function=shutil.copy2)))
    return paths
