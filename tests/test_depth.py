"""Depth sampling at keypoints: window gather, nearest-surface statistic, skin -> joint centre."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from handtraj.kernels.camera import PinholeCamera, pixel_rays
from handtraj.kernels.depth import extract_windows, sample_surface_depth, surface_to_centre
from handtraj.tensorpipe.config import DepthConfig
from handtraj.tensorpipe.hand import keypoint_depths

CAMERA = PinholeCamera.thesis_kinect_v2()
CONFIG = DepthConfig()


# ---------------------------------------------------------------------------- plain references
def reference_windows(depth, uv, size):
    """Loop over keypoints and window pixels; round half up to the nearest pixel centre."""
    height, width = depth.shape
    out = np.zeros((len(uv), size, size))
    for k, (u, v) in enumerate(uv):
        if not (math.isfinite(u) and math.isfinite(v)):
            continue
        u0, v0 = math.floor(u + 0.5), math.floor(v + 0.5)
        for i in range(size):
            for j in range(size):
                row, col = v0 - size // 2 + i, u0 - size // 2 + j
                if 0 <= row < height and 0 <= col < width:
                    out[k, i, j] = depth[row, col]
    return out


def reference_surface(window, min_m, max_m, tolerance, min_pixels):
    values = sorted(float(x) for x in np.ravel(window) if math.isfinite(x) and min_m <= x <= max_m)
    for i, start in enumerate(values):
        cluster = [x for x in values[i:] if x <= start + tolerance]
        if len(cluster) >= min_pixels:
            return float(np.median(cluster)), True
    return math.nan, False


# ---------------------------------------------------------------------------- windows
def test_extract_windows_matches_loop_reference(dtype, device):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3.0, (2, 424, 512))
    uv = np.stack([rng.uniform(-5, 517, (9,)), rng.uniform(-5, 429, (9,))], -1).reshape(1, 9, 2).repeat(2, 0)
    uv[0, 0] = [np.nan, 10.0]  # missing keypoint
    uv[1, 1] = [0.0, 0.0]  # corner
    uv[1, 2] = [511.5, 423.49]  # rounds half up to column 512: partly outside
    windows = extract_windows(torch.tensor(depth, dtype=dtype, device=device), torch.tensor(uv, dtype=dtype, device=device), 7)
    assert windows.shape == (2, 9, 7, 7) and windows.device.type == device.type
    for b in range(2):
        expected = reference_windows(depth[b], uv[b], 7)
        assert np.allclose(windows[b].cpu().double().numpy(), expected, atol=1e-6 if dtype == torch.float32 else 0)


def test_extract_windows_broadcasts_batch_dims():
    depth = torch.rand(2, 3, 20, 30)
    uv = torch.rand(2, 3, 4, 2) * 20
    windows = extract_windows(depth, uv, 3)
    assert windows.shape == (2, 3, 4, 3, 3)
    assert torch.equal(windows[1, 2], extract_windows(depth[1, 2], uv[1, 2], 3))
    with pytest.raises(ValueError, match="odd"):
        extract_windows(depth, uv, 4)
    with pytest.raises(ValueError, match="batch"):
        extract_windows(depth, uv[0], 3)


# ---------------------------------------------------------------------------- surface statistic
@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), min_pixels=st.integers(1, 8), size=st.sampled_from([1, 3, 5, 7]))
def test_property_surface_matches_loop_reference(seed, min_pixels, size):
    rng = np.random.default_rng(seed)
    windows = rng.choice([0.0, np.nan, 0.3, 5.0, 1.0, 1.01, 1.5, 1.52, 2.2], size=(6, size, size))
    windows = windows + rng.normal(0, 0.004, windows.shape)
    depth, valid = sample_surface_depth(torch.tensor(windows), 0.5, 4.5, 0.02, min_pixels)
    for k in range(6):
        expected, ok = reference_surface(windows[k], 0.5, 4.5, 0.02, min_pixels)
        assert bool(valid[k]) == ok
        if ok:
            assert abs(float(depth[k]) - expected) < 1e-12


def thin_finger_scene(rng, finger_m=1.0, background_m=1.6, width_px=6, tip_row=200):
    """A vertical finger ``width_px`` wide at 1 m pointing down, its tip at row ``tip_row``, in
    front of a wall at 1.6 m, with the ToF sensor's flying pixels: one pixel deep all around the
    finger with depths spread between the two surfaces. Returns the depth image (metres) and the
    finger's centre column."""
    depth = np.full((424, 512), background_m) + rng.normal(0, 0.003, (424, 512))
    left = 250
    depth[: tip_row + 1, left:left + width_px] = finger_m + rng.normal(0, 0.002, (tip_row + 1, width_px))
    flying = lambda n: rng.uniform(finger_m + 0.05, background_m - 0.05, n)
    for column in (left - 1, left + width_px):
        depth[: tip_row + 2, column] = flying(tip_row + 2)
    depth[tip_row + 1, left:left + width_px] = flying(width_px)
    depth[rng.random((424, 512)) < 0.03] = 0.0  # dropped pixels
    return depth, left + (width_px - 1) / 2


@pytest.mark.parametrize("window_px", [7, 9])
def test_thin_fingertip_surface_beats_plain_median(window_px):
    """Known weakness: at 1 m a finger is ~6 px wide. At the fingertip keypoint, with 1-2 px of
    keypoint error (sideways, or overshooting the tip), most of the window is wall or flying
    pixels: a plain window median lands off the finger; the nearest surface stays on it."""
    rng = np.random.default_rng(1)
    depth, centre = thin_finger_scene(rng)
    uv = torch.tensor([[centre + dx, 200.0 + dy] for dx in (-2.0, -1.0, 1.0, 2.0) for dy in (0.0, 1.0, 2.0)])
    windows = extract_windows(torch.tensor(depth), uv, window_px)
    surface, valid = sample_surface_depth(
        windows, CONFIG.min_m, CONFIG.max_m, CONFIG.surface_tolerance_m, CONFIG.min_surface_pixels
    )
    assert valid.all()
    assert (surface - 1.0).abs().max() < 0.005
    usable = torch.where(windows > 0, windows, torch.nan).flatten(-2)
    median = torch.nanmedian(usable, dim=-1).values
    assert ((median - 1.0).abs() > 0.04).all()  # every plain median is a flying pixel or the wall
    # along the finger, 1-2 px off its axis, both agree: the surface statistic costs nothing there
    along = torch.tensor([[centre + dx, 100.0] for dx in (-2.0, -1.0, 1.0, 2.0)])
    surface, valid = sample_surface_depth(extract_windows(torch.tensor(depth), along, window_px), 0.5, 4.5, 0.02, 3)
    assert valid.all() and (surface - 1.0).abs().max() < 0.005


def test_isolated_flying_or_noise_pixels_are_not_a_surface():
    window = torch.full((7, 7), 1.6, dtype=torch.float64)
    window[3, 3] = 0.8  # one spurious near pixel
    window[0, 0:2] = 1.2  # two flying pixels
    depth, valid = sample_surface_depth(window, 0.5, 4.5, 0.02, 3)
    assert valid and abs(float(depth) - 1.6) < 1e-12


def test_invalid_values_are_ignored_and_empty_windows_invalid(dtype, device):
    window = torch.tensor([[0.0, float("nan"), 0.2], [5.0, 1.0, 1.005], [1.01, 0.0, float("inf")]], dtype=dtype, device=device)
    depth, valid = sample_surface_depth(window, 0.5, 4.5, 0.02, 3)
    assert valid and abs(float(depth) - 1.005) < 1e-6
    empty = torch.zeros(4, 5, 5, dtype=dtype, device=device)
    depth, valid = sample_surface_depth(empty, 0.5, 4.5, 0.02, 1)
    assert not valid.any() and torch.isnan(depth).all()


# ---------------------------------------------------------------------------- skin -> joint centre
def test_surface_to_centre_reaches_the_centre_of_a_sphere(dtype, device):
    """A finger as a sphere of radius r: along the ray through its centre the camera sees the
    surface r in front of the centre; moving r along the ray gets back to the centre."""
    rng = np.random.default_rng(2)
    centres = torch.tensor(np.stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.3, 0.3, 50), rng.uniform(0.6, 2.0, 50)], -1), dtype=dtype, device=device)
    radius = torch.tensor(rng.uniform(0.005, 0.02, 50), dtype=dtype, device=device)
    rays = centres / centres[:, 2:3]
    surface = centres - radius[:, None] * rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    assert torch.allclose(surface_to_centre(surface[:, 2], rays, radius), centres[:, 2], atol=tol, rtol=0)
    assert torch.allclose(surface_to_centre(surface[:, 2], rays, 0.0), surface[:, 2])


def test_keypoint_depths_apply_wrist_and_finger_offsets():
    depth = torch.full((1, 424, 512), 1.0, dtype=torch.float64)
    uv = torch.full((1, 21, 2), 256.0, dtype=torch.float64)
    uv[0, :, 0] += torch.arange(21)
    uv[0, 20] = float("nan")
    windows = extract_windows(depth, uv, CONFIG.window_px)
    centre, valid = keypoint_depths(windows, uv, CAMERA, CONFIG)
    rays = pixel_rays(uv[0, :20], CAMERA)
    scale = rays[:, 2] / torch.linalg.vector_norm(rays, dim=-1)
    assert torch.allclose(centre[0, 0], 1.0 + CONFIG.surface_offset_wrist_m * scale[0])
    offset = torch.full((20,), CONFIG.surface_offset_finger_m, dtype=torch.float64)
    offset[[5, 9, 13, 17]] = CONFIG.surface_offset_mcp_m  # the knuckles sit inside the palm
    assert torch.allclose(centre[0, 1:20], 1.0 + offset[1:20] * scale[1:20])
    assert valid[0, :20].all() and not valid[0, 20] and torch.isnan(centre[0, 20])


def test_core_window_prefers_the_keypoints_own_surface_over_a_nearer_neighbour():
    """A thumb 3 cm in front covering part of the 7x7 window around a knuckle: the full-window
    nearest surface is the thumb, the 3x3 core at the pixel is the knuckle itself; a core on the
    background far behind (the pixel missed the finger) falls back to the full window."""
    from handtraj.tensorpipe.config import DepthConfig

    windows = torch.full((2, 7, 7), 1.00, dtype=torch.float64)
    windows[0, :, :2] = 0.97  # thumb beside the knuckle
    windows[1, :, :3] = 1.00  # a finger on the left, the wall under the pixel
    windows[1, :, 3:] = 3.00
    uv = torch.full((2, 21, 2), 200.0, dtype=torch.float64)
    full = DepthConfig(core_window_px=0, surface_offset_finger_m=0.0, surface_offset_mcp_m=0.0, surface_offset_wrist_m=0.0)
    core = DepthConfig(core_window_px=3, surface_offset_finger_m=0.0, surface_offset_mcp_m=0.0, surface_offset_wrist_m=0.0)
    stack = windows[:, None].expand(2, 21, 7, 7)
    z_full, _ = keypoint_depths(stack, uv, CAMERA, full)
    z_core, ok = keypoint_depths(stack, uv, CAMERA, core)
    assert torch.allclose(z_full[0], torch.tensor(0.97, dtype=torch.float64))
    assert torch.allclose(z_core[0], torch.tensor(1.00, dtype=torch.float64))
    assert torch.allclose(z_core[1], torch.tensor(1.00, dtype=torch.float64)) and ok.all()
