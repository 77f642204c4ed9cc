"""Importing thesis-era folders of numbered .jpg + .npy pairs."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from handtraj.tensorpipe.record.cli import import_session
from handtraj.tensorpipe.record.importer import camera_from_file, import_folder
from handtraj.tensorpipe.session import Session, SessionError

from .helpers import CAMERA, frame_arrays


def thesis_tree(root, n=7, per_folder=3, depth_dtype="float_mm", start=1):
    """The thesis' layout: sub-folders of <= per_folder frames, numbered files, no manifest.

    Depth as pylibfreenect2 hands it out: float32 millimetres (or uint16 mm / float32 m).
    """
    for k in range(n):
        folder = root / f"{(k // per_folder):03d}"
        folder.mkdir(parents=True, exist_ok=True)
        rgb, depth_mm = frame_arrays(k)
        number = start + k
        cv2.imwrite(str(folder / f"{number}.jpg"), rgb)
        depth = {"float_mm": depth_mm.astype(np.float32), "uint16_mm": depth_mm,
                 "float_m": depth_mm.astype(np.float32) / 1000}[depth_dtype]
        np.save(folder / f"{number}.npy", depth)
    return root


def snapshot(root):
    return {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("depth_dtype", ["float_mm", "uint16_mm", "float_m"])
def test_import_thesis_tree(tmp_path, depth_dtype):
    source = thesis_tree(tmp_path / "thesis", depth_dtype=depth_dtype)
    before = snapshot(source)
    result = import_folder(source, tmp_path / "session", camera=CAMERA, camera_source="test", rate_hz=15.0)
    assert result.frames == 7 and result.source_depth == depth_dtype
    assert snapshot(source) == before  # the user's data is untouched
    session = Session.open(tmp_path / "session")
    assert len(session) == 7 and session.camera == CAMERA
    np.testing.assert_allclose(session.timestamps, np.arange(7) / 15.0)
    assert "synthetic" in session.manifest["extra"]["timestamps"]
    for k in (0, 3, 6):  # numbered 1..7 in the source; frame k is source number k + 1
        np.testing.assert_allclose(session.depth(k), frame_arrays(k)[1] / 1000, atol=1e-6)
    assert np.abs(session.rgb(3).astype(int) - frame_arrays(3)[0]).mean() < 3
    # JPGs are hard links to the source (same file system), never moves.
    jpg = session.file(0, "rgb")
    assert jpg.stat().st_nlink == 2 and result.linked + result.copied == 7
    if depth_dtype == "float_mm":
        assert result.converted == 7 and session.manifest["depth_unit"] == "float32_m"
    mapping = (tmp_path / "session" / "source_map.csv").read_text().splitlines()
    assert mapping[1].startswith("0,1,")


def test_numbering_restarting_in_every_folder(tmp_path):
    source = tmp_path / "thesis"
    for k in range(5):
        folder = source / f"part{k // 2 + 1}"  # part1, part2, part3; numbers 0, 1 in each
        folder.mkdir(parents=True, exist_ok=True)
        rgb, depth = frame_arrays(k)
        cv2.imwrite(str(folder / f"rgb_{k % 2:04d}.jpg"), rgb)
        np.save(folder / f"depth_{k % 2:04d}.npy", depth)
    import_folder(source, tmp_path / "session", camera=CAMERA)
    session = Session.open(tmp_path / "session")
    assert len(session) == 5
    for k in range(5):
        np.testing.assert_allclose(session.depth(k), frame_arrays(k)[1] / 1000, atol=1e-6)


def test_copy_instead_of_link(tmp_path):
    source = thesis_tree(tmp_path / "thesis", n=2, depth_dtype="uint16_mm")
    result = import_folder(source, tmp_path / "session", camera=CAMERA, link=False)
    assert result.copied == 2 and result.linked == 0
    assert Session.open(tmp_path / "session").file(0, "rgb").stat().st_nlink == 1


def test_unpaired_and_unreadable_files_are_reported(tmp_path):
    source = thesis_tree(tmp_path / "thesis", n=4)
    (source / "000" / "2.npy").unlink()
    (source / "001" / "4.npy").write_bytes(b"\x93NUMPY broken")
    result = import_folder(source, tmp_path / "session", camera=CAMERA)
    assert result.frames == 2
    assert any("no depth .npy for frame 2" in m for m in result.unpaired)
    assert any("4.npy: unreadable" in m for m in result.skipped)
    assert Session.open(tmp_path / "session").manifest["counters"]["dropped"] == 1


def test_refuses_to_overwrite_and_checks_sizes(tmp_path):
    source = thesis_tree(tmp_path / "thesis", n=2)
    (tmp_path / "session").mkdir()
    (tmp_path / "session" / "keep.txt").write_text("mine")
    with pytest.raises(SessionError, match="not empty"):
        import_folder(source, tmp_path / "session", camera=CAMERA)
    with pytest.raises(SessionError, match="image is 64x48, the camera .* is 512x424"):
        import_folder(source, tmp_path / "other")  # thesis intrinsics (512x424) do not fit
    with pytest.raises(SessionError, match="no numbered"):
        import_folder(tmp_path / "session", tmp_path / "third", camera=CAMERA)


def test_camera_from_real_kinect_calibration(shared_data):
    calib = next(shared_data.glob("kinect2-calibrations/*/calib_ir.yaml"))
    camera = camera_from_file(calib)
    assert (camera.width, camera.height) == (512, 424) and 300 < camera.fx < 400
    assert not camera.has_distortion  # the registered frame is undistorted


def test_cli_import_with_intrinsics(tmp_path):
    source = thesis_tree(tmp_path / "thesis", n=3)
    result = CliRunner().invoke(import_session, [str(source), str(tmp_path / "s"), "--intrinsics", "100,100,31.5,23.5,64,48",
                                                 "--rate", "15"])
    assert result.exit_code == 0, result.output
    assert "SYNTHETIC" in result.output
    manifest = json.loads((tmp_path / "s" / "session.json").read_text())
    assert manifest["nominal_rate_hz"] == 15.0 and manifest["camera"]["fx"] == 100.0
    again = CliRunner().invoke(import_session, [str(source), str(tmp_path / "s"), "--intrinsics", "100,100,31.5,23.5,64,48"])
    assert again.exit_code != 0 and "refusing to overwrite" in again.output and "Traceback" not in again.output
    assert "resume" not in again.output  # import has no --resume; only record does
