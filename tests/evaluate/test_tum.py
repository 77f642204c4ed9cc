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


def test_evaluate_writes_tum_files_that_evo_ape_reads(tmp_path):
    """evaluate's TUM exports (ours + truth on our clock) go straight into evo_ape; with no marker
    lever and one hand, evo's rigid alignment and evaluate's registration agree."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from handtraj.tensorpipe.evaluate.evaluation import evaluate_output

    from .synthetic_truth import Truth, make_case

    known = Truth(offset_s=1.3, rotation=Rotation.from_rotvec([0.2, -1.0, 0.4]).as_matrix(),
                  translation=np.array([0.3, 2.5, 1.1]), scale=1.0)
    out, vicon = make_case(tmp_path, known, hands=("right",), noise_m=0.004)
    report = evaluate_output(out, vicon, plots_dir=False)
    folder = out / "evaluation" / "tum"
    ours, truth = read_tum(folder / "ours_right.tum"), read_tum(folder / "truth_right.tum")
    assert ours.has_orientation and truth.has_orientation
    assert np.isfinite(ours.positions).all() and np.isfinite(truth.positions).all()  # gaps left out for evo
    lines = [line.split() for line in (folder / "truth_right.tum").read_text().splitlines() if not line.startswith("#")]
    assert {len(cells) for cells in lines} == {8}
    evo = shutil.which("evo_ape") or str(Path(sys.executable).with_name("evo_ape"))
    if not Path(evo).exists():
        pytest.skip("evo is not installed (dev extra)")
    result = subprocess.run([evo, "tum", str(folder / "truth_right.tum"), str(folder / "ours_right.tum"), "-a"],
                            capture_output=True, text=True, timeout=120, env={"MPLBACKEND": "Agg", "PATH": "/usr/bin:/bin",
                                                                              "HOME": str(tmp_path)})
    assert result.returncode == 0, result.stderr
    rmse_m = float(next(line.split()[1] for line in result.stdout.splitlines() if line.strip().startswith("rmse")))
    assert rmse_m * 1000 == pytest.approx(report["hands"]["right"]["position"]["rmse_mm"], rel=0.25)
    assert rmse_m < 0.02
# ---------------------------------------------------------------------------- issue 16
@pytest.mark.parametrize("text", ["0 1 2 inf\n", "0 1 2 1_000\n", ";;\n", "0 1 2 -Infinity\n"])
def test_infinite_and_odd_cells_are_refused(tmp_path, text):
    path = tmp_path / "t.txt"
    path.write_text("0.0 0 0 0\n" + text.replace("0 1", "1 1", 1))
    with pytest.raises(TumFormatError, match=r"t\.txt, line 2"):
        read_tum(path)
