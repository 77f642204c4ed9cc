"""Fixtures: a processed synthetic session, and copies of it with the gripper columns and robot joints."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.tensorpipe.process.outputs import trajectory_path

from ..process.synthetic import make_scene, write_scene_session


@pytest.fixture(scope="session")
def processed_out(tmp_path_factory) -> Path:
    """``tensorpipe process`` output of a small exact synthetic session (CSV without gripper columns)."""
    from handtraj.tensorpipe.process.pipeline import run_process

    root = tmp_path_factory.mktemp("export_source")
    session = write_scene_session(root / "session", make_scene(frames=30, seed=1))
    return run_process(session, root / "out").out_dir


def append_gripper_columns(out_dir: Path) -> dict[str, np.ndarray]:
    """Append ``aperture`` (m, 6 decimals) and ``grasp`` (0/1) after ``valid`` in both CSVs, as the
    trajectory stage writes them: empty on invalid rows, and also on every 7th valid row (aperture
    not measurable while the pose is). Returns the aperture each hand's CSV now holds (NaN empty)."""
    written = {}
    for number, hand in enumerate(HAND_NAMES):
        path = trajectory_path(out_dir, hand)
        rows = list(csv.reader(path.open(newline="")))
        header, body = rows[0], rows[1:]
        values = np.full(len(body), np.nan)
        lines = [",".join(header + ["aperture", "grasp"])]
        for i, row in enumerate(body):
            if row[-1] == "1" and i % 7 != 3:
                aperture = round(0.03 + 0.02 * np.sin(0.1 * i + number), 6)
                values[i] = aperture
                lines.append(",".join(row + [f"{aperture:.6f}", "1" if aperture < 0.03 else "0"]))
            else:
                lines.append(",".join(row + ["", ""]))
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        written[hand] = values
    return written


@pytest.fixture()
def gripper_out(tmp_path, processed_out) -> tuple[Path, dict[str, np.ndarray]]:
    """A copy of the processed output whose CSVs have the gripper columns."""
    out = tmp_path / "gripper_out"
    shutil.copytree(processed_out, out)
    return out, append_gripper_columns(out)
