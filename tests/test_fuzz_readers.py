"""Property-based fuzzing of every reader: each input is read, or refused with the reader's error.

A reader's documented error (the one its CLI turns into a one-line message) is the only exception
allowed; anything else (TypeError, OverflowError, RecursionError, csv.Error, tokenize.TokenError,
cv2.error, ...) is a bug that would end a run with a traceback.

The normal suite runs ``HANDTRAJ_FUZZ_EXAMPLES`` (default 100) examples per reader (a quarter
for the config YAML, whose reader parses the bundled defaults each time);
``scripts/fuzz_readers.sh`` runs the large campaign (e.g. 100,000 per reader). The suite draws
the same examples on every run (``derandomize``: a CI failure reproduces on any machine); the
campaign draws new ones each time (``HANDTRAJ_FUZZ_RANDOM=1``) and prints the failing input.
"""

from __future__ import annotations

import json
import math
import os
import string
import tempfile
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from handtraj.kernels.camera import PinholeCamera  # noqa: E402
from handtraj.tensorpipe.config import ConfigError, load_processing_config  # noqa: E402
from handtraj.tensorpipe.evaluate.tum import TumFormatError, read_tum  # noqa: E402
from handtraj.tensorpipe.evaluate.vicon import ViconFormatError, read_nexus_csv  # noqa: E402
from handtraj.tensorpipe.keypoints.openpose_json import OpenPoseJsonError, read_openpose_json  # noqa: E402
from handtraj.tensorpipe.keypoints.store import KeypointStoreError, load_keypoints  # noqa: E402
from handtraj.tensorpipe.session import (  # noqa: E402
    FrameError, Session, SessionError, SessionWriter, encode_npy,
)
from handtraj.tensorpipe.calibration import read_opencv_calibration  # noqa: E402

EXAMPLES = int(os.environ.get("HANDTRAJ_FUZZ_EXAMPLES", "100"))
FIXED = os.environ.get("HANDTRAJ_FUZZ_RANDOM", "0") != "1"
_HEALTH = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture]
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, suppress_health_check=_HEALTH, derandomize=FIXED)
#: the config reader parses the bundled defaults on every call (~0.1 s): a quarter of the examples
FUZZ_SLOW = settings(max_examples=max(1, EXAMPLES // 4), deadline=None, database=None, suppress_health_check=_HEALTH,
                     derandomize=FIXED)
VICON_FIXTURE = Path(__file__).parent / "evaluate" / "data" / "nexus_gaps.csv"
WORK = Path(tempfile.mkdtemp(prefix="handtraj-fuzz-"))

# ---------------------------------------------------------------------------- building blocks
#: numbers as files hold them, the awkward ones first
NUMBERS = st.one_of(
    st.integers(min_value=-10**30, max_value=10**30),
    st.sampled_from([0, 1, -1, 512, 424, True, False, 10**400, -10**400, 2**63, -2**63 - 1]),
    st.floats(allow_nan=True, allow_infinity=True),
)
SCALARS = st.one_of(st.none(), NUMBERS, st.text(max_size=12), st.sampled_from(["512", "no", "true", "1e999", "NaN"]))
JSON_VALUES = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=6),
                                                            st.dictionaries(st.text(max_size=8), inner, max_size=5)),
                           max_leaves=20)
TOKENS = st.sampled_from(["", ",", ";", "\n", "\r", "\r\n", "\x00", '"', "nan", "inf", "-inf", "1e999", "9" * 400,
                          "\ufeff", "\xff", "Frame", "Sub Frame", "Trajectories", "#", " ", "\t", "0", "-1", "1.5"])


def _mutate(data: bytes, draw) -> bytes:
    """A few edits of a valid file: cut, insert, delete or overwrite bytes."""
    for _ in range(draw(st.integers(0, 4))):
        if not data:
            break
        kind = draw(st.sampled_from(["cut", "insert", "delete", "replace"]))
        at = draw(st.integers(0, len(data)))
        piece = draw(st.one_of(st.binary(max_size=8), TOKENS.map(lambda t: t.encode("utf-8"))))
        if kind == "cut":
            data = data[:at]
        elif kind == "insert":
            data = data[:at] + piece + data[at:]
        elif kind == "delete":
            data = data[:at] + data[at + draw(st.integers(1, 16)):]
        else:
            data = data[:at] + piece + data[at + len(piece):]
    return data


def _write(name: str, data: bytes) -> Path:
    path = WORK / name
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------------------- OpenPose JSON
def _openpose_document(draw) -> bytes:
    hand = draw(st.one_of(
        st.lists(NUMBERS, min_size=63, max_size=63),
        st.lists(st.floats(0, 600), min_size=63, max_size=63),
        JSON_VALUES,
    ))
    person = {"person_id": draw(st.one_of(st.lists(NUMBERS, max_size=2), JSON_VALUES)),
              "hand_left_keypoints_2d": hand, "hand_right_keypoints_2d": draw(JSON_VALUES)}
    doc = draw(st.one_of(st.just({"version": 1.3, "people": [person]}),
                         st.fixed_dictionaries({"version": JSON_VALUES, "people": st.lists(JSON_VALUES, max_size=3)}),
                         JSON_VALUES))
    text = json.dumps(doc, allow_nan=True).encode("utf-8")
    if draw(st.integers(0, 9)) == 0:  # arrays nested deeper than the JSON parser recurses
        text = b'{"people":' + b"[" * 5000 + b"]" * 5000 + b"}"
    return _mutate(text, draw)


@FUZZ
@given(st.data())
def test_fuzz_openpose_json(data):
    path = _write("fuzz_000001_keypoints.json", _openpose_document(data.draw))
    try:
        read_openpose_json(path)
    except OpenPoseJsonError:
        pass


# ---------------------------------------------------------------------------- Vicon Nexus CSV
@FUZZ
@given(st.data(), st.booleans())
def test_fuzz_vicon_csv(data, strict):
    text = VICON_FIXTURE.read_bytes()
    if data.draw(st.booleans()):
        lines = text.split(b"\r\n")
        for _ in range(data.draw(st.integers(1, 4))):
            row = data.draw(st.integers(0, len(lines) - 1))
            cells = lines[row].split(b",")
            cell = data.draw(st.integers(0, len(cells) - 1))
            cells[cell] = data.draw(TOKENS).encode("utf-8")
            lines[row] = b",".join(cells)
        text = b"\r\n".join(lines)
    path = _write("fuzz.csv", _mutate(text, data.draw))
    try:
        read_nexus_csv(path, strict=strict)
    except ViconFormatError:
        pass


# ---------------------------------------------------------------------------- TUM
@FUZZ
@given(st.data())
def test_fuzz_tum(data):
    rows = data.draw(st.lists(st.lists(st.one_of(NUMBERS.map(str), TOKENS), min_size=0, max_size=9), max_size=6))
    separator = data.draw(st.sampled_from([" ", ",", ";", "\t"]))
    header = data.draw(st.sampled_from(["", "# t x y z qx qy qz qw\n", "t,x,y,z\n", "t x y z qx qy qz qw\n"]))
    text = header + "\n".join(separator.join(r) for r in rows) + "\n"
    path = _write("fuzz_tum.txt", _mutate(text.encode("utf-8", errors="surrogatepass"), data.draw))
    try:
        read_tum(path)
    except TumFormatError:
        pass


# ---------------------------------------------------------------------------- session manifest and index
CAMERA = PinholeCamera(fx=60.0, fy=60.0, cx=7.5, cy=5.5, width=16, height=12)


def _template_session() -> Path:
    folder = WORK / "template_session"
    if not folder.is_dir():
        with SessionWriter(folder, CAMERA, nominal_rate_hz=30, frames_per_folder=2) as writer:
            for k in range(3):
                writer.write_frame(np.full((12, 16, 3), 40 * k, np.uint8), np.full((12, 16), 800 + k, np.uint16), k / 30)
    return folder


MANIFEST_KEYS = ["format_version", "camera", "depth_unit", "nominal_rate_hz", "frame_count", "ended_cleanly",
                 "counters", "start_time", "extra", "device", "frames_per_folder", "streams", "end_time"]
CAMERA_KEYS = ["fx", "fy", "cx", "cy", "width", "height", "distortion"]


@FUZZ
@given(st.data())
def test_fuzz_session_manifest_and_index(data):
    import shutil

    folder = WORK / "fuzz_session"
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(_template_session(), folder, symlinks=True)
    manifest = json.loads((folder / "session.json").read_text())
    for _ in range(data.draw(st.integers(0, 3))):
        key = data.draw(st.sampled_from(MANIFEST_KEYS + ["camera." + k for k in CAMERA_KEYS]))
        value = data.draw(JSON_VALUES)
        if key.startswith("camera."):
            if isinstance(manifest.get("camera"), dict):
                manifest["camera"][key.split(".", 1)[1]] = value
        else:
            manifest[key] = value
    text = json.dumps(manifest, allow_nan=True).encode("utf-8")
    if data.draw(st.integers(0, 4)) == 0:
        text = _mutate(text, data.draw)
    (folder / "session.json").write_bytes(text)
    index = (folder / "frames.csv").read_bytes()
    if data.draw(st.booleans()):
        lines = index.split(b"\n")
        row = data.draw(st.integers(0, len(lines) - 1))
        cells = lines[row].split(b",")
        cell = data.draw(st.integers(0, len(cells) - 1))
        cells[cell] = data.draw(st.one_of(TOKENS, st.sampled_from(["../x.npy", "/etc/passwd", "frames", "."])).map(
            lambda t: t.encode("utf-8")))
        lines[row] = b",".join(cells)
        index = b"\n".join(lines)
    (folder / "frames.csv").write_bytes(_mutate(index, data.draw))
    npy = folder / "frames" / "000000" / "000001.npy"
    if data.draw(st.booleans()):
        npy.write_bytes(_mutate(encode_npy(np.full((12, 16), 801, np.uint16)), data.draw))
    try:
        session = Session.open(folder)
    except SessionError:
        return
    for position in range(len(session)):
        for read in (session.rgb, session.depth):
            try:
                read(position)
            except FrameError:
                pass
    session.depth_windows(np.arange(len(session)), np.full((len(session), 1, 2), 3.0), 3)


# ---------------------------------------------------------------------------- keypoint store
@FUZZ
@given(st.data())
def test_fuzz_keypoint_store(data):
    import io

    frames = data.draw(st.integers(0, 4))
    keypoints = data.draw(st.sampled_from([
        np.zeros((frames, 2, 21, 3), np.float32), np.zeros((frames, 21, 3)), np.array(["a"] * frames),
        np.full((frames, 2, 21, 3), np.nan), np.zeros((frames, 2, 21, 3), np.complex64)]))
    positions = data.draw(st.sampled_from([np.arange(frames), np.zeros(frames, np.int64), -np.arange(frames),
                                           np.arange(frames, dtype=np.float64), np.arange(frames + 1)]))
    arrays = {"keypoints": keypoints, "positions": positions}
    for name in data.draw(st.sets(st.sampled_from(["keypoints", "positions"]), max_size=1)):
        del arrays[name]
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    _write("fuzz.npz", _mutate(buffer.getvalue(), data.draw) if data.draw(st.booleans()) else buffer.getvalue())
    meta = data.draw(st.one_of(JSON_VALUES, st.fixed_dictionaries(
        {"backend": JSON_VALUES, "reasons": JSON_VALUES, "settings": JSON_VALUES, "counts": JSON_VALUES})))
    _write("fuzz.json", _mutate(json.dumps(meta, allow_nan=True).encode("utf-8"), data.draw))
    try:
        load_keypoints(WORK / "fuzz.npz")
    except KeypointStoreError:
        pass


# ---------------------------------------------------------------------------- config YAML
CONFIG_KEYS = ["depth", "hand", "itp", "trajectory", "resample", "filter", "upsample", "output", "itp.mode",
               "filter.cutoff_hz", "filter.order", "resample.rate_hz", "upsample.rate_hz", "depth.window_px",
               "output.camera_to_target", "hand.bone_lengths_m", "filter.zero_phase", "unknown", "1"]


@FUZZ_SLOW
@given(st.data())
def test_fuzz_config_yaml(data):
    import yaml

    doc: dict = {}
    for _ in range(data.draw(st.integers(0, 4))):
        key = data.draw(st.sampled_from(CONFIG_KEYS))
        value = data.draw(JSON_VALUES)
        if "." in key:
            section, name = key.split(".")
            doc.setdefault(section, {})
            if isinstance(doc[section], dict):
                doc[section][name] = value
        else:
            doc[key] = value
    try:
        text = yaml.safe_dump(doc, allow_unicode=True).encode("utf-8", errors="surrogatepass")
    except (yaml.YAMLError, UnicodeEncodeError):
        text = b"{}"
    tail = data.draw(st.sampled_from([b"", b"\n!!python/object:os.system {}\n", b"\n" + b"[" * 1200, b"\n\xff\xfe",
                                      b"\nfilter: {cutoff_hz: .inf}\n", b"\n? [1, 2]\n: 3\n"]))
    path = _write("fuzz.yaml", _mutate(text + tail, data.draw))
    try:
        load_processing_config(path)
    except ConfigError:
        pass


# ---------------------------------------------------------------------------- camera calibration YAML
@FUZZ
@given(st.data())
def test_fuzz_camera_yaml(data):
    numbers = data.draw(st.lists(NUMBERS.map(str), min_size=0, max_size=10))
    text = ("%YAML:1.0\n---\ncameraMatrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ "
            + ", ".join(numbers) + " ]\ndistortionCoefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
            "   data: [ 0., 0., 0., 0., 0. ]\n")
    path = _write("fuzz_calib.yaml", _mutate(text.encode("utf-8"), data.draw))
    try:
        read_opencv_calibration(path)
    except ValueError:
        pass


def test_fuzz_examples_is_a_count():
    assert EXAMPLES >= 1 and math.isfinite(EXAMPLES)
    assert set(string.digits) >= set(os.environ.get("HANDTRAJ_FUZZ_EXAMPLES", "1"))
