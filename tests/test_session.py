"""Session format: writer, reader, crash tolerance, depth windows against a plain reference."""

from __future__ import annotations

import json
import os
import threading

import numpy as np
import pytest
import torch

from handtraj.kernels.camera import PinholeCamera
from handtraj.tensorpipe import session as session_module
from handtraj.tensorpipe.session import (
    FrameError, Session, SessionError, SessionExistsError, SessionWriter,
)

CAMERA = PinholeCamera(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48)


def frame_arrays(k: int, unit: str = "uint16_mm") -> tuple[np.ndarray, np.ndarray]:
    # Smooth content: JPG keeps it within a few grey levels.
    ramp = np.arange(64)[None, :, None] * 2 + np.arange(48)[:, None, None] + np.array([0, 40, 80]) + 3 * k
    rgb = (ramp % 256).astype(np.uint8)
    depth_mm = (500 + 10 * k + np.arange(64)[None, :] + 100 * np.arange(48)[:, None]).astype(np.uint16)
    depth_mm[:, :2] = 0
    if unit == "uint16_mm":
        return rgb, depth_mm
    return rgb, depth_mm.astype(np.float32) / 1000


def make_session(path, n=7, unit="uint16_mm", frames_per_folder=3, rate=30.0):
    with SessionWriter(path, CAMERA, nominal_rate_hz=rate, depth_unit=unit, frames_per_folder=frames_per_folder,
                       device={"model": "test", "serial": "1"}, extra={"note": "x"}) as writer:
        for k in range(n):
            rgb, depth = frame_arrays(k, unit)
            assert writer.write_frame(rgb, depth, 10.0 + k / rate) == k
    return path


@pytest.mark.parametrize("unit", ["uint16_mm", "float32_m"])
def test_round_trip(tmp_path, unit):
    path = make_session(tmp_path / "s", unit=unit)
    session = Session.open(path)
    assert len(session) == 7
    np.testing.assert_array_equal(session.frame_indices, np.arange(7))
    np.testing.assert_allclose(session.timestamps, 10.0 + np.arange(7) / 30.0)
    assert session.camera == CAMERA and session.nominal_rate_hz == 30.0
    manifest = json.loads((path / "session.json").read_text())
    assert manifest["ended_cleanly"] and manifest["frame_count"] == 7 and manifest["depth_unit"] == unit
    assert manifest["counters"] == {"offered": 7, "written": 7, "dropped": 0}
    assert manifest["device"] == {"model": "test", "serial": "1"} and manifest["extra"] == {"note": "x"}
    assert manifest["software_version"] and manifest["start_time"].endswith("+00:00")
    # Folders of at most frames_per_folder frames, the thesis layout.
    assert sorted(p.name for p in (path / "frames").iterdir()) == ["000000", "000003", "000006"]
    assert (path / "frames" / "000003" / "000004.npy").is_file()
    rgb, depth_mm = frame_arrays(4, "uint16_mm")
    depth = session.depth(4)
    assert depth.dtype == np.float32 and depth.shape == (48, 64)
    np.testing.assert_allclose(depth, depth_mm / 1000, atol=1e-6)
    assert np.all(depth[:, :2] == 0)
    # JPG is lossy: close, not equal.
    assert np.abs(session.rgb(4).astype(int) - rgb).mean() < 3
    batch = session.depth_batch([4, 0])
    assert batch.shape == (2, 48, 64) and batch.dtype == torch.float32
    np.testing.assert_allclose(batch[0].numpy(), depth)
    frames = list(session)
    assert [f.index for f in frames] == list(range(7)) and frames[4].timestamp_s == session.timestamps[4]


def test_float_depth_invalid_values_become_zero(tmp_path):
    with SessionWriter(tmp_path / "s", CAMERA, nominal_rate_hz=30, depth_unit="float32_m") as writer:
        rgb, depth = frame_arrays(0, "float32_m")
        depth[0, 5], depth[0, 6], depth[0, 7] = np.nan, np.inf, -1.0
        writer.write_frame(rgb, depth, 0.0)
    out = Session.open(tmp_path / "s").depth(0)
    assert list(out[0, 5:8]) == [0, 0, 0] and np.isfinite(out).all()


def test_never_overwrites(tmp_path):
    path = make_session(tmp_path / "s")
    before = (path / "frames.csv").read_bytes()
    with pytest.raises(SessionExistsError, match="refusing to overwrite"):
        SessionWriter(path, CAMERA, nominal_rate_hz=30)
    assert (path / "frames.csv").read_bytes() == before
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("user data")
    with pytest.raises(SessionExistsError, match="not empty"):
        SessionWriter(tmp_path / "other", CAMERA, nominal_rate_hz=30)
    (tmp_path / "file").write_text("x")
    with pytest.raises(SessionExistsError):
        SessionWriter(tmp_path / "file", CAMERA, nominal_rate_hz=30)
    SessionWriter(tmp_path / "empty_ok", CAMERA, nominal_rate_hz=30).close()


def test_unwritable_folder(tmp_path):
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(SessionError, match="cannot create the session folder"):
        SessionWriter(tmp_path / "a_file" / "s", CAMERA, nominal_rate_hz=30)


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_read_only_parent(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(SessionError):
            SessionWriter(locked / "s", CAMERA, nominal_rate_hz=30)
    finally:
        locked.chmod(0o700)


def test_resume_writes_a_new_part(tmp_path):
    path = make_session(tmp_path / "s", n=4)
    with SessionWriter(path, CAMERA, nominal_rate_hz=30, resume=True) as writer:
        for k in range(3):
            writer.write_frame(*frame_arrays(k), 0.5 + k / 30)  # device clock restarted
    assert (path / "parts" / "001" / "session.json").is_file()
    session = Session.open(path)
    assert len(session) == 7 and len(session.parts) == 2
    np.testing.assert_array_equal(session.frame_indices, np.arange(7))
    assert np.all(np.diff(session.timestamps) > 0)  # shifted onto the first part's clock
    np.testing.assert_allclose(np.diff(session.timestamps[4:]), 1 / 30)
    np.testing.assert_allclose(session.depth(5), frame_arrays(1)[1] / 1000, atol=1e-6)
    with pytest.raises(SessionError, match="different camera"):
        SessionWriter(path, PinholeCamera.thesis_kinect_v2(), nominal_rate_hz=30, resume=True)


def test_cut_off_recording_reads_up_to_last_complete_frame(tmp_path):
    # What SIGKILL leaves: stale manifest, a torn last row, an orphan temporary file.
    writer = SessionWriter(tmp_path / "s", CAMERA, nominal_rate_hz=30, manifest_every_s=1e9)
    for k in range(5):
        writer.write_frame(*frame_arrays(k), k / 30)
    path = writer.path
    with open(path / "frames.csv", "a") as fh:
        fh.write("5,0.1666,frames/000000/0000")  # no newline: cut off mid-append
    (path / "frames" / "000000" / ".000005.jpg.tmp").write_bytes(b"\xff\xd8 partial")
    manifest = json.loads((path / "session.json").read_text())
    assert manifest["ended_cleanly"] is False and manifest["frame_count"] == 0  # stale
    session = Session.open(path)
    assert len(session) == 5
    assert any("last line incomplete" in p for p in session.problems)
    session.rgb(4), session.depth(4)


def test_malformed_rows_are_skipped_and_reported(tmp_path):
    path = make_session(tmp_path / "s", n=4)
    lines = (path / "frames.csv").read_text().splitlines()
    lines[2] = "1,not-a-number,frames/000000/000001.jpg,frames/000000/000001.npy"
    lines.append(lines[3])  # duplicate index 2
    (path / "frames.csv").write_text("\n".join(lines) + "\n")
    session = Session.open(path)
    np.testing.assert_array_equal(session.frame_indices, [0, 2, 3])
    assert any(":3: malformed row" in p for p in session.problems)
    assert any("listed twice" in p for p in session.problems)


def test_rows_out_of_order_are_sorted(tmp_path):
    path = make_session(tmp_path / "s", n=4)
    lines = (path / "frames.csv").read_text().splitlines()
    (path / "frames.csv").write_text("\n".join([lines[0], lines[3], lines[1], lines[4], lines[2]]) + "\n")
    session = Session.open(path)
    np.testing.assert_array_equal(session.frame_indices, [0, 1, 2, 3])
    np.testing.assert_allclose(session.depth(3), frame_arrays(3)[1] / 1000, atol=1e-6)


@pytest.mark.parametrize("damage", ["missing", "not_json", "no_camera", "bad_version"])
def test_bad_manifest_names_the_file(tmp_path, damage):
    path = make_session(tmp_path / "s", n=1)
    manifest = path / "session.json"
    if damage == "missing":
        manifest.unlink()
    elif damage == "not_json":
        manifest.write_text("{ truncated")
    else:
        data = json.loads(manifest.read_text())
        if damage == "no_camera":
            del data["camera"]
        else:
            data["format_version"] = 99
        manifest.write_text(json.dumps(data))
    with pytest.raises(SessionError, match="session.json"):
        Session.open(path)


def test_frame_errors_name_frame_and_file(tmp_path):
    path = make_session(tmp_path / "s", n=4)
    session = Session.open(path)
    (path / "frames/000000/000001.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    data = (path / "frames/000000/000002.npy").read_bytes()
    (path / "frames/000000/000002.npy").write_bytes(data[: len(data) // 2])
    (path / "frames/000003/000003.npy").unlink()
    with pytest.raises(FrameError, match=r"frame 1: .*000001\.jpg: not a decodable image") as info:
        session.rgb(1)
    assert info.value.frame == 1 and info.value.file.name == "000001.jpg"
    with pytest.raises(FrameError, match=r"frame 2: .*000002\.npy: not a readable \.npy"):
        session.depth(2)
    with pytest.raises(FrameError, match=r"frame 3: .*000003\.npy: file missing"):
        session.depth(3)
    with pytest.raises(FrameError):
        session.depth_batch([0, 3])
    with pytest.raises(IndexError):
        session.rgb(4)


def test_write_frame_validates(tmp_path):
    with SessionWriter(tmp_path / "s", CAMERA, nominal_rate_hz=30) as writer:
        rgb, depth = frame_arrays(0)
        with pytest.raises(ValueError, match=r"rgb must be \(48, 64, 3\) uint8"):
            writer.write_frame(rgb[:10], depth, 0.0)
        with pytest.raises(ValueError, match="depth must be"):
            writer.write_frame(rgb, depth.astype(np.float32), 0.0)
        with pytest.raises(ValueError, match="timestamp"):
            writer.write_frame(rgb, depth, float("nan"))


def test_parallel_writers(tmp_path):
    writer = SessionWriter(tmp_path / "s", CAMERA, nominal_rate_hz=30)

    def work(k):
        index = writer.reserve_index()
        writer.write_frame(*frame_arrays(index), index / 30, index=index)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    writer.close()
    session = Session.open(tmp_path / "s")
    np.testing.assert_array_equal(session.frame_indices, np.arange(12))
    for k in (0, 7, 11):
        np.testing.assert_allclose(session.depth(k), frame_arrays(k)[1] / 1000, atol=1e-6)


# ---------------------------------------------------------------------------- depth windows
def windows_reference(depth_maps: list[np.ndarray], uv: np.ndarray, size: int) -> np.ndarray:
    """Plain loops: pixel by pixel, 0 outside the image and for NaN pixels."""
    batch, keypoints = uv.shape[:2]
    out = np.zeros((batch, keypoints, size, size), np.float32)
    for b in range(batch):
        height, width = depth_maps[b].shape
        for k in range(keypoints):
            u, v = uv[b, k]
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            for i in range(size):
                for j in range(size):
                    row = int(np.rint(v)) - size // 2 + i
                    col = int(np.rint(u)) - size // 2 + j
                    if 0 <= row < height and 0 <= col < width:
                        out[b, k, i, j] = depth_maps[b][row, col]
    return out


@pytest.mark.parametrize("size", [1, 4, 7])
@pytest.mark.parametrize("unit", ["uint16_mm", "float32_m"])
def test_depth_windows_match_reference(tmp_path, device, dtype, size, unit):
    session = Session.open(make_session(tmp_path / "s", n=5, unit=unit))
    rng = np.random.default_rng(3)
    positions = np.array([4, 0, 2, 4])
    uv = rng.uniform(-6, 70, (4, 21, 2))
    uv[1, 3] = np.nan
    uv[2, 0] = (0.0, 0.0)
    uv[2, 1] = (63.0, 47.0)
    windows, ok = session.depth_windows(positions, torch.tensor(uv, dtype=dtype, device=device), size)
    assert windows.shape == (4, 21, size, size) and windows.dtype == torch.float32
    assert windows.device.type == torch.device(device).type and ok.all()
    expected = windows_reference([session.depth(int(p)) for p in positions], uv, size)
    np.testing.assert_allclose(windows.cpu().numpy(), expected, atol=1e-6)


def test_depth_windows_read_only_the_rows_of_the_windows(tmp_path, monkeypatch):
    path = make_session(tmp_path / "s", n=3)
    session = Session.open(path)
    reads = []
    real_pread = os.pread

    def spy(fd, count, offset):
        reads.append(count)
        return real_pread(fd, count, offset)

    monkeypatch.setattr(session_module.os, "pread", spy)
    (path / "frames/000000/000001.npy").unlink()
    uv = np.full((3, 2, 2), 10.0)
    uv[:, 1] = (20.0, 12.0)  # windows over rows 9..13 (size 3 around rows 10 and 12)
    windows, ok = session.depth_windows([0, 1, 2], uv, 3)
    assert ok.tolist() == [True, False, True]  # the missing file is refused, the others read
    data_reads = [count for count in reads if count != session_module._NPY_PREFIX]
    assert data_reads == [5 * 64 * 2, 5 * 64 * 2]  # rows 9..13 of a 64-wide uint16 frame, not the whole frame
    expected = windows_reference([session.depth(p) for p in (0, 2)], uv[[0, 2]], 3)
    np.testing.assert_allclose(windows[[0, 2]].numpy(), expected, atol=1e-6)
    assert torch.all(windows[1] == 0)


@pytest.mark.parametrize("damage", ["fortran", "truncated", "wrong_shape", "long_header"])
def test_depth_windows_other_npy_layouts(tmp_path, damage):
    """Files the row reader does not take itself: read the slow way (Fortran order, long header) or
    refused for that frame alone with the message depth() gives."""
    path = make_session(tmp_path / "s", n=3)
    npy = path / "frames/000000/000001.npy"
    depth = np.load(npy)
    if damage == "fortran":
        np.save(npy, np.asfortranarray(depth))
    elif damage == "truncated":
        npy.write_bytes(npy.read_bytes()[:-100])
    elif damage == "wrong_shape":
        np.save(npy, depth[:-1])
    else:
        # a valid v1.0 header padded past the first bytes the row reader looks at (numpy allows any padding)
        text = repr({"descr": depth.dtype.str, "fortran_order": False, "shape": depth.shape}).encode()
        text = text.ljust(1024 - 10 - 1) + b"\n"
        npy.write_bytes(b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text + depth.tobytes())
        np.testing.assert_array_equal(np.load(npy), depth)
    session = Session.open(path)
    uv = np.full((3, 1, 2), 10.0)
    windows, ok = session.depth_windows([0, 1, 2], uv, 3)
    if damage in ("fortran", "long_header"):
        assert ok.all()
        np.testing.assert_allclose(windows[1].numpy(), windows_reference([depth / 1000.0], uv[:1], 3)[0], atol=1e-6)
    else:
        assert ok.tolist() == [True, False, True]
        with pytest.raises(FrameError, match="frame 1: "):
            session.depth(1)


def test_depth_windows_shape_errors(tmp_path):
    session = Session.open(make_session(tmp_path / "s", n=2))
    with pytest.raises(ValueError, match=r"uv must have shape \(B=2, K, 2\)"):
        session.depth_windows([0, 1], np.zeros((2, 3)), 3)


def test_index_write_failure_stops_appending(tmp_path):
    writer = SessionWriter(tmp_path / "s", CAMERA, nominal_rate_hz=30)
    writer.write_frame(*frame_arrays(0), 0.0)
    real_csv = writer._csv

    class FullDisk:
        def write(self, text):
            real_csv.write(text[:5])  # a torn row, as a full disk leaves it
            real_csv.flush()
            raise OSError(28, "No space left on device")

        def flush(self):
            pass

        def close(self):
            real_csv.close()

    writer._csv = FullDisk()
    with pytest.raises(OSError, match="No space left"):
        writer.write_frame(*frame_arrays(1), 1 / 30)
    with pytest.raises(OSError, match="not appending after an earlier failure"):
        writer.write_frame(*frame_arrays(2), 2 / 30)
    writer.close(clean=False)
    session = Session.open(tmp_path / "s")
    assert len(session) == 1 and session.manifest["ended_cleanly"] is False


# ---------------------------------------------------------------------------- confinement (issue 16)
def _rewrite_row(path, row, column, value):
    """Replace ``column`` of data row ``row`` (0-based) in frames.csv."""
    lines = (path / "frames.csv").read_text().split("\n")
    header = lines[0].split(",")
    fields = lines[1 + row].split(",")
    fields[header.index(column)] = value
    lines[1 + row] = ",".join(fields)
    (path / "frames.csv").write_text("\n".join(lines))


@pytest.mark.parametrize("stream", ["rgb", "depth"])
def test_paths_outside_the_session_are_refused_with_one_message(tmp_path, stream):
    outside = tmp_path / "X"
    outside.mkdir()
    secret = outside / ("secret.jpg" if stream == "rgb" else "secret.npy")
    rgb, depth = frame_arrays(0)
    secret.write_bytes(session_module.encode_jpg(rgb) if stream == "rgb" else session_module.encode_npy(depth))
    path = make_session(tmp_path / "s", n=5)
    targets = {1: f"../X/{secret.name}", 2: f"../X/absent{secret.suffix}", 3: str(secret), 4: f"/nonexistent/absent{secret.suffix}"}
    for row, target in targets.items():
        _rewrite_row(path, row, stream, target)
    session = Session.open(path)
    reasons = {}
    for row in targets:
        with pytest.raises(FrameError) as info:
            session.rgb(row) if stream == "rgb" else session.depth(row)
        assert info.value.file == path / "frames.csv" and f"row {row + 2}:" in str(info.value)
        reasons[row] = info.value.why.split(" ", 3)[-1]  # after "row N: <stream> path"
    # The wording does not depend on whether the target exists (no existence oracle).
    assert len({why.split("' ", 1)[1] for why in reasons.values()}) == 1
    # The rows inside the session still read.
    assert session.depth(0).shape == (48, 64)


def test_symlink_leaving_the_session_is_refused(tmp_path):
    outside = tmp_path / "X"
    outside.mkdir()
    rgb, depth = frame_arrays(0)
    (outside / "secret.npy").write_bytes(session_module.encode_npy(depth))
    path = make_session(tmp_path / "s", n=3)
    existing = path / "frames/000000/000001.npy"
    existing.unlink()
    existing.symlink_to(outside / "secret.npy")
    dangling = path / "frames/000000/000002.npy"
    dangling.unlink()
    dangling.symlink_to(outside / "absent.npy")
    session = Session.open(path)
    messages = []
    for position in (1, 2):
        with pytest.raises(FrameError, match="resolves outside the session folder") as info:
            session.depth(position)
        messages.append(info.value.why.split("' ", 1)[1])
    assert messages[0] == messages[1]
    # A symlink that stays inside is followed.
    inside = path / "frames/000000/000000.npy"
    moved = path / "frames/000000/moved.npy"
    inside.rename(moved)
    inside.symlink_to(moved)
    assert Session.open(path).depth(0).shape == (48, 64)
    # depth_windows (the process path) skips the refused frame instead of reading it.
    _, ok = session.depth_windows([0, 1], np.full((2, 1, 2), 10.0), 3)
    assert ok.tolist() == [True, False]


def test_a_part_symlinked_outside_is_refused(tmp_path):
    path = make_session(tmp_path / "s", n=3)
    other = make_session(tmp_path / "other", n=2)
    (path / "parts").mkdir()
    (path / "parts" / "001").symlink_to(other, target_is_directory=True)
    session = Session.open(path)
    assert len(session) == 3 and any("part refused" in p for p in session.problems)


def test_non_regular_files_are_refused_without_blocking(tmp_path):
    import signal

    signal.alarm(60)  # a reader that opened the FIFO would block here forever
    path = make_session(tmp_path / "s", n=3)
    fifo = path / "frames/000000/000001.jpg"
    fifo.unlink()
    os.mkfifo(fifo)
    folder = path / "frames/000000/000002.npy"
    folder.unlink()
    folder.mkdir()
    session = Session.open(path)
    with pytest.raises(FrameError, match="not a regular file"):
        session.rgb(1)
    with pytest.raises(FrameError, match="not a regular file"):
        session.depth(2)
    # A FIFO in place of the manifest or the index is refused, not waited on.
    manifest = path / "session.json"
    manifest.unlink()
    os.mkfifo(manifest)
    with pytest.raises(SessionError, match="not a regular file"):
        Session.open(path)
    signal.alarm(0)


# ---------------------------------------------------------------------------- one bad file, one frame
def test_damaged_npy_header_costs_one_frame(tmp_path):
    path = make_session(tmp_path / "s", n=3)
    npy = path / "frames/000000/000001.npy"
    data = npy.read_bytes()
    header_end = data.index(b"\n") + 1
    # An unclosed bracket in the header dict: numpy's header parser raises tokenize.TokenError.
    header = b"{'descr': '<u2', 'fortran_order': False, 'shape': (48, 64"
    npy.write_bytes(data[:10] + header.ljust(header_end - 11) + b"\n" + data[header_end:])
    import tokenize

    with pytest.raises(tokenize.TokenError):  # what numpy itself raises: the class this guards against
        np.load(npy, mmap_mode="r")
    session = Session.open(path)
    with pytest.raises(FrameError, match="not a readable .npy"):
        session.depth(1)
    _, ok = session.depth_windows([0, 1, 2], np.full((3, 1, 2), 10.0), 3)
    assert ok.tolist() == [True, False, True]


def test_npy_header_declaring_a_huge_array_is_refused_cheaply(tmp_path):
    path = make_session(tmp_path / "s", n=2)
    npy = path / "frames/000000/000001.npy"
    import io

    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {"descr": "<u2", "fortran_order": False, "shape": (10**6, 10**6)})
    npy.write_bytes(buffer.getvalue() + b"\0" * 64)
    with pytest.raises(FrameError, match="not a readable .npy"):
        Session.open(path).depth(1)


def test_carriage_return_inside_a_row_costs_that_row(tmp_path):
    path = make_session(tmp_path / "s", n=4)
    _rewrite_row(path, 2, "rgb", "frames/000000/0000\r02.jpg")
    session = Session.open(path)
    assert len(session) == 3 and list(session.frame_indices) == [0, 1, 3]
    assert any("frames.csv:4: malformed row" in p for p in session.problems)


def test_crlf_line_endings_still_read(tmp_path):
    path = make_session(tmp_path / "s", n=3)
    index = path / "frames.csv"
    index.write_bytes(index.read_bytes().replace(b"\n", b"\r\n"))
    session = Session.open(path)
    assert len(session) == 3 and session.depth(2).shape == (48, 64)


def test_manifest_not_utf8_names_the_file(tmp_path):
    path = make_session(tmp_path / "s", n=2)
    manifest = path / "session.json"
    manifest.write_bytes(manifest.read_bytes().replace(b'"test"', b'"t\xe9st"'))
    with pytest.raises(SessionError, match=r"session\.json: not UTF-8"):
        Session.open(path)


@pytest.mark.parametrize("key, value, match", [
    ("ended_cleanly", "no", "ended_cleanly must be true or false"),
    ("frame_count", "2", "frame_count must be a non-negative integer"),
    ("frame_count", True, "frame_count must be a non-negative integer"),
    ("nominal_rate_hz", "30", "nominal_rate_hz must be a number"),
    ("nominal_rate_hz", True, "nominal_rate_hz must be a number"),
    ("nominal_rate_hz", 1e300, "nominal_rate_hz must be a number"),
    ("format_version", True, "format_version True is not supported"),
    ("depth_unit", ["uint16_mm"], "depth_unit"),
    ("counters", {"written": "2"}, "counters must be"),
    ("start_time", 5, "start_time must be text"),
    ("streams", ["depth2"], "streams must be"),
    ("camera", "512", "camera must be an object"),
])
def test_manifest_values_of_the_wrong_type_are_refused(tmp_path, key, value, match):
    path = make_session(tmp_path / "s", n=2)
    manifest = json.loads((path / "session.json").read_text())
    manifest[key] = value
    (path / "session.json").write_text(json.dumps(manifest))
    with pytest.raises(SessionError, match=match):
        Session.open(path)


@pytest.mark.parametrize("key, value", [
    ("fx", 1e-6), ("fx", 1e9), ("fy", 1e9), ("cx", 1e9), ("cy", -1e9), ("cx", True), ("fx", "364.26"),
    ("width", "512"), ("width", 512.5), ("height", True), ("width", 10**7),
])
def test_camera_values_out_of_range_or_of_the_wrong_type_are_refused(tmp_path, key, value):
    path = make_session(tmp_path / "s", n=2)
    manifest = json.loads((path / "session.json").read_text())
    manifest["camera"][key] = value
    (path / "session.json").write_text(json.dumps(manifest))
    with pytest.raises(SessionError, match=rf"session\.json: camera: .*{key}"):
        Session.open(path)
