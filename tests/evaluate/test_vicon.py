"""Vicon Nexus CSV: the fixture in Nexus's exact layout (with gaps), errors with line numbers, writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handtraj.tensorpipe.evaluate.vicon import ViconFormatError, read_nexus_csv, write_nexus_csv

FIXTURE = Path(__file__).parent / "data" / "nexus_gaps.csv"


def test_fixture_trajectories_with_gaps():
    capture = read_nexus_csv(FIXTURE)
    assert capture.rate_hz == 100
    np.testing.assert_array_equal(capture.frames, [1, 2, 3, 4, 5, 6])
    np.testing.assert_allclose(capture.times, np.arange(6) / 100)
    assert sorted(capture.markers) == ["Volunteer:LFIN", "Volunteer:RFIN", "Volunteer:RWRA"]
    lfin = capture.marker("LFIN")
    np.testing.assert_allclose(lfin[0], [-391.888, -6180.01, 1734.43])
    assert np.isnan(lfin[2:4]).all() and np.isfinite(lfin[[0, 1, 4, 5]]).all()
    rfin = capture.marker("Volunteer:RFIN")
    assert np.isnan(rfin[4]).all() and np.isfinite(rfin[5]).all()
    # the last marker's cells of the last row are empty: missing, not an error
    assert np.isnan(capture.marker("RWRA")[5]).all()
    np.testing.assert_allclose(capture.marker_m("LFIN")[1], np.array([-391.978, -6180.03, 1734.43]) / 1000)


def test_fixture_segments_and_model_outputs():
    capture = read_nexus_csv(FIXTURE)
    hand = capture.segment("RHand")
    np.testing.assert_allclose(hand.rotation_deg[0], [0, 0, 90])
    np.testing.assert_allclose(hand.translation_mm[3], [-378.721, -6190.02, 1714.16])
    assert np.isnan(hand.rotation_deg[2]).all()
    R = hand.matrices()
    np.testing.assert_allclose(R[0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)  # 90 deg about z
    assert np.isnan(R[2]).all()
    angles = capture.model_outputs["Volunteer:RWristAngles"]
    # the model-output block skips frame 3: placed by frame number, missing rows stay NaN
    np.testing.assert_allclose(angles[[0, 1, 3]], [[10.5, -3.25, 87], [10.6, -3.3, 87.1], [10.8, -3.4, 87.3]])
    assert np.isnan(angles[[2, 4, 5]]).all()
    assert [b.title for b in capture.blocks] == ["Trajectories", "Model Outputs", "Segments"]


def test_unknown_marker_lists_what_exists():
    capture = read_nexus_csv(FIXTURE)
    with pytest.raises(KeyError, match="RFIN"):
        capture.marker("LWRB")


def _damaged(tmp_path: Path, line: int, text: str) -> Path:
    lines = FIXTURE.read_text().splitlines()
    lines[line - 1] = text
    path = tmp_path / "damaged.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_malformed_number_names_line_and_column(tmp_path):
    path = _damaged(tmp_path, 8, "3,0,abc,,,-378.718,-6189.96,1714.06,-300.52,-6200.27,1690.14")
    with pytest.raises(ViconFormatError, match=r"line 8, column 3 \(X\)"):
        read_nexus_csv(path)
    capture = read_nexus_csv(path, strict=False)
    assert np.isnan(capture.marker("LFIN")[2]).all()
    assert any("line 8" in p for p in capture.problems)
    assert np.isfinite(capture.marker("RFIN")[2]).all()  # the rest of the row is kept


def test_bad_frame_number_and_missing_header(tmp_path):
    with pytest.raises(ViconFormatError, match="line 9"):
        read_nexus_csv(_damaged(tmp_path, 9, "x,0,1,2,3,4,5,6,7,8,9"))
    with pytest.raises(ViconFormatError, match="line 4.*Frame,Sub Frame"):
        read_nexus_csv(_damaged(tmp_path, 4, "Frame,X,Y,Z"))
    with pytest.raises(ViconFormatError, match="line 2"):
        read_nexus_csv(_damaged(tmp_path, 2, "fast"))


def test_too_many_cells_is_an_error_with_line(tmp_path):
    path = _damaged(tmp_path, 7, "2,0,1,2,3,4,5,6,7,8,9,10,11")
    with pytest.raises(ViconFormatError, match="line 7"):
        read_nexus_csv(path)
    capture = read_nexus_csv(path, strict=False)
    np.testing.assert_array_equal(capture.frames, [1, 3, 4, 5, 6])


def test_partial_sample_is_missing(tmp_path):
    path = _damaged(tmp_path, 6, "1,0,-391.888,,1734.43,-378.647,-6190.14,1713.82,-300.5,-6200.25,1690.125")
    capture = read_nexus_csv(path)
    assert np.isnan(capture.marker("LFIN")[0]).all()
    assert any("LFIN" in p for p in capture.problems)


def test_writer_round_trip_matches_nexus_layout(tmp_path):
    rng = np.random.default_rng(1)
    rfin = rng.normal(size=(7, 3)) * 300
    lfin = rng.normal(size=(7, 3)) * 300
    rfin[2] = np.nan
    rotation = np.tile([10.0, -20.0, 30.0], (7, 1))
    path = write_nexus_csv(tmp_path / "v.csv", 60, {"RFIN": rfin, "LFIN": lfin}, subject="S",
                           segments={"RHand": (rotation, rfin)}, first_frame=11)
    text = path.read_bytes().decode()
    assert text.startswith("Trajectories\r\n60\r\n,,S:RFIN,,,S:LFIN,,\r\nFrame,Sub Frame,X,Y,Z,X,Y,Z\r\n,,mm,mm,mm,mm,mm,mm\r\n11,0,")
    assert "\r\n13,0,,,," in text  # occluded marker: empty cells
    assert "\r\n\r\nSegments\r\n60\r\n,,S:RHand,,,,,\r\nFrame,Sub Frame,RX,RY,RZ,TX,TY,TZ\r\n,,deg,deg,deg,mm,mm,mm\r\n" in text
    capture = read_nexus_csv(path)
    np.testing.assert_array_equal(capture.frames, np.arange(11, 18))
    np.testing.assert_allclose(capture.marker("RFIN"), rfin, rtol=1e-8, atol=1e-6)
    np.testing.assert_allclose(capture.marker("LFIN"), lfin, rtol=1e-8, atol=1e-6)
    np.testing.assert_allclose(capture.segment("RHand").rotation_deg[0], [10, -20, 30])


def test_writer_never_overwrites(tmp_path):
    path = write_nexus_csv(tmp_path / "v.csv", 60, {"RFIN": np.zeros((2, 3))})
    with pytest.raises(FileExistsError):
        write_nexus_csv(path, 60, {"RFIN": np.zeros((2, 3))})
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        write_nexus_csv(tmp_path / "w.csv", 60, {"RFIN": np.zeros((2, 3)), "LFIN": np.zeros((3, 3))})


def test_semicolon_export(tmp_path):
    path = tmp_path / "semi.csv"
    path.write_text(FIXTURE.read_text().replace(",", ";"))
    capture = read_nexus_csv(path)
    np.testing.assert_allclose(capture.marker("LFIN")[0], [-391.888, -6180.01, 1734.43])


def test_devices_block_before_trajectories(tmp_path):
    """Exports with analog devices start with a ``Devices`` block at a higher rate, sub frames 0..n."""
    devices = ("Devices\n1000\n,,Imported AMTI Force Plate #1 - Force,,,Imported AMTI Force Plate #1 - Force,,\n"
               "Frame,Sub Frame,Fx,Fy,Fz,Fx,Fy,Fz\n,,N,N,N,N,N,N\n"
               + "".join(f"{f},{k},0.1,0.2,9.8,0,0,0\n" for f in (1, 2) for k in range(10)) + "\n")
    path = tmp_path / "with_devices.csv"
    path.write_text(devices + FIXTURE.read_text().replace("\r\n", "\n"))
    capture = read_nexus_csv(path)
    assert capture.rate_hz == 100
    assert [b.title for b in capture.blocks][:2] == ["Devices", "Trajectories"]
    assert len(capture.blocks[0].frames) == 20
    np.testing.assert_allclose(capture.marker("LFIN")[0], [-391.888, -6180.01, 1734.43])


def test_ansi_subject_name_and_binary_file(tmp_path):
    path = tmp_path / "ansi.csv"
    path.write_bytes(FIXTURE.read_text().replace("Volunteer", "Jos\u00e9").encode("cp1252"))
    assert "Jos\u00e9:LFIN" in read_nexus_csv(path).markers
    c3d = tmp_path / "trial.c3d"
    c3d.write_bytes(b"\x02\x50\x00\x00" * 100)
    with pytest.raises(ViconFormatError, match="binary"):
        read_nexus_csv(c3d)


# ---------------------------------------------------------------------------- issue 16: values checked before use
def test_file_cut_mid_number_is_refused_not_read_short(tmp_path):
    text = FIXTURE.read_bytes()
    cut = tmp_path / "cut.csv"
    cut.write_bytes(text[: text.rindex(b"1714.28") + 2])  # "...,17": the last value cut from 1714.28
    with pytest.raises(ViconFormatError, match=r"cut\.csv, line \d+: the last line has no line end"):
        read_nexus_csv(cut)
    capture = read_nexus_csv(cut, strict=False)
    assert any("cut off" in p for p in capture.problems)
    # The cut row is dropped from its block instead of holding 17 for 1714.28.
    assert len(capture.blocks[-1].frames) == len(read_nexus_csv(FIXTURE).blocks[-1].frames) - 1


@pytest.mark.parametrize("cell", ["inf", "-inf", "Infinity", "nan", "1e999"])
def test_non_finite_cells_are_refused(tmp_path, cell):
    path = _damaged(tmp_path, 8, f"3,0,{cell},-6180.1,1734.4,-378.718,-6189.96,1714.06,-300.52,-6200.27,1690.14")
    with pytest.raises(ViconFormatError, match=r"line 8, column 3 \(X\)"):
        read_nexus_csv(path)
    capture = read_nexus_csv(path, strict=False)
    assert np.isnan(capture.marker("LFIN")[2]).all()


def test_frame_number_beyond_int64_and_huge_cell(tmp_path):
    path = _damaged(tmp_path, 8, "9" * 30 + ",0,1,2,3,,,,,,")
    with pytest.raises(ViconFormatError, match="line 8: frame number"):
        read_nexus_csv(path)
    path = _damaged(tmp_path, 8, "3,0," + "1" * 200000 + ",,,,,,,,")
    with pytest.raises(ViconFormatError, match="damaged.csv"):
        read_nexus_csv(path)
