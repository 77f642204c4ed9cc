"""Generic ``t x y z qx qy qz qw`` trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.evaluate.tum import TumFormatError, read_tum, write_tum


def test_round_trip_converts_quaternion_order(tmp_path):
    t = np.arange(5) / 100.0
    p = np.random.default_rng(0).normal(size=(5, 3))
    q_xyzw = Rotation.from_rotvec(np.random.default_rng(1).normal(size=(5, 3))).as_quat()
    q_wxyz = q_xyzw[:, [3, 0, 1, 2]]
    path = write_tum(tmp_path / "gt.txt", t, p, q_wxyz)
    first = [line for line in path.read_text().splitlines() if not line.startswith("#")][0].split()
    np.testing.assert_allclose([float(v) for v in first[4:]], q_xyzw[0], atol=1e-8)  # TUM: w last
    track = read_tum(path)
    np.testing.assert_allclose(track.times, t)
    np.testing.assert_allclose(track.positions, p, atol=1e-8)
    np.testing.assert_allclose(track.quaternions_wxyz, q_wxyz, atol=1e-8)
    assert track.has_orientation


def test_csv_with_header_and_missing_samples(tmp_path):
    path = tmp_path / "gt.csv"
    path.write_text("t,x,y,z,qx,qy,qz,qw\n0.0,1,2,3,0,0,0,1\n0.1,,,,,,,\n0.2,1,2,3.5,0,0,0.7071068,0.7071068\n")
    track = read_tum(path)
    assert np.isnan(track.positions[1]).all() and np.isnan(track.quaternions_wxyz[1]).all()
    np.testing.assert_allclose(track.quaternions_wxyz[2], [0.7071068, 0, 0, 0.7071068], atol=1e-6)


def test_position_only(tmp_path):
    path = tmp_path / "gt.txt"
    path.write_text("# mocap\n1.0 0 0 0\n1.5 0 0 1\n")
    track = read_tum(path)
    assert not track.has_orientation
    np.testing.assert_allclose(track.positions[1], [0, 0, 1])


@pytest.mark.parametrize("text,line", [
    ("0 1 2 3\n1 1 2\n", 2),
    ("0 1 2 3\n1 1 x 3\n", 2),
    ("# c\n0 1 2 3\n0 1 2 3\n", 3),
    ("0 1 2 3 0 0 0 2\n", 1),
])
def test_errors_name_the_line(tmp_path, text, line):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(TumFormatError, match=f"line {line}"):
        read_tum(path)


# ---------------------------------------------------------------------------- issue 16
@pytest.mark.parametrize("text", ["0 1 2 inf\n", "0 1 2 1_000\n", ";;\n", "0 1 2 -Infinity\n"])
def test_infinite_and_odd_cells_are_refused(tmp_path, text):
    path = tmp_path / "t.txt"
    path.write_text("0.0 0 0 0\n" + text.replace("0 1", "1 1", 1))
    with pytest.raises(TumFormatError, match=r"t\.txt, line 2"):
        read_tum(path)
