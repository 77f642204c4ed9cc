"""Placement search: a translation of the whole demonstration that the arm(s) can follow.

The demonstration's absolute position in front of the camera is arbitrary; its shape is what the
robot must reproduce. Candidate translations on a grid (``placement.step_m`` within
``+- placement.range_m`` per axis) are tried smallest first; each is screened on a subsample of
``placement.check_samples`` poses for the failures time scaling cannot fix (unreachable, joint
limit, singularity; with two hands the same translation moves both), and the first that passes
the screen is checked on every sample. The first candidate that passes the full check wins;
the search gives up after ``placement.max_candidates`` candidates or ``placement.max_seconds``.
"""

from __future__ import annotations

import logging
import time
from typing import Mapping

import numpy as np

from handtraj.tensorpipe.process.outputs import Trajectory

from .arm_check import check_arm
from .config import RobotConfig
from .kinematics import Arm

log = logging.getLogger(__name__)


def candidate_offsets(step_m: float, range_m: float) -> np.ndarray:
    """``(M, 3)`` grid translations in metres, ordered by length (zero first)."""
    steps = np.arange(-np.floor(range_m / step_m), np.floor(range_m / step_m) + 1) * step_m
    grid = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)
    order = np.lexsort((grid[:, 2], grid[:, 1], grid[:, 0], np.round(np.linalg.norm(grid, axis=1), 9)))
    return grid[order]


def _subsample(valid: np.ndarray, count: int) -> np.ndarray:
    rows = np.flatnonzero(valid)
    pick = np.zeros(len(valid), dtype=bool)
    if len(rows):
        pick[rows[np.unique(np.linspace(0, len(rows) - 1, min(count, len(rows))).round().astype(int))]] = True
    return pick


def search_placement(trajectories: Mapping[str, Trajectory], arms: Mapping[str, Arm], config: RobotConfig) -> dict:
    """Smallest grid translation making every arm's trajectory free of geometric failures.

    Returns:
        ``{"found", "offset_m", "candidates_screened", "full_checks", "seconds", "geometric_failures_at_zero"}``;
        ``offset_m`` is ``[0, 0, 0]`` when nothing is found.
    """
    settings = config.placement
    started = time.perf_counter()
    subsamples = {hand: _subsample(trajectories[hand].valid, settings.check_samples) for hand in arms}
    screened = full = 0
    at_zero = None
    stopped = ""
    for offset in candidate_offsets(settings.step_m, settings.range_m)[: settings.max_candidates]:
        if time.perf_counter() - started > settings.max_seconds:
            stopped = f"stopped after {settings.max_seconds:.0f} s (placement.max_seconds)"
            break
        screened += 1
        quick = {hand: check_arm(trajectories[hand], arm, config, offset, ask=subsamples[hand], time_scaling=False)
                 for hand, arm in arms.items()}
        failures = sum(check.geometric_failures() for check in quick.values())
        if at_zero is None:
            at_zero = failures
        if failures:
            continue
        full += 1
        checks = [check_arm(trajectories[hand], arm, config, offset, time_scaling=False) for hand, arm in arms.items()]
        if all(check.geometric_failures() == 0 for check in checks):
            log.info("placement: offset %s m after %d candidates", offset, screened)
            return {"found": True, "offset_m": offset.round(6).tolist(), "candidates_screened": screened,
                    "full_checks": full, "seconds": time.perf_counter() - started,
                    "geometric_failures_at_zero": at_zero, "stopped": ""}
    return {"found": False, "offset_m": [0.0, 0.0, 0.0], "candidates_screened": screened, "full_checks": full,
            "seconds": time.perf_counter() - started, "geometric_failures_at_zero": at_zero,
            "stopped": stopped or "every candidate tried"}

