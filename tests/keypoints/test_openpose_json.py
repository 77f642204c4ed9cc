"""OpenPose --write_json reader and writer, against files in the exact layout OpenPose writes.

The fixtures below are written out literally, following OpenPose's PeopleJsonSaver output (one
line, no spaces, ``person_id`` from 1.3 on, 0,0,0 for a keypoint not found, empty arrays for a
model that did not run, ``"people":[]`` for nobody), plus OpenPose's own 1.2 files from
shared data.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handtraj.tensorpipe.keypoints.openpose_json import (
    OpenPoseJsonConfig,
    format_openpose_json,
    frame_number,
    read_openpose_folder,
    read_openpose_json,
    select_person,
    write_openpose_json,
)
from handtraj.tensorpipe.keypoints.store import load_keypoints

EMPTY_3D = '"pose_keypoints_3d":[],"face_keypoints_3d":[],"hand_left_keypoints_3d":[],"hand_right_keypoints_3d":[]'


def hand_values(x0: float, y0: float, confidence: float = 0.8, missing: tuple[int, ...] = ()) -> list[float]:
    values = []
    for k in range(21):
        if k in missing:
            values += [0, 0, 0]
        else:
            values += [round(x0 + 3 * k, 3), round(y0 - 2 * k, 3), confidence]
    return values


def numbers(values) -> str:
    return ",".join(("0" if v == 0 else format(v, ".6g")) for v in values)


def person(left, right, person_id: bool = True, pose: str = "") -> str:
    head = '"person_id":[-1],' if person_id else ""
    return ("{" + head + f'"pose_keypoints_2d":[{pose}],"face_keypoints_2d":[],'
            f'"hand_left_keypoints_2d":[{numbers(left)}],"hand_right_keypoints_2d":[{numbers(right)}],' + EMPTY_3D + "}")


def openpose_file(folder: Path, number: int, people: list[str], version: str = "1.3", prefix: str = "clip") -> Path:
    path = folder / f"{prefix}_{number:012d}_keypoints.json"
    path.write_text('{"version":' + version + ',"people":[' + ",".join(people) + "]}", encoding="utf-8")
    return path


# ---------------------------------------------------------------------------- single files
def test_reads_13_file_with_person_id_and_zero_points(tmp_path):
    path = openpose_file(tmp_path, 0, [person(hand_values(100, 200, missing=(4, 8)), hand_values(300, 210))])
    frame = read_openpose_json(path)
    assert frame.version == pytest.approx(1.3)
    assert frame.people[0].person_id == -1
    left = frame.people[0].left
    assert left.shape == (21, 3)
    assert np.isnan(left[[4, 8], :2]).all() and (left[[4, 8], 2] == 0).all()
    np.testing.assert_allclose(left[5], (115, 190, 0.8), rtol=1e-6)
    np.testing.assert_allclose(frame.people[0].right[0], (300, 210, 0.8), rtol=1e-6)


def test_reads_12_file_without_person_id(tmp_path):
    path = openpose_file(tmp_path, 3, [person(hand_values(50, 60), [], person_id=False)], version="1.2")
    frame = read_openpose_json(path)
    assert frame.people[0].person_id is None
    assert frame.people[0].right is None  # empty array: the hand model did not run / no hand
    assert frame.people[0].left is not None


def test_real_openpose_12_files_body_only(shared_data):
    folder = shared_data / "openpose-json-real"
    for path in sorted(folder.glob("*_keypoints.json")):
        frame = read_openpose_json(path)
        assert frame.version == pytest.approx(1.2)
        assert len(frame.people) == 1
        assert frame.people[0].left is None and frame.people[0].right is None
        assert frame.people[0].problems == {}
    result = read_openpose_folder(folder)
    assert list(result.positions) == [0, 1, 2]
    assert not np.isfinite(result.keypoints[..., :2]).any() and (result.keypoints[..., 2] == 0).all()
    assert result.reasons == {}  # empty hand arrays are "no hand", not an error
    assert result.counts["files"] == 3


def test_frame_number_from_file_names():
    assert frame_number("du_wohn_wo_000000000002_keypoints.json") == 2
    assert frame_number("000123_keypoints.json") == 123
    assert frame_number("video_000000001500_keypoints.json") == 1500
    assert frame_number("notes.json") is None


def test_person_rule_highest_hand_confidence(tmp_path):
    weak = person(hand_values(10, 300, confidence=0.1), hand_values(40, 300, confidence=0.1))
    strong = person(hand_values(200, 300, confidence=0.9), [0] * 63)
    path = openpose_file(tmp_path, 0, [weak, strong])
    people = read_openpose_json(path).people
    assert select_person(people) == 1
    assert select_person(people, "first") == 0
    result = read_openpose_folder(tmp_path)
    np.testing.assert_allclose(result.keypoints[0, 0, 0], (200, 300, 0.9), rtol=1e-6)
    assert np.isnan(result.keypoints[0, 1, :, 0]).all()  # 63 zeros: hand not found


# ---------------------------------------------------------------------------- bad input
def test_bad_files_mark_the_hand_missing_and_the_run_goes_on(tmp_path):
    openpose_file(tmp_path, 0, [person(hand_values(100, 200), hand_values(300, 200))])
    openpose_file(tmp_path, 1, [])  # nobody
    path = tmp_path / "clip_000000000002_keypoints.json"  # truncated mid-write
    path.write_text('{"version":1.3,"people":[{"person_id":[-1],"pose_keypoints_2d":[1,2', encoding="utf-8")
    openpose_file(tmp_path, 3, [person(hand_values(100, 200)[:60], hand_values(300, 200))])  # wrong length
    openpose_file(tmp_path, 4, [person(hand_values(100, 200), hand_values(900, 200))])  # right outside 512
    nan_file = openpose_file(tmp_path, 5, [person(hand_values(100, 200), hand_values(300, 200))])
    nan_file.write_text(nan_file.read_text().replace("300,200,0.8", "NaN,200,0.8", 1))
    (tmp_path / "clip_000000000006_keypoints.json").write_bytes(b"\xff\xfe\x00garbage")

    result = read_openpose_folder(tmp_path)
    k = result.keypoints
    assert list(result.positions) == [0, 1, 2, 3, 4, 5, 6]
    assert np.isfinite(k[0, :, :, :2]).all()
    assert not np.isfinite(k[1:3, :, :, :2]).any()
    assert not np.isfinite(k[3, 0, :, :2]).any() and np.isfinite(k[3, 1, :, :2]).all()
    assert np.isfinite(k[4, 0, :, :2]).all() and not np.isfinite(k[4, 1, :, :2]).any()
    assert not np.isfinite(k[5, 1, :, :2]).any()
    assert 1 not in result.reasons  # "people": [] is normal
    assert "not valid JSON" in result.reasons[2][0] and "clip_000000000002" in result.reasons[2][0]
    assert "63" in result.reasons[3][0] and result.reasons[3][0].startswith("left:")
    assert "outside" in result.reasons[4][0] and result.reasons[4][0].startswith("right:")
    assert "finite" in result.reasons[5][0]
    assert result.counts["missing_by_reason"] == {"unreadable_file": 2, "bad_array": 1, "outside_image": 1, "non_finite": 1}


def test_files_read_in_blocks_give_the_one_pass_result(tmp_path, monkeypatch, caplog):
    """Files are parsed and checked a block at a time: blocks of 2 files give the same keypoints,
    reasons, counts and log lines (in file order) as one block."""
    from handtraj.tensorpipe.keypoints import openpose_json

    openpose_file(tmp_path, 0, [person(hand_values(100, 200), hand_values(300, 200))])
    openpose_file(tmp_path, 1, [])
    (tmp_path / "clip_000000000002_keypoints.json").write_text('{"version":1.3,"people":[{', encoding="utf-8")
    openpose_file(tmp_path, 3, [person(hand_values(100, 200)[:60], hand_values(300, 200))])
    openpose_file(tmp_path, 4, [person(hand_values(100, 200), hand_values(900, 200))])
    openpose_file(tmp_path, 5, [person(hand_values(120, 210), hand_values(320, 190))])

    def read():
        caplog.clear()
        result = read_openpose_folder(tmp_path)
        return result, [r.getMessage() for r in caplog.records]

    one, one_log = read()
    monkeypatch.setattr(openpose_json, "_FILE_BLOCK", 2)
    blocks, blocks_log = read()
    np.testing.assert_array_equal(blocks.keypoints, one.keypoints)
    assert blocks.reasons == one.reasons and blocks.counts == one.counts and blocks_log == one_log
    assert len(one_log) == 3 and len(one.reasons) == 3


def test_duplicate_frame_numbers_are_refused(tmp_path):
    openpose_file(tmp_path, 7, [], prefix="a")
    openpose_file(tmp_path, 7, [], prefix="b")
    from handtraj.tensorpipe.keypoints.store import KeypointStoreError

    with pytest.raises(KeypointStoreError, match="both claim frame 7"):
        read_openpose_folder(tmp_path)


# ---------------------------------------------------------------------------- writer
def test_writer_produces_openpose_13_layout_exactly(tmp_path):
    left = np.zeros((21, 3))
    left[:, 0], left[:, 1], left[:, 2] = np.arange(21) + 0.5, 100.25, 0.875
    left[3] = np.nan  # not found -> 0,0,0
    path = write_openpose_json(tmp_path, 42, left, None, prefix="session")
    assert path.name == "session_000000000042_keypoints.json"
    text = path.read_text()
    expected_left = ",".join("0,0,0" if k == 3 else f"{k + 0.5:g},100.25,0.875" for k in range(21))
    assert text == ('{"version":1.3,"people":[{"person_id":[-1],"pose_keypoints_2d":[],"face_keypoints_2d":[],'
                    f'"hand_left_keypoints_2d":[{expected_left}],"hand_right_keypoints_2d":[{",".join(["0"] * 63)}],'
                    + EMPTY_3D + "}]}")
    assert "\n" not in text and " " not in text
    with pytest.raises(FileExistsError):
        write_openpose_json(tmp_path, 42, left, None, prefix="session")


def test_writer_nobody_and_precision(tmp_path):
    assert write_openpose_json(tmp_path, 0, None, None).read_text() == '{"version":1.3,"people":[]}'
    hand = np.full((21, 3), (123.456789, 0.000012345, 0.3333333))
    text = format_openpose_json([{"left": hand, "right": hand}])
    assert "123.457,1.2345e-05,0.333333" in text  # C++ ostream default: 6 significant digits


def test_writer_12_has_the_same_keys_as_real_openpose_12(shared_data, tmp_path):
    real = json.loads((shared_data / "openpose-json-real" / "du_wohn_wo_000000000000_keypoints.json").read_text())
    written = json.loads(format_openpose_json([{"left": None, "right": None}], version="1.2"))
    assert list(written) == list(real)
    assert list(written["people"][0]) == list(real["people"][0])


def test_writer_reader_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    left = np.column_stack([rng.uniform(0, 511, 21), rng.uniform(0, 423, 21), rng.uniform(0.05, 1, 21)])
    left[[2, 17]] = np.nan
    write_openpose_json(tmp_path, 5, left, None, prefix="x")
    got = read_openpose_json(tmp_path / "x_000000000005_keypoints.json").people[0]
    present = np.isfinite(left[:, 0])
    np.testing.assert_allclose(got.left[present], left[present], rtol=1e-5)
    assert np.isnan(got.left[~present, :2]).all()
    assert np.isnan(got.right[:, :2]).all()


# ---------------------------------------------------------------------------- matching to a session
def test_matching_by_frame_index_reports_gaps_both_ways(tmp_path, make_session):
    session_dir = make_session(tmp_path / "session", frames=5)
    folder = tmp_path / "json"
    folder.mkdir()
    for number in (0, 1, 3, 4, 9):  # 2 missing, 9 is not a session frame
        openpose_file(folder, number, [person(hand_values(100 + number, 200), [])])
    result = read_openpose_folder(folder, session_dir, OpenPoseJsonConfig())
    assert result.frames_without_file == [2]
    assert [p.name for p in result.files_without_frame] == ["clip_000000000009_keypoints.json"]
    assert result.counts["files_matched"] == 4
    np.testing.assert_allclose(result.keypoints[3, 0, 0, 0], 103)
    assert not np.isfinite(result.keypoints[2, 0, :, 0]).any()

    loaded = load_keypoints(folder, session=session_dir)  # the store loader accepts the folder directly
    assert loaded.keypoints.shape == (5, 2, 21, 3)
    assert loaded.backend == "openpose-json"


# ---------------------------------------------------------------------------- issue 16: one bad file, one frame
def test_hostile_files_cost_their_frame_only(tmp_path):
    good = person(hand_values(100, 200), hand_values(300, 200))
    openpose_file(tmp_path, 0, [good])
    openpose_file(tmp_path, 1, [good.replace('"person_id":[-1]', '"person_id":[' + "9" * 400 + "]")])
    openpose_file(tmp_path, 2, [good.replace('"person_id":[-1]', '"person_id":[NaN]')])
    (tmp_path / "clip_000000000003_keypoints.json").write_text('{"people":' + "[" * 100000 + "]" * 100000 + "}")
    left = json.dumps(hand_values(100, 200))[1:-1]
    openpose_file(tmp_path, 4, [good.replace(numbers(hand_values(100, 200)), "9" * 400 + left[left.index(","):], 1)])
    openpose_file(tmp_path, 5, [good.replace(numbers(hand_values(100, 200)), "true" + left[left.index(","):], 1)])
    openpose_file(tmp_path, 6, [good.replace(numbers(hand_values(100, 200)), '"100"' + left[left.index(","):], 1)])
    openpose_file(tmp_path, 7, [good], version="9" * 400)
    (tmp_path / "clip_000000000008_keypoints.json").write_text('{"people":[{"hand_left_keypoints_2d":[' + "9" * 5000 + "]}]}")
    result = read_openpose_folder(tmp_path)
    k = result.keypoints
    assert list(result.positions) == list(range(9))
    # person_id of 400 digits or NaN is only an id: the hands are read.
    for position in (0, 1, 2, 7):
        assert np.isfinite(k[position, :, :, :2]).all(), position
    assert "nested too deeply" in result.reasons[3][0] and "clip_000000000003" in result.reasons[3][0]
    assert "too large" in result.reasons[4][0] and result.reasons[4][0].startswith("left:")
    assert np.isfinite(k[4, 1, :, :2]).all()  # the right hand of that file is fine
    for position in (5, 6):
        assert "not numbers" in result.reasons[position][0] and not np.isfinite(k[position, 0, :, :2]).any()
    assert "not valid JSON" in result.reasons[8][0]
    frame = read_openpose_json(tmp_path / "clip_000000000001_keypoints.json")
    assert frame.people[0].person_id is None
    assert read_openpose_json(tmp_path / "clip_000000000007_keypoints.json").version is None


def test_a_frame_number_beyond_int64_is_not_a_frame_number():
    assert frame_number("clip_" + "9" * 30 + "_keypoints.json") is None
    assert frame_number("clip_" + "0" * 30 + "42_keypoints.json") == 42


def test_reading_into_a_file_gives_the_in_memory_result(tmp_path, monkeypatch, caplog):
    """``process`` hands the reader its work spool: the keypoints go into a file a block of files
    at a time; a truncated and a corrupt file are still reported by file and frame and skipped."""
    from handtraj.tensorpipe.keypoints import openpose_json
    from handtraj.tensorpipe.process.spool import DiskRows, WorkSpool

    folder = tmp_path / "json"
    folder.mkdir()
    openpose_file(folder, 0, [person(hand_values(100, 200), hand_values(300, 200))])
    openpose_file(folder, 1, [])
    (folder / "clip_000000000002_keypoints.json").write_text('{"version":1.3,"people":[{', encoding="utf-8")
    openpose_file(folder, 3, [person(hand_values(100, 200)[:60], hand_values(300, 200))])
    (folder / "clip_000000000004_keypoints.json").write_bytes(b"\xff\xfe\x00garbage")
    openpose_file(folder, 5, [person(hand_values(120, 210), hand_values(320, 190))])

    def read(allocate=None):
        caplog.clear()
        result = read_openpose_folder(folder, allocate=allocate)
        return result, [r.getMessage() for r in caplog.records]

    one, one_log = read()
    monkeypatch.setattr(openpose_json, "_FILE_BLOCK", 2)
    work = WorkSpool(tmp_path / "work")
    on_disk, disk_log = read(work.allocator())
    assert isinstance(on_disk.keypoints, DiskRows)
    np.testing.assert_array_equal(on_disk.keypoints.numpy(), one.keypoints)
    assert on_disk.reasons == one.reasons and on_disk.counts == one.counts and disk_log == one_log
    assert "clip_000000000002_keypoints.json" in on_disk.reasons[2][0] and "not valid JSON" in on_disk.reasons[2][0]
    assert "clip_000000000004_keypoints.json" in on_disk.reasons[4][0]
    assert np.isfinite(on_disk.keypoints.numpy()[5, :, :, :2]).all()  # the run went on past them
    assert on_disk.counts["missing_by_reason"]["unreadable_file"] == 2
    work.discard()
    assert not (tmp_path / "work").exists()


def test_listing_sub_folders_keeps_the_path_order(tmp_path):
    """Files in sub-folders are listed in the order of sorted paths (part by part), as before."""
    from handtraj.tensorpipe.keypoints.openpose_json import list_openpose_files

    (tmp_path / "b").mkdir()
    openpose_file(tmp_path, 3, [], prefix="z")
    openpose_file(tmp_path / "b", 1, [], prefix="a")
    openpose_file(tmp_path, 2, [], prefix="a")
    files = list_openpose_files(tmp_path)
    assert list(files) == [2, 1, 3]  # a_..., b/a_..., z_... as sorted Paths
    assert files[1] == tmp_path / "b" / "a_000000000001_keypoints.json"
    assert list(list_openpose_files(tmp_path, recursive=False)) == [2, 3]
