"""Gripper aperture and grasp hysteresis (kernels/gripper.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handtraj.kernels.gripper import aperture, grasp_state


def test_aperture_from_exact_keypoints_is_exact(dtype, device, tol):
    points = torch.randn(5, 2, 21, 3, dtype=dtype, device=device)
    points[..., 8, :] = points[..., 4, :] + torch.tensor([0.03, 0.04, 0.0], dtype=dtype, device=device)
    valid = torch.ones(5, 2, 21, dtype=torch.bool, device=device)
    valid[1, 0, 4] = False
    value, ok = aperture(points, valid)
    assert value.shape == (5, 2) and value.dtype == dtype
    expected = torch.full((5, 2), 0.05, dtype=dtype, device=device)
    assert not bool(ok[1, 0]) and bool(torch.isnan(value[1, 0]))
    torch.testing.assert_close(value[ok], expected[ok], rtol=0, atol=tol)


def grasp_reference(values, valid, close_m, open_m):
    """The obvious loop: the state machine, sample by sample."""
    state, out = False, []
    for value, ok in zip(values, valid):
        if ok and value < close_m:
            state = True
        elif ok and value > open_m:
            state = False
        out.append(state)
    return out


def test_grasp_hysteresis_matches_the_state_machine():
    rng = np.random.default_rng(0)
    values = 0.04 + 0.02 * np.sin(np.linspace(0, 12, 300)) + rng.normal(0, 0.004, 300)
    valid = rng.uniform(size=300) > 0.1
    batched = grasp_state(torch.from_numpy(np.stack([values, values[::-1]])), torch.from_numpy(np.stack([valid, valid[::-1]])),
                          0.035, 0.05)
    assert batched[0].tolist() == grasp_reference(values, valid, 0.035, 0.05)
    assert batched[1].tolist() == grasp_reference(values[::-1], valid[::-1], 0.035, 0.05)
    # noise around one threshold does not chatter: inside the band the state holds
    flat = torch.full((1, 50), 0.042, dtype=torch.float64)
    flat[0, 10] = 0.03
    assert grasp_state(flat, torch.ones(1, 50, dtype=torch.bool), 0.035, 0.05)[0, 10:].all()
    with pytest.raises(ValueError, match="close_m < open_m"):
        grasp_state(flat, torch.ones(1, 50, dtype=torch.bool), 0.05, 0.04)
