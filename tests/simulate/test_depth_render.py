"""Depth rendering: ray-capsule intersection, skin vs joint centre, occlusion flags, sensor model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handtraj.kernels.camera import PinholeCamera
from handtraj.kernels.hand_model import PARENT
from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.simulate import load_simulation_config
from handtraj.tensorpipe.simulate import depth_render as R
from handtraj.tensorpipe.simulate.kinematics import bone_radii, incident_bones
from handtraj.tensorpipe.simulate.motions import Performance
from handtraj.tensorpipe.simulate.simulator import joint_truth, joint_visibility


def reference_ray_capsule(ray, a, b, radius, far=5.0, steps=200_000):
    """Plain reference: march along the ray, first sample closer to the segment than the radius."""
    t = np.linspace(0.0, far, steps)
    points = t[:, None] * ray[None]
    ba = b - a
    along = np.clip(((points - a) @ ba) / max(ba @ ba, 1e-30), 0, 1)
    distance = np.linalg.norm(points - (a + along[:, None] * ba), axis=1)
    inside = np.flatnonzero(distance <= radius)
    return np.inf if inside.size == 0 else t[inside[0]]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ray_capsule_matches_marching_reference(dtype, device):
    rng = np.random.default_rng(1)
    for _ in range(25):
        a = rng.normal([0, 0, 1.4], 0.05)
        b = a + rng.normal(0, 0.03, 3) * rng.integers(0, 2)  # some spheres (a == b)
        radius = rng.uniform(0.005, 0.03)
        target = a + rng.uniform(0, 1) * (b - a) + rng.normal(0, radius, 3)
        ray = target / np.linalg.norm(target)
        expected = reference_ray_capsule(ray, a, b, radius)
        got = R.ray_capsule(torch.tensor(ray[None, None], dtype=dtype, device=device),
                            torch.tensor(a[None], dtype=dtype, device=device),
                            torch.tensor(b[None], dtype=dtype, device=device), radius)[0, 0].item()
        if np.isinf(expected):
            # a grazing miss may be a hit within the marching resolution
            assert np.isinf(got) or abs(got - np.linalg.norm(target)) < radius * 3
        else:
            assert got == pytest.approx(expected, abs=5.0 / 200_000 * 2 + (1e-5 if dtype == torch.float32 else 1e-9))


def _scene(times=(0.0, 0.7, 1.4, 2.1, 2.8, 3.5)):
    config = load_simulation_config(overrides={"motion": "periodic"})
    perf = Performance(config, load_processing_config().hand, np.random.default_rng(5))
    state = perf.state(np.asarray(times))
    camera = PinholeCamera.thesis_kinect_v2()
    renderer = R.SceneRenderer(camera, config)
    return config, state, camera, renderer.render(state)


def test_visible_joint_depth_is_the_skin_not_the_centre():
    config, state, camera, result = _scene()
    uv = joint_truth(state, camera)
    kind, surface, _ = joint_visibility(uv, result.label, result.depth)
    radii = bone_radii(config.hand)
    checked = 0
    for t in range(state.keypoints.shape[0]):
        for hand in (0, 1):
            for joint in (2, 3, 6, 7, 10, 11, 14, 15, 18, 19):  # thumb MCP/IP, PIP, DIP: two capsules meet
                if kind[t, hand, joint] != 0:
                    continue
                centre = state.keypoints[t, hand, joint]
                r = max(radii[j] for j in incident_bones(joint))
                skin = centre[2] * (1.0 - r / np.linalg.norm(centre))  # first hit of the joint's sphere
                # never behind the skin of the joint's own sphere; equal unless a bone points at the camera
                assert surface[t, hand, joint] <= skin + 1.5e-3
                bones = [state.keypoints[t, hand, j] - state.keypoints[t, hand, PARENT[j]] for j in incident_bones(joint)]
                cosines = [abs(b @ centre) / (np.linalg.norm(b) * np.linalg.norm(centre)) for b in bones]
                if max(cosines) < 0.4:
                    # a bone inclined by theta to the ray is first hit r / sin(theta) before the axis
                    reach = max(radii[j] / np.sqrt(1 - c**2) for j, c in zip(incident_bones(joint), cosines))
                    expected = centre[2] * (1.0 - reach / np.linalg.norm(centre))
                    assert surface[t, hand, joint] == pytest.approx(expected, abs=2.0e-3)  # pixel centre != joint
                    assert centre[2] - surface[t, hand, joint] > 0.006  # ~a finger radius in front
                    checked += 1
    assert checked >= 5


def test_occluded_joints_are_flagged_and_see_the_occluder():
    config, state, camera, result = _scene()
    uv = joint_truth(state, camera)
    kind, surface, seen = joint_visibility(uv, result.label, result.depth)
    radii = bone_radii(config.hand)
    occluded = np.argwhere((kind >= 1) & (kind <= 4))
    assert len(occluded) > 10
    for t, hand, joint in occluded:
        assert seen[t, hand, joint] not in R.own_labels(hand, joint)
        centre = state.keypoints[t, hand, joint]
        # the depth there is the occluder's surface, in front of the joint's own skin
        assert surface[t, hand, joint] < centre[2] - 0.8 * min(radii[1:].min(), 0.0075)
    leather = np.argwhere(kind == 3)
    assert len(leather) > 0 and all(seen[t, h, j] == R.LEATHER for t, h, j in leather)


def test_thesis_fig39_leather_covers_fingertips_while_index_mcp_stays_visible():
    """Thesis Figure 39: the depth under fingertip 8 is the leather's; keypoint 5 is chosen
    because it is rarely occluded (section 4.3). The simulated grasp reproduces both."""
    _, state, camera, result = _scene()
    kind, _, _ = joint_visibility(joint_truth(state, camera), result.label, result.depth)
    assert (kind[:, :, 8] == 3).mean() > 0.6  # the index tip, Figure 39's point 8
    assert (kind[:, :, [8, 12, 16, 20]] == 3).mean() > 0.3  # the leather covers the fingers partially
    assert (kind[:, :, 5] == 0).mean() >= 0.5


def test_sensor_noise_grows_with_distance_and_edges_fly():
    H, W = 60, 80
    depth = torch.full((1, H, W), 1.0)
    depth[:, :, W // 2:] = 3.0
    label = torch.full((1, H, W), R.WALL, dtype=torch.int16)
    render = R.RenderResult(depth=depth, label=label, cos_incidence=torch.ones(1, H, W))
    config = load_simulation_config().depth
    out = R.sensor_depth(render, config, torch.Generator().manual_seed(0))
    near, far = out[0, :, 2: W // 2 - 2], out[0, :, W // 2 + 2: -2]
    near, far = near[near > 0], far[far > 0]
    assert far.std() > 5 * near.std()  # sigma ~ z^2: 9x
    assert near.std() == pytest.approx(config.noise_at_1m_m, rel=0.3)
    edge = out[0, :, W // 2 - 1: W // 2 + 1]
    flying = (edge > 1.05) & (edge < 2.95)
    assert flying.float().mean() > 0.3
    assert ((out[0] == 0).float().mean() - config.invalid_fraction) < 0.03


def test_occluder_kind_convention():
    lab = torch.tensor([R.hand_label(0, 8), R.hand_label(0, 12), R.hand_label(1, 8), R.LEATHER, R.TORSO, R.WALL])
    assert R.occluder_kind(lab, 0, 8).tolist() == [0, 1, 2, 3, 4, 5]


def test_own_bone_pointing_at_the_camera_covers_the_knuckle():
    """Folded fingers cover the knuckles. The proximal phalanx flexed towards the camera is
    the MCP's own finger, but the depth there is centimetres in front of the joint: occluded."""
    from handtraj.tensorpipe.simulate.simulator import own_radii

    config, state, camera, result = _scene()
    uv = joint_truth(state, camera)
    plain, surface, _ = joint_visibility(uv, result.label, result.depth)
    radii = own_radii(config.hand)
    kind, _, _ = joint_visibility(uv, result.label, result.depth, state.keypoints, radii)
    gap = state.keypoints[..., 2] - surface
    covered = (plain == 0) & (kind == 1)
    assert np.all(gap[covered] > radii[np.nonzero(covered)[2]])
    assert np.all(gap[kind == 0] <= radii[np.nonzero(kind == 0)[2]] + 0.0085)
