"""Accuracy of ``tensorpipe process`` on simulated inspections with exact ground truth.

For every movement (traction, periodic, torsion; two moving hands) and noise level (low /
nominal / high: keypoint and depth noise, drops, outliers) a session is simulated with
``tensorpipe simulate``'s machinery; then each lifting method (naive = depth under every keypoint,
itp-sweep = the thesis' 5 mm sweep, itp = the exact solve) processes it from the session's OpenPose
JSON with the default settings, and the result is compared with the simulator's truth:

- 3D joint error (mm): every valid lifted joint against the true joint centre at the same frame;
  mean and 95th percentile, and separately for joints whose own surface is hidden (occluded: by
  the leather, other fingers, the other hand) and visible;
- position error (mm): the output trajectory (keypoint 5, filtered, resampled) against the true
  keypoint 5 at the same instants (from the exact 60 Hz truth);
- orientation error (deg): geodesic angle between the output rotation and the true hand frame of
  the same kind (the simulator's palm frame for the default palm frame), at the frame times, with
  each hand's constant offset between the two frames' axes removed (``bench_scenes.offset_removed_deg``);
- the thesis' normalised gradient MSE (eq. 5.1-5.3, x 1e-3, Table 7 reports 0.48-2.78) on the
  60 Hz grid.

No alignment is applied: the simulator's camera-frame truth is exact, so these are absolute errors.
The simulator's defaults were not tuned to these results.

    .venv/bin/python scripts/bench_accuracy.py                 # prints the table
    .venv/bin/python scripts/bench_accuracy.py --write-docs    # and writes it into docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

REPO = Path(__file__).resolve().parents[1]

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_scenes import offset_removed_deg, trajectory_at  # noqa: E402

from handtraj.tensorpipe.machine import describe_machine
from handtraj.tensorpipe.evaluate.metrics import geodesic_angles_deg, thesis_gradient_metrics  # noqa: E402
from handtraj.tensorpipe.process import run_process  # noqa: E402
from handtraj.tensorpipe.simulate import load_simulation_config, simulate_session  # noqa: E402

METHODS = ("naive", "itp-sweep", "itp", "fit")
#: overrides of configs/simulate.yaml per noise level ("nominal" = the defaults)
NOISE_LEVELS = {
    "low": {"detector": {"pixel_sigma_px": 0.8, "correlated_sigma_px": 0.6, "outlier": 0.003, "swap": 0.0,
                         "drop_visible": 0.01, "drop_occluded": 0.05, "hand_drop": 0.01},
            "depth": {"noise_at_1m_m": 0.0006, "flying_pixel_probability": 0.5}},
    "nominal": {},
    "high": {"detector": {"pixel_sigma_px": 3.0, "correlated_sigma_px": 2.5, "outlier": 0.03, "swap": 0.03,
                          "drop_visible": 0.05, "drop_occluded": 0.25, "hand_drop": 0.06},
             "depth": {"noise_at_1m_m": 0.0025, "flying_pixel_probability": 0.8, "edge_invalid_probability": 0.15,
                       "invalid_fraction": 0.02}},
}
DOCS = REPO / "docs" / "benchmarks.md"
BEGIN, END = "<!-- accuracy:begin -->", "<!-- accuracy:end -->"




@dataclass
class Truth:
    """The simulator's exact truth (camera frame) and interpolators on the camera clock."""

    data: dict

    @classmethod
    def load(cls, path: Path) -> "Truth":
        return cls(dict(np.load(path)))

    def check(self) -> None:
        """The 60 Hz Vicon-frame truth brought back to the camera reproduces the frame-time truth."""
        d = self.data
        for hand in (0, 1):
            position, rotation, inside = self.on_camera_clock(d["timestamps"], hand)
            gap = np.linalg.norm(position[inside] - d["position"][inside, hand], axis=-1).max()
            angle = geodesic_angles_deg(rotation[inside], d["rotation"][inside, hand]).max()
            if gap > 0.002 or angle > 1.0:
                raise AssertionError(f"truth interpolation is off by {gap * 1000:.1f} mm / {angle:.2f} deg")

    def on_camera_clock(self, t: np.ndarray, hand: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True keypoint 5 ``(N, 3)`` and rotation ``(N, 3, 3)`` (camera frame) at camera times ``t``; inside ``(N,)``."""
        d = self.data
        world_from_camera = d["world_from_camera"]
        R_wc, t_wc = world_from_camera[:3, :3], world_from_camera[:3, 3]
        tv = t + float(d["clock_offset_s"])
        times = d["vicon_times"]
        inside = (tv >= times[0]) & (tv <= times[-1])
        tv = np.clip(tv, times[0], times[-1])
        world = np.stack([np.interp(tv, times, d["vicon_position"][:, hand, k]) for k in range(3)], -1)
        position = (world - t_wc) @ R_wc  # R^T (p - t)
        rotation_world = Slerp(times, Rotation.from_matrix(d["vicon_rotation"][:, hand]))(tv).as_matrix()
        rotation = np.einsum("ji,njk->nik", R_wc, rotation_world)
        return position, rotation, inside


def joint_errors(result, truth: Truth) -> dict:
    points = result.keypoints.points.double().numpy()
    valid = result.keypoints.valid.numpy() & np.isfinite(points).all(-1)
    positions = np.asarray(result.positions)
    true = truth.data["keypoints3d"][positions]
    occluded = truth.data["occluded"][positions]
    error = np.linalg.norm(points - true, axis=-1) * 1000.0
    out = {"valid_joints": float(valid.mean())}
    for name, mask in (("all", valid), ("occluded", valid & occluded), ("visible", valid & ~occluded)):
        e = error[mask]
        out[f"{name}_mean"] = float(e.mean()) if e.size else float("nan")
        out[f"{name}_p95"] = float(np.percentile(e, 95)) if e.size else float("nan")
    return out


def trajectory_errors(result, truth: Truth) -> dict:
    traj = result.trajectories
    t = traj.t.double().numpy()
    position = traj.position.double().numpy()
    rotation = traj.rotation.double().numpy()
    valid = traj.valid.numpy()
    pos_err, rot_err, gradients = [], [], []
    d = truth.data
    for hand in (0, 1):
        true_p, true_R, inside = truth.on_camera_clock(t, hand)
        ok = valid[:, hand] & inside & np.isfinite(position[:, hand]).all(-1)
        pos_err.append(np.linalg.norm(position[ok, hand] - true_p[ok], axis=-1) * 1000.0)
        # orientation at the frame times against the truth's palm frame, offset removed
        positions = np.asarray(result.positions)
        _, r_frames, ok_frames = trajectory_at(traj, d["timestamps"][positions], hand)
        palm = d["palm_rotation"][positions][:, hand]
        rot_err.append(offset_removed_deg(palm[ok_frames], r_frames[ok_frames]))
        # thesis eq. 5.1-5.3 on the 60 Hz grid inside our time span
        grid = d["vicon_times"] - float(d["clock_offset_s"])
        grid = grid[(grid >= t[0]) & (grid <= t[-1])]
        ours = np.stack([np.interp(grid, t[ok], position[ok, hand, k]) for k in range(3)], -1) if ok.sum() > 1 else None
        if ours is None:
            continue
        nearest = np.clip(np.searchsorted(t, grid), 0, len(t) - 1)
        grid_ok = valid[nearest, hand]
        true_grid, _, _ = truth.on_camera_clock(grid, hand)
        metrics = thesis_gradient_metrics(true_grid, ours, grid_ok)
        if metrics["normalised_mse"] is not None:
            gradients.append(metrics["normalised_mse"] * 1e3)
    pos = np.concatenate(pos_err)
    rot = np.concatenate(rot_err)
    return {
        "position_mean": float(pos.mean()) if pos.size else float("nan"),
        "position_p95": float(np.percentile(pos, 95)) if pos.size else float("nan"),
        "orientation_mean": float(rot.mean()) if rot.size else float("nan"),
        "orientation_p95": float(np.percentile(rot, 95)) if rot.size else float("nan"),
        "gradient_nmse_e3": float(np.mean(gradients)) if gradients else float("nan"),
        "valid_samples": float(valid.mean()),
    }


def deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def run(motions, levels, duration_s: float, seed: int, work: Path) -> list[dict]:
    rows = []
    for motion in motions:
        for level in levels:
            overrides = deep_merge({"motion": motion, "hands": 2, "duration_s": duration_s, "seed": seed}, NOISE_LEVELS[level])
            config = load_simulation_config(overrides=overrides)
            session = work / f"{motion}_{level}"
            tick = time.perf_counter()
            sim = simulate_session(session, config)
            sim_s = time.perf_counter() - tick
            truth = Truth.load(sim.truth)
            truth.check()
            occluded = float(truth.data["occluded"].mean())
            for method in METHODS:
                tick = time.perf_counter()
                result = run_process(session, None, keypoints=session / "openpose_json", lifting=method)
                row = {"motion": motion, "noise": level, "method": method, "frames": sim.frames,
                       "occluded_share": occluded, "simulate_s": sim_s, "process_s": time.perf_counter() - tick}
                row.update(joint_errors(result, truth))
                row.update(trajectory_errors(result, truth))
                rows.append(row)
                print(f"{motion:9s} {level:8s} {method:9s} joints {row['all_mean']:6.1f}/{row['all_p95']:6.1f} mm "
                      f"occl {row['occluded_mean']:6.1f} vis {row['visible_mean']:6.1f} | pos {row['position_mean']:6.1f} mm "
                      f"rot {row['orientation_mean']:5.1f} deg | nMSE {row['gradient_nmse_e3']:.2f}e-3", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    head = ("| motion | noise | lifting | joints valid % | joints mean | joints p95 | occluded mean | occluded p95 | visible mean "
            "| trajectory valid % | position mean | position p95 | orientation mean | orientation p95 | gradient nMSE (x1e-3) |")
    lines = [head, "|" + "---|" * 15]
    for r in rows:
        lines.append(
            f"| {r['motion']} | {r['noise']} | {r['method']} | {100 * r['valid_joints']:.0f} | {r['all_mean']:.1f} | {r['all_p95']:.1f} | "
            f"{r['occluded_mean']:.1f} | {r['occluded_p95']:.1f} | {r['visible_mean']:.1f} | {100 * r['valid_samples']:.0f} | {r['position_mean']:.1f} | "
            f"{r['position_p95']:.1f} | {r['orientation_mean']:.1f} | {r['orientation_p95']:.1f} | {r['gradient_nmse_e3']:.2f} |")
    return "\n".join(lines)


def write_docs(text: str) -> None:
    section = f"{BEGIN}\n{text}\n{END}"
    if DOCS.exists():
        current = DOCS.read_text(encoding="utf-8")
        if BEGIN in current and END in current:
            current = current[: current.index(BEGIN)] + section + current[current.index(END) + len(END):]
        else:
            current = current.rstrip() + "\n\n" + section + "\n"
    else:
        current = "# Benchmarks\n\n" + section + "\n"
    DOCS.write_text(current, encoding="utf-8")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--motions", nargs="+", default=["traction", "periodic", "torsion"])
    parser.add_argument("--noise", nargs="+", default=list(NOISE_LEVELS), choices=list(NOISE_LEVELS))
    parser.add_argument("--duration", type=float, default=12.0, help="seconds per simulated session")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=None, help="keep the sessions here (default: a temporary folder)")
    parser.add_argument("--write-docs", action="store_true", help="write the table into docs/benchmarks.md")
    args = parser.parse_args(argv)
    print(f"machine: {describe_machine()}")
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows = run(args.motions, args.noise, args.duration, args.seed, work)
    elapsed = time.perf_counter() - started
    text = table(rows)
    print()
    print(text)
    frames = sorted({r["frames"] for r in rows})
    occl = np.mean([r["occluded_share"] for r in rows])
    command = " ".join(["    .venv/bin/python scripts/bench_accuracy.py"] +
        (["--motions", *args.motions] if args.motions != ["traction", "periodic", "torsion"] else [])
        + (["--noise", *args.noise] if args.noise != list(NOISE_LEVELS) else [])
        + (["--duration", str(args.duration)] if args.duration != 12.0 else [])
        + (["--seed", str(args.seed)] if args.seed != 0 else []) + ["--write-docs"])
    if args.write_docs:
        write_docs(
            "## Accuracy on simulated inspections\n\n"
            "Errors of `tensorpipe process` (default settings, keypoints from the session's OpenPose JSON) against the "
            "simulator's exact truth, per movement (two moving hands), noise level and lifting method. Joint errors in mm "
            "over all valid lifted joints, split by whether the joint's own surface was hidden in the depth image; "
            "position (keypoint 5) in mm of the filtered, resampled output trajectory (absolute, no alignment) and its "
            "orientation in degrees at the frame times against the simulator's palm frame, each hand's constant offset "
            "between the two frames' axes removed; the thesis' normalised gradient MSE (eq. 5.3, Table 7: 0.48-2.78) "
            "on the 60 Hz grid. The simulator's defaults (`configs/simulate.yaml`) were "
            "not tuned to these numbers.\n\n"
            f"Sessions: {args.duration:g} s each, {frames[0]}-{frames[-1]} stored frames (30 fps device, ~13 fps stored), "
            f"seed {args.seed}; {100 * occl:.0f}% of joint-frames occluded. Machine: {describe_machine()}; whole run "
            f"{elapsed:.0f} s. `nan`: no valid output sample to compare (every frame refused).\n\n"
            f"Regenerate:\n\n{command}\n\n{text}\n")
        print(f"\nwrote {DOCS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
