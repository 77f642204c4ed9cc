"""OUT/ files: CSV with empty cells for invalid rows, npz, metadata, the overwrite rules."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from handtraj.tensorpipe.process import outputs


def table(n=5):
    t = np.arange(n) / 100.0
    position = np.stack([t, 2 * t, 1 + t], axis=1)
    quaternion = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    rpy = np.zeros((n, 3))
    valid = np.ones(n, bool)
    valid[2] = False
    position[2] = np.nan
    return t, position, quaternion, rpy, valid


def test_csv_round_trip_and_no_nan_written(tmp_path):
    t, position, quaternion, rpy, valid = table()
    path = outputs.write_trajectory_csv(tmp_path / "trajectory_left.csv", t, position, quaternion, rpy, valid)
    text = path.read_text()
    lines = text.splitlines()
    assert lines[0] == "t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid,aperture,grasp"
    assert lines[3] == "0.020000,,,,,,,,,,,0,,"  # invalid: time kept, every value empty
    assert "nan" not in text.lower()
    back = outputs.read_trajectory_csv(path)
    assert back.valid.tolist() == valid.tolist()
    np.testing.assert_allclose(back.position[valid], position[valid], atol=1e-6)
    assert np.isnan(back.position[2]).all() and np.isnan(back.quaternion[2]).all()
    np.testing.assert_allclose(back.t, t, atol=1e-6)


def test_csv_gripper_columns_round_trip(tmp_path):
    """aperture (m) and grasp (0/1) follow valid; empty where the aperture is unknown or the row invalid."""
    t, position, quaternion, rpy, valid = table()
    aperture = np.array([0.02, np.nan, 0.03, 0.08, 0.04])
    grasp = np.array([True, True, True, False, True])
    path = outputs.write_trajectory_csv(tmp_path / "g.csv", t, position, quaternion, rpy, valid, aperture, grasp)
    lines = path.read_text().splitlines()
    assert lines[1].endswith(",1,0.020000,1") and lines[2].endswith(",1,,") and lines[3].endswith(",0,,")
    back = outputs.read_trajectory_csv(path)
    np.testing.assert_allclose(back.aperture, [0.02, np.nan, np.nan, 0.08, 0.04], atol=1e-6)
    assert back.grasp.tolist() == [True, False, False, False, True]
    assert back.gripper_valid.tolist() == [True, False, False, True, True]


def test_csv_pose_only_file_still_read(tmp_path):
    """A file with the twelve pose columns only (earlier versions): no aperture, not an error."""
    path = tmp_path / "old.csv"
    path.write_text("t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid\n0,0,0,1,1,0,0,0,0,0,0,1\n0.01,,,,,,,,,,,0\n")
    back = outputs.read_trajectory_csv(path)
    assert back.valid.tolist() == [True, False] and np.isnan(back.aperture).all() and not back.grasp.any()


def test_csv_valid_row_with_nan_is_written_invalid(tmp_path):
    t, position, quaternion, rpy, valid = table()
    quaternion[1, 0] = np.nan  # claims valid, but a value is missing
    path = outputs.write_trajectory_csv(tmp_path / "x.csv", t, position, quaternion, rpy, valid)
    assert outputs.read_trajectory_csv(path).valid.tolist() == [True, False, False, True, True]


def test_csv_readable_by_numpy_genfromtxt(tmp_path):
    path = outputs.write_trajectory_csv(tmp_path / "x.csv", *table())
    data = np.genfromtxt(path, delimiter=",", names=True)
    assert math.isnan(data["x"][2]) and data["valid"][2] == 0 and data["x"][1] == pytest.approx(0.01)


@pytest.mark.parametrize("content, message", [
    ("a,b\n", "header"),
    ("t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid\n0,1,2\n", "line 2"),
    ("t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid\n0,a,0,0,1,0,0,0,0,0,0,1\n", "not a number"),
    ("t,x,y,z,qw,qx,qy,qz,roll,pitch,yaw,valid\n0,0,0,0,1,0,0,0,0,0,0,2\n", "valid must be"),
])
def test_csv_reader_errors_name_the_line(tmp_path, content, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(outputs.OutputError, match=message):
        outputs.read_trajectory_csv(path)
    with pytest.raises(outputs.OutputError, match="does not exist"):
        outputs.read_trajectory_csv(tmp_path / "missing.csv")


def test_metadata_nan_becomes_null(tmp_path):
    path = outputs.write_metadata(tmp_path / "metadata.json", {"tool": outputs.TOOL_NAME, "x": float("nan"), "a": np.float32(1.5)})
    data = json.loads(path.read_text())
    assert data["x"] is None and data["a"] == 1.5
    assert outputs.is_process_output(tmp_path)


def test_output_folder_rules(tmp_path):
    session = tmp_path / "session"
    session.mkdir()
    (session / "session.json").write_text("{}")
    with pytest.raises(outputs.OutputError, match="over the session"):
        outputs.prepare_output_folder(session, session, force=True)
    with pytest.raises(outputs.OutputError, match="over the session"):
        outputs.prepare_output_folder(tmp_path, session, force=True)  # the session lies inside
    other = tmp_path / "other_session"
    other.mkdir()
    (other / "frames.csv").write_text("index,timestamp_s,rgb,depth\n")
    with pytest.raises(outputs.OutputError, match="recorded session"):
        outputs.prepare_output_folder(other, session, force=True)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(outputs.OutputError, match="--force"):
        outputs.prepare_output_folder(busy, session)
    assert outputs.prepare_output_folder(busy, session, force=True) == busy.resolve()
    previous = tmp_path / "previous"
    previous.mkdir()
    outputs.write_metadata(previous / "metadata.json", {"tool": outputs.TOOL_NAME})
    # A previous run's files are replaced only with --force (issue 16), whichever session wrote them.
    with pytest.raises(outputs.OutputError, match=r"metadata\.json exists \(written by `process`.*--force"):
        outputs.prepare_output_folder(previous, session)
    assert outputs.prepare_output_folder(previous, session, force=True) == previous.resolve()
    fresh = outputs.prepare_output_folder(tmp_path / "new" / "deeper", session)
    assert fresh.is_dir()


def test_keypoints3d_requires_every_array(tmp_path):
    with pytest.raises(ValueError, match="lack"):
        outputs.write_keypoints3d(tmp_path / "k.npz", {"t": np.zeros(1)})
    np.savez(tmp_path / "k.npz", t=np.zeros(1))
    with pytest.raises(outputs.OutputError, match="lacks"):
        outputs.read_keypoints3d(tmp_path / "k.npz")


def test_rerun_warns_that_derived_results_are_stale(tmp_path, caplog):
    session = tmp_path / "session"
    session.mkdir()
    previous = tmp_path / "previous"
    (previous / "evaluation").mkdir(parents=True)
    (previous / "evaluation" / "metrics.json").write_text("{}")
    outputs.write_metadata(previous / "metadata.json", {"tool": outputs.TOOL_NAME})
    with caplog.at_level("WARNING"):
        outputs.prepare_output_folder(previous, session, force=True)
    assert "evaluation" in caplog.text and "stale" in caplog.text
    assert (previous / "evaluation" / "metrics.json").read_text() == "{}"  # left in place, not deleted


def test_spooled_arrays_make_the_archive_numpy_writes(tmp_path):
    """FrameArrays + write_keypoints3d (streamed from the files) give the members and the
    compressed bytes of numpy.savez_compressed, Fortran-ordered arrays included."""
    import zipfile

    rng = np.random.default_rng(0)
    F = 301
    arrays = {"t": np.arange(F, dtype=np.float64), "positions": np.arange(F), "keypoints": rng.normal(size=(F, 2, 21, 3)).astype(np.float32),
              "valid": rng.random((F, 2, 21)) > 0.5, "source": rng.integers(0, 5, (F, 2, 21)).astype(np.int8),
              "uv": rng.normal(size=(F, 2, 21, 3)).astype(np.float32), "measured_depth": rng.normal(size=(F, 2, 21)).astype(np.float32),
              "raw_position": rng.normal(size=(F, 2, 3)), "raw_rotation": rng.normal(size=(F, 2, 3, 3)),
              "raw_valid": np.asfortranarray(rng.random((F, 2)) > 0.5), "palm_template": rng.normal(size=(2, 6, 3))}
    np.savez_compressed(tmp_path / "numpy.npz", **arrays)
    spool = outputs.FrameArrays(tmp_path / "spool", F)
    for name, value in arrays.items():
        if name in ("palm_template", "raw_valid"):
            spool.put(name, value)
        else:
            for start in range(0, F, 70):
                spool.append(name, value[start:start + 70])
    files = spool.close()
    outputs.write_keypoints3d(tmp_path / "ours.npz", {name: files[name] for name in arrays})
    with zipfile.ZipFile(tmp_path / "numpy.npz") as ref, zipfile.ZipFile(tmp_path / "ours.npz") as ours:
        assert ours.namelist() == ref.namelist()
        for a, b in zip(ours.infolist(), ref.infolist()):
            assert ours.read(a) == ref.read(b) and (a.CRC, a.compress_size, a.extra) == (b.CRC, b.compress_size, b.extra)
    with pytest.raises(ValueError, match="short"):
        short = outputs.FrameArrays(tmp_path / "short", F)
        short.append("t", np.zeros(F - 1))
        short.close()


def test_csv_written_in_blocks_is_the_formatted_text(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    N = 1000
    t = np.arange(N) / 100
    values = rng.normal(size=(N, 10))
    valid = rng.random(N) > 0.2
    aperture = np.where(rng.random(N) > 0.5, rng.random(N), np.nan)
    grasp = rng.random(N) > 0.5
    text = outputs.format_trajectory_csv(t, values[:, :3], values[:, 3:7], values[:, 7:], valid, aperture, grasp)
    monkeypatch.setattr(outputs, "CSV_BLOCK_ROWS", 7)
    with outputs.TrajectoryCsvWriter(tmp_path / "a.csv") as writer:
        for start in range(0, N, 333):
            part = slice(start, start + 333)
            writer.write(t[part], values[part, :3], values[part, 3:7], values[part, 7:], valid[part], aperture[part], grasp[part])
    assert (tmp_path / "a.csv").read_text() == text
    assert not list(tmp_path.glob(".*.tmp"))
