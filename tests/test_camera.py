"""Camera model: round trips, OpenCV as the reference, the real Kinect v2 calibrations, the
project's y-down convention, and the thesis' 512-row deprojection."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from handtraj.kernels.camera import PinholeCamera, deproject, pixel_rays, project, thesis_pixel_to_meter
from handtraj.tensorpipe.calibration import read_opencv_calibration

THESIS = PinholeCamera.thesis_kinect_v2()


def calibration_files(shared_data):
    files = sorted((shared_data / "kinect2-calibrations").glob("*/calib_ir.yaml"))
    assert files, "no calib_ir.yaml in the shared data"
    return files


def points_in_view(rng, camera, count, margin=0.15):
    """Points whose pixels lie inside the image (away from the border by ``margin``), 0.5-4.5 m."""
    u = rng.uniform(margin * camera.width, (1 - margin) * camera.width, count)
    v = rng.uniform(margin * camera.height, (1 - margin) * camera.height, count)
    z = rng.uniform(0.5, 4.5, count)
    return np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], -1)


def opencv_file_values(path):
    """``cameraMatrix`` and ``distortionCoefficients`` read from the text itself (not through cv2)."""
    text = path.read_text()
    values = {}
    for name in ("cameraMatrix", "distortionCoefficients"):
        block = re.search(name + r":.*?data:\s*\[(.*?)\]", text, re.S).group(1)
        values[name] = [float(x) for x in block.replace("\n", " ").split(",")]
    return values


# ---------------------------------------------------------------------------- round trips
def test_round_trip_without_distortion(dtype, device, tol):
    rng = np.random.default_rng(0)
    points = torch.tensor(points_in_view(rng, THESIS, 200), dtype=dtype, device=device)
    uv = project(points, THESIS)
    back = deproject(uv, points[..., 2], THESIS)
    assert back.device.type == device.type and back.dtype == dtype
    assert torch.allclose(back, points, atol=tol * 10, rtol=1e-6)
    assert torch.allclose(project(back, THESIS), uv, atol=1e-3 if dtype == torch.float32 else 1e-9)


def test_round_trip_with_real_distortion(shared_data, dtype):
    rng = np.random.default_rng(1)
    for path in calibration_files(shared_data):
        camera = read_opencv_calibration(path)
        assert camera.has_distortion
        points = torch.tensor(points_in_view(rng, camera, 200), dtype=dtype)
        uv = project(points, camera)
        back = deproject(uv, points[..., 2], camera)
        # kornia's iterative undistortion: sub-millimetre at 4.5 m is plenty for a 512x424 sensor
        assert torch.allclose(back, points, atol=2e-4 if dtype == torch.float32 else 1e-6, rtol=0), path


def test_projection_matches_opencv_on_real_calibrations(shared_data):
    rng = np.random.default_rng(2)
    for path in calibration_files(shared_data):
        camera = read_opencv_calibration(path)
        points = points_in_view(rng, camera, 100)
        K = camera.matrix().numpy()
        dist = np.array(camera.distortion)
        expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, dist)
        assert np.allclose(project(torch.tensor(points), camera).numpy(), expected[:, 0], atol=1e-6)
        undistorted = cv2.undistortPoints(expected, K, dist)[:, 0]  # normalised (x/z, y/z)
        rays = pixel_rays(torch.tensor(expected[:, 0]), camera).numpy()
        assert np.allclose(rays[:, :2], undistorted, atol=1e-6) and np.allclose(rays[:, 2], 1.0)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    fx=st.floats(200, 1500), aspect=st.floats(0.95, 1.05), cx=st.floats(100, 400), cy=st.floats(100, 300),
    seed=st.integers(0, 2**16), shape=st.lists(st.integers(1, 4), min_size=0, max_size=3).map(tuple),
)
def test_property_round_trip_random_cameras_and_shapes(fx, aspect, cx, cy, seed, shape):
    camera = PinholeCamera(fx=fx, fy=fx * aspect, cx=cx, cy=cy, width=512, height=424)
    count = int(np.prod(shape)) if shape else 1
    points = torch.tensor(points_in_view(np.random.default_rng(seed), camera, count)).reshape(*shape, 3)
    uv = project(points, camera)
    assert uv.shape == (*shape, 2)
    assert torch.allclose(deproject(uv, points[..., 2], camera), points, atol=1e-9, rtol=0)


# ---------------------------------------------------------------------------- file formats
def test_opencv_yaml_reader_reads_the_real_kinect2_calibrations(shared_data):
    for path in calibration_files(shared_data):
        camera = read_opencv_calibration(path)
        values = opencv_file_values(path)
        K = values["cameraMatrix"]
        assert (camera.fx, camera.fy, camera.cx, camera.cy) == (K[0], K[4], K[2], K[5])
        assert camera.distortion == tuple(values["distortionCoefficients"])
        assert (camera.width, camera.height) == (512, 424)
        # a Kinect v2 depth camera: f ~ 365 px, principal point near the image centre
        assert 340 < camera.fx < 390 and abs(camera.cx - 256) < 25 and abs(camera.cy - 212) < 25
        assert read_opencv_calibration(path, use_distortion=False).has_distortion is False
        assert PinholeCamera.from_dict(camera.to_dict()) == camera


def test_opencv_yaml_reader_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        read_opencv_calibration(tmp_path / "missing.yaml")
    bad = tmp_path / "calib_ir.yaml"
    bad.write_text("%YAML:1.0\nsomething: 3\n")
    with pytest.raises(ValueError, match=r"calib_ir\.yaml.*cameraMatrix"):
        read_opencv_calibration(bad)


def test_camera_rejects_bad_intrinsics():
    with pytest.raises(ValueError, match="fx"):
        PinholeCamera(fx=0.0, fy=1.0, cx=0.0, cy=0.0, width=10, height=10)
    with pytest.raises(ValueError, match="unknown camera keys"):
        PinholeCamera.from_dict({**THESIS.to_dict(), "skew": 0.0})


# ---------------------------------------------------------------------------- conventions
def test_convention_y_down_x_right_z_forward():
    below_right = torch.tensor([[0.1, 0.2, 1.0]], dtype=torch.float64)
    u, v = project(below_right, THESIS)[0].tolist()
    assert u > THESIS.cx and v > THESIS.cy  # +x is to the right, +y is down (larger rows)
    top_row = deproject(torch.tensor([[THESIS.cx, 0.0]], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64), THESIS)
    assert top_row[0, 1] < 0  # the top of the image is -y


def test_convention_depth_is_z_not_ray_length():
    uv = torch.tensor([[0.0, 0.0], [511.0, 423.0]], dtype=torch.float64)
    points = deproject(uv, torch.tensor([2.0, 2.0], dtype=torch.float64), THESIS)
    assert torch.equal(points[:, 2], torch.tensor([2.0, 2.0], dtype=torch.float64))
    assert (torch.linalg.vector_norm(points, dim=-1) > 2.0).all()


def test_convention_pixel_centre_origin():
    """Pixel (0, 0) is the centre of the top-left pixel: the principal point projects to (cx, cy)."""
    assert torch.allclose(project(torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64), THESIS),
                          torch.tensor([THESIS.cx, THESIS.cy], dtype=torch.float64))


def test_thesis_pixel_to_meter_row_flip():
    """Thesis section 4.3: ``p_y = 512 - row`` on a 424-row image, ``Y = (p_y - by) z / f`` (y up).

    The correct y-up flip is ``423 - row``. The error is a constant number of pixels, so in metres
    it is proportional to depth (a shear: moving a hand away from the camera makes it "rise"):
    - ``by`` measured from the bottom (consistent with the flip): 512 - 423 = 89 px, 0.244 z;
    - ``by`` measured from the top (as OpenCV calibrations give it, 201.82 for the thesis'
      camera): 512 - by - cy = 108.4 px, 0.298 z.
    """
    rng = np.random.default_rng(3)
    uv = torch.tensor(np.stack([rng.uniform(0, 511, 500), rng.uniform(0, 423, 500)], -1))
    z = torch.tensor(rng.uniform(0.5, 4.5, 500))
    thesis = thesis_pixel_to_meter(uv, z)
    ours = deproject(uv, z, THESIS)
    f, by = 364.26, 201.82
    # x agrees exactly; z is the depth in both
    assert torch.allclose(thesis[:, 0], ours[:, 0]) and torch.equal(thesis[:, 2], z)
    # by from the top: our y-up is -y
    offset_top = thesis[:, 1] - (-ours[:, 1])
    assert torch.allclose(offset_top, (512 - by - THESIS.cy) / f * z)
    # by from the bottom: the correct y-up is (423 - row - by) z / f
    offset_bottom = thesis[:, 1] - (423 - uv[:, 1] - by) * z / f
    assert torch.allclose(offset_bottom, (512 - 423) / f * z)
    slope_bottom = float((offset_bottom / z).mean())
    slope_top = float((offset_top / z).mean())
    assert abs(slope_bottom - 0.2443) < 1e-3 and abs(slope_top - 0.2975) < 1e-3
    # at the thesis' working distance, 1 m: 24-30 cm of height error, 49-60 cm at 2 m
    assert 0.24 < slope_bottom * 1.0 < 0.25 and 0.59 < slope_top * 2.0 < 0.60


def test_calibration_yaml_without_cols_is_refused_not_a_crash(tmp_path):
    # OpenCV's FileNode.mat() corrupts its heap on this node (found by tests/test_fuzz_readers.py).
    path = tmp_path / "calib_ir.yaml"
    path.write_text("%YAML:1.0\n---\ncameraMatrix: !!opencv-matrix\n   rows: 3\n   cx: 3\n   dt: d\n"
                    "   data: [ 364.26, 0., 255.89, 0., 364.26, 201.82, 0., 0., 1. ]\n")
    with pytest.raises(ValueError, match="cameraMatrix is not an OpenCV matrix"):
        read_opencv_calibration(path)
