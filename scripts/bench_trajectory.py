"""The trajectory stage against the simulator's truth: does the filter keep the real motion?

For every scene in :data:`SCENES` a session is simulated (``tensorpipe simulate``'s machinery, the
nominal noise), lifted once with the default ``tensorpipe process`` settings, and the trajectory
stage (:func:`trajectories_from_keypoints`) is run on the same lifted keypoints with each
configuration of :data:`VARIANTS` (RTS smoother, its causal forward filter, the zero-phase
Butterworth, the thesis' causal Butterworth with its triple). Everything is compared at the
camera's frame times with the simulator's exact joints:

- position: output (interpolated from 100 Hz to the frame times) against the true position point,
  and the per-frame error of the same point straight from the lifting; ratio = output / per-frame
  (target <= 0.8);
- orientation: median and p95 angle between the output and the true hand frame of the same kind
  (palm frame of the true palm points, or the triple of the true keypoints), targets 5 / 15 deg;
  and the median with the constant offset between the two frames removed ("-offset");
- lag: the time shift that best aligns the output with the truth (target <= 50 ms causal);
- the largest step between consecutive 100 Hz output samples (deg and mm), beside the truth's.

The scene list is the place to add scenes (faster motions, other recordings): a name and
``configs/simulate.yaml`` overrides. Nothing here was tuned to these scenes.

    .venv/bin/python scripts/bench_trajectory.py [--duration 8] [--scenes periodic,torsion_fast]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from handtraj.kernels.orientation import frames_from_keypoints
from handtraj.kernels.palm import PALM_KEYPOINTS, PALMAR_SIGN, estimate_palm_template, fit_palm, palm_axes
from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.machine import describe_machine
from handtraj.tensorpipe.process import run_process, trajectories_from_keypoints
from handtraj.tensorpipe.simulate import load_simulation_config, simulate_session

#: name -> configs/simulate.yaml overrides (nominal noise). The fast ones shorten the existing
#: motions' periods (2-3 Hz) until the simulator has its own fast motions.
SCENES = {
    "traction": {"motion": "traction"},
    "periodic": {"motion": "periodic"},
    "torsion": {"motion": "torsion"},
    "periodic_2hz": {"motion": "periodic", "motions": {"periodic_period_s": 0.5, "periodic_amplitude_m": 0.04,
                                                        "periodic_depth_amplitude_m": 0.02}},
    "torsion_1.5hz": {"motion": "torsion", "motions": {"torsion_period_s": 0.67, "torsion_amplitude_deg": 30.0}},
}
#: name -> processing overrides of the trajectory stage
VARIANTS = {
    "rts": {},
    "rts causal": {"filter": {"zero_phase": False}},
    "rts ca": {"filter": {"model": "ca"}},
    "butterworth": {"filter": {"method": "butterworth"}},
    "thesis": "thesis",  # the preset: causal Butterworth 1 Hz, triple (0, 9, 12)
    "none": {"filter": {"method": "none"}},
}


def deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def true_frames(points: np.ndarray, method: str, triple) -> np.ndarray:
    """``(F, 2, 3, 3)`` the exact hand frame of the true joints (palm template of the truth itself)."""
    p = torch.from_numpy(points).movedim(0, 1)  # (2, F, 21, 3)
    if method == "triple":
        R, _ = frames_from_keypoints(p, tuple(triple))
        return R.movedim(0, 1).numpy()
    palm = p[:, :, list(PALM_KEYPOINTS)]
    ok = torch.ones(palm.shape[:-1], dtype=torch.bool)
    template, _ = estimate_palm_template(palm, ok)
    axes, _ = palm_axes(template, torch.tensor(PALMAR_SIGN, dtype=p.dtype))
    R, _, _, _ = fit_palm(palm, torch.full(palm.shape[:-1], 1e-6, dtype=p.dtype), template.unsqueeze(1), axes.unsqueeze(1))
    return R.movedim(0, 1).numpy()


def at_times(out, t_query: np.ndarray, hand: int, shift: float = 0.0):
    """Output position / rotation of one hand at ``t_query + shift`` (linear / slerp from 100 Hz)."""
    t = out.t.double().numpy()
    valid = out.valid[:, hand].numpy()
    tq = t_query + shift
    inside = (tq >= t[0]) & (tq <= t[-1])
    index = np.clip(np.searchsorted(t, tq), 1, len(t) - 1)
    ok = inside & valid[index] & valid[index - 1]
    position = np.stack([np.interp(tq, t[valid], out.position[valid, hand, k].double().numpy()) for k in range(3)], -1)
    rotation = np.full((len(tq), 3, 3), np.nan)
    if valid.sum() > 1:
        slerp = Slerp(t[valid], Rotation.from_quat(out.quaternion[valid, hand].double().numpy()[:, [1, 2, 3, 0]]))
        rotation[ok] = slerp(tq[ok]).as_matrix()
    return position, rotation, ok


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = (np.einsum("nij,nij->n", a, b) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def best_lag_s(out, t: np.ndarray, truth_p: np.ndarray, hand: int, frames_ok: np.ndarray) -> float:
    """Shift of the output (s) that minimises its mean position error (output lags by that much)."""
    shifts = np.arange(0, 0.3001, 0.002)
    errors = []
    for s in shifts:
        p, _, ok = at_times(out, t, hand, s)
        ok = ok & frames_ok
        errors.append(np.nanmean(np.linalg.norm(p[ok] - truth_p[ok], axis=-1)) if ok.any() else np.inf)
    return float(shifts[int(np.argmin(errors))])


def evaluate(name: str, variant, lifted, t: np.ndarray, positions, truth: dict, rate: float) -> dict:
    cfg = load_processing_config(preset=variant) if isinstance(variant, str) else load_processing_config(overrides=variant)
    tick = time.perf_counter()
    stages = trajectories_from_keypoints(lifted.points, lifted.valid, t, cfg, rate, source=lifted.source)
    seconds = time.perf_counter() - tick
    out = stages.output
    true_points = truth["keypoints3d"][positions]
    k = cfg.trajectory.position_keypoint
    frame_truth = true_frames(true_points, cfg.trajectory.orientation_method, cfg.trajectory.orientation_keypoints)
    lifted_points = lifted.points.double().numpy()
    row = {"variant": name, "seconds": seconds}
    out_err, raw_err, rot_err, rot_err_offset, lags, steps_deg, steps_mm = [], [], [], [], [], [], []
    for hand in (0, 1):
        moving = truth["moving"][hand] if np.ndim(truth["moving"]) == 1 else bool(np.asarray(truth["moving"])[..., hand].any())
        true_p = true_points[:, hand, k]
        raw = np.linalg.norm(lifted_points[:, hand, k] - true_p, axis=-1)
        raw_err.append(raw[np.isfinite(raw)])
        p, R, ok = at_times(out, t, hand)
        out_err.append(np.linalg.norm(p[ok] - true_p[ok], axis=-1))
        rot_err.append(angle_deg(R[ok], frame_truth[ok, hand]))
        # the same with the constant offset between the two frames removed (chordal mean of
        # R_true^T R_out): a template built from biased joints turns the whole frame once
        if ok.sum() > 2:
            U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", frame_truth[ok, hand], R[ok]))
            offset = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
            rot_err_offset.append(angle_deg(R[ok] @ offset.T, frame_truth[ok, hand]))
        if moving:
            lags.append(best_lag_s(out, t, true_p, hand, ok))
        q = out.rotation[:, hand].double().numpy()
        both = out.valid[1:, hand].numpy() & out.valid[:-1, hand].numpy()
        steps_deg.append(angle_deg(q[1:][both], q[:-1][both]))
        steps_mm.append(1000 * np.linalg.norm(np.diff(out.position[:, hand].double().numpy(), axis=0)[both], axis=-1))
    cat = np.concatenate
    row.update(
        position_mm=1000 * float(np.mean(cat(out_err))), per_frame_mm=1000 * float(np.mean(cat(raw_err))),
        orientation_median=float(np.median(cat(rot_err))), orientation_p95=float(np.percentile(cat(rot_err), 95)),
        offset_removed_median=float(np.median(cat(rot_err_offset))) if rot_err_offset else float("nan"),
        lag_ms=1000 * float(np.mean(lags)) if lags else float("nan"),
        max_step_deg=float(max((s.max() for s in steps_deg if s.size), default=float("nan"))),
        max_step_mm=float(max((s.max() for s in steps_mm if s.size), default=float("nan"))),
        frame=f"{cfg.trajectory.orientation_method}",
    )
    row["ratio"] = row["position_mm"] / row["per_frame_mm"]
    return row


def truth_steps(truth: dict, rate_out: float = 100.0) -> tuple[float, float]:
    """The truth's own largest step between 100 Hz samples (from the 60 Hz Vicon rotation / position)."""
    times, R = truth["vicon_times"], truth["vicon_rotation"]
    grid = np.arange(times[0], times[-1], 1 / rate_out)
    worst_deg, worst_mm = 0.0, 0.0
    for hand in (0, 1):
        r = Slerp(times, Rotation.from_matrix(R[:, hand]))(grid).as_matrix()
        worst_deg = max(worst_deg, float(angle_deg(r[1:], r[:-1]).max()))
        p = np.stack([np.interp(grid, times, truth["vicon_position"][:, hand, c]) for c in range(3)], -1)
        worst_mm = max(worst_mm, 1000 * float(np.linalg.norm(np.diff(p, axis=0), axis=-1).max()))
    return worst_deg, worst_mm


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=8.0, help="seconds per simulated scene")
    parser.add_argument("--scenes", default=",".join(SCENES), help=f"comma-separated, from {list(SCENES)}")
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    print(describe_machine())
    print(f"scenes {args.scenes}, {args.duration:g} s each, nominal noise, seed {args.seed}; times on a shared CPU")
    head = (f"{'scene':14s} {'variant':12s} {'frame':6s} {'pos mm':>7s} {'frame mm':>8s} {'ratio':>5s} "
            f"{'rot med':>7s} {'rot p95':>7s} {'-offset':>7s} {'lag ms':>6s} {'step deg':>8s} {'step mm':>7s} {'s':>5s}")
    with tempfile.TemporaryDirectory() as work:
        for scene in args.scenes.split(","):
            overrides = deep_merge({"hands": 2, "duration_s": args.duration, "seed": args.seed}, SCENES[scene])
            session = Path(work) / scene
            sim = simulate_session(session, load_simulation_config(overrides=overrides))
            truth = dict(np.load(sim.truth))
            lifted_run = run_process(session, None, keypoints=session / "openpose_json")
            rate = lifted_run.metadata["clock"]["resample_rate_hz"]
            true_deg, true_mm = truth_steps(truth)
            print(f"\n{scene}: {sim.frames} frames at ~{rate:g} Hz; truth's largest 100 Hz step {true_deg:.1f} deg / {true_mm:.1f} mm")
            print(head)
            for name, variant in VARIANTS.items():
                r = evaluate(name, variant, lifted_run.keypoints, lifted_run.timestamps, lifted_run.positions, truth, rate)
                print(f"{scene:14s} {name:12s} {r['frame']:6s} {r['position_mm']:7.1f} {r['per_frame_mm']:8.1f} {r['ratio']:5.2f} "
                      f"{r['orientation_median']:7.1f} {r['orientation_p95']:7.1f} {r['offset_removed_median']:7.1f} {r['lag_ms']:6.0f} {r['max_step_deg']:8.1f} "
                      f"{r['max_step_mm']:7.1f} {r['seconds']:5.1f}", flush=True)


if __name__ == "__main__":
    main()
