"""Append the trajectory stage's gripper columns to a processed output (a test fixture helper)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.tensorpipe.process.outputs import trajectory_path


def append_gripper_columns(out_dir: Path) -> dict[str, np.ndarray]:
    """Append ``aperture`` (m, 6 decimals) and ``grasp`` (0/1) after ``valid`` in both CSVs, as the
    trajectory stage writes them: empty on invalid rows, and also on every 7th valid row (aperture
    not measurable while the pose is). Returns the aperture each hand's CSV now holds (NaN empty)."""
    written = {}
    strip_gripper_columns(out_dir)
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


def strip_gripper_columns(out_dir: Path) -> None:
    """Remove ``aperture`` / ``grasp`` from both CSVs where the trajectory stage wrote them (a CSV of
    the layout before the gripper columns, ending in ``valid``)."""
    for hand in HAND_NAMES:
        path = trajectory_path(out_dir, hand)
        rows = list(csv.reader(path.open(newline="")))
        keep = [i for i, name in enumerate(rows[0]) if name.strip() not in ("aperture", "grasp")]
        if len(keep) == len(rows[0]):
            continue
        path.write_text("\n".join(",".join(row[i] for i in keep) for row in rows if row) + "\n", encoding="utf-8")
