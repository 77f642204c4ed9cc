"""Colour (1920x1080) keypoints onto the registered frame with a real Kinect v2 calibration.

Ground truth: points on a known surface in the depth camera's frame, projected into both cameras
with the calibration; the mapping must recover the registered pixels from the colour pixels.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handtraj.kernels.camera import PinholeCamera, pixel_rays, project
from handtraj.tensorpipe.calibration import read_opencv_calibration
from handtraj.tensorpipe.keypoints.color_mapping import ColorCalibration, color_to_registered

SERIAL = "196605135147"


@pytest.fixture
def calibration(shared_data) -> ColorCalibration:
    return ColorCalibration.from_iai_kinect2(shared_data / "kinect2-calibrations" / SERIAL)


@pytest.fixture
def registered(shared_data) -> PinholeCamera:
    return read_opencv_calibration(shared_data / "kinect2-calibrations" / SERIAL / "calib_ir.yaml",
                                          use_distortion=False)


def plane_depth(camera: PinholeCamera, normal: np.ndarray, offset: float) -> np.ndarray:
    """``(H, W)`` z of the plane ``normal . P = offset`` seen through every pixel."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    rays = pixel_rays(torch.from_numpy(np.stack([u, v], -1)), camera).numpy()
    return (offset / (rays @ normal)).astype(np.float32)


def truth_pixels(calibration, registered, uv_reg: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Colour pixels of the surface points seen at registered pixels ``uv_reg``."""
    z = depth[np.rint(uv_reg[:, 1]).astype(int), np.rint(uv_reg[:, 0]).astype(int)]
    uv_reg = np.rint(uv_reg)  # sample exactly at pixel centres so the depth map is exact there
    points = pixel_rays(torch.from_numpy(uv_reg), registered).numpy() * z[:, None]
    in_color = points @ calibration.rotation.T + calibration.translation
    return uv_reg, project(torch.from_numpy(in_color), calibration.color_camera).numpy()


def test_calibration_reads_the_iai_kinect2_files(calibration):
    assert calibration.color_camera.width == 1920 and calibration.color_camera.height == 1080
    assert calibration.color_camera.has_distortion
    assert abs(calibration.translation[0] + 0.052) < 1e-3  # ~5.2 cm baseline along x


def test_fixed_point_on_a_tilted_plane_recovers_the_registered_pixels(calibration, registered):
    normal = np.array([0.3, -0.2, 1.0])
    normal /= np.linalg.norm(normal)
    depth = plane_depth(registered, normal, 1.1)
    rng = np.random.default_rng(0)
    uv_reg = np.column_stack([rng.uniform(80, 430, 40), rng.uniform(60, 360, 40)])
    uv_reg, uv_color = truth_pixels(calibration, registered, uv_reg, depth)
    mapped, measured = color_to_registered(uv_color, calibration, registered, depth=depth, initial_depth_m=2.0)
    assert measured.all()
    # depth is read on a 5x5 window of a tilted plane (median = centre value): sub-pixel agreement
    np.testing.assert_allclose(mapped, uv_reg, atol=0.15)


def test_bigdepth_gives_the_same_answer_in_one_step(calibration, registered):
    depth = np.full((registered.height, registered.width), 0.9, np.float32)  # fronto-parallel in the depth camera
    bigdepth = np.full((1080, 1920), 0.9, np.float32)  # that plane's depth-camera z is 0.9 everywhere
    uv_reg, uv_color = truth_pixels(calibration, registered, np.array([[100.0, 100.0], [256, 212], [400, 300]]), depth)
    mapped, measured = color_to_registered(uv_color, calibration, registered, bigdepth=bigdepth)
    assert measured.all()
    np.testing.assert_allclose(mapped, uv_reg, atol=0.05)


def test_without_depth_the_assumed_depth_is_used_and_flagged(calibration, registered):
    depth = np.full((registered.height, registered.width), 0.8, np.float32)
    uv_reg, uv_color = truth_pixels(calibration, registered, np.array([[256.0, 212.0]]), depth)
    holes = np.zeros_like(depth)
    mapped, measured = color_to_registered(uv_color, calibration, registered, depth=holes, initial_depth_m=1.0)
    assert not measured.any()
    # parallax error of the wrong depth: about f * baseline * (1/0.8 - 1/1.0) = 365 * 0.052 * 0.25 px
    error = np.linalg.norm(mapped - uv_reg)
    expected = registered.fx * 0.052 * (1 / 0.8 - 1 / 1.0)
    assert 0.7 * expected < error < 1.3 * expected


def test_nan_rows_stay_nan(calibration, registered):
    depth = np.full((registered.height, registered.width), 1.0, np.float32)
    mapped, measured = color_to_registered(np.array([[np.nan, np.nan], [960.0, 540.0]]), calibration, registered, depth=depth)
    assert np.isnan(mapped[0]).all() and np.isfinite(mapped[1]).all()
    assert measured.tolist() == [False, True]


def test_hands_outside_the_depth_cameras_view_are_marked_missing(calibration, tmp_path, make_session):
    from handtraj.tensorpipe.keypoints.color_mapping import map_color_keypoints
    from handtraj.tensorpipe.keypoints.store import empty_keypoints
    from handtraj.tensorpipe.session import Session

    session = Session.open(make_session(tmp_path / "s", frames=1, depth_mm=1000))
    k = empty_keypoints(1)
    k[0, 0, :, :2] = np.column_stack([np.linspace(900, 1000, 21), np.full(21, 540.0)])  # image centre
    k[0, 1, :, :2] = np.column_stack([np.linspace(5, 40, 21), np.full(21, 540.0)])  # colour image's left edge
    k[0, :, :, 2] = 0.9
    mapped, reasons, counts = map_color_keypoints(k, session, calibration)
    assert np.isfinite(mapped[0, 0, :, :2]).all()
    assert not np.isfinite(mapped[0, 1, :, :2]).any() and counts["outside_registered_frame"] == 1
    assert reasons[0][0].startswith("right: after colour mapping")
