"""Accuracy of the 3D lifting (naive / itp-sweep / itp) over several simulated recordings.

For every setting a session is simulated with ``tensorpipe simulate`` (cached under ``--work``),
processed from its OpenPose JSON with each lifting method and the default settings, and compared
with the simulator's exact truth (``ground_truth/truth.npz``):

- per-joint 3D error (mm), mean and p95, over valid joints, split by the truth's ``occluded`` flag;
- lifted: fraction of detected keypoints (finite pixel, confidence > 0) that were lifted;
- traj: fraction of frames whose raw trajectory sample is valid (keypoint 5 and triple 0, 9, 12);
- pos / ori: position RMSE (mm) and orientation error (mean deg, constant offset removed) from
  ``tensorpipe evaluate`` with the true clock offset, both hands pooled by samples;
- clock: the offset ``tensorpipe evaluate`` estimates on its own (s) and whether it is within
  0.1 s of the truth.

    .venv/bin/python scripts/bench_lifting.py                      # all settings, all methods
    .venv/bin/python scripts/bench_lifting.py --settings periodic  # one setting
    .venv/bin/python scripts/bench_lifting.py --settings --synthetic   # only the exact synthetic scenes
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "handtraj.tensorpipe.cli"]

from handtraj.tensorpipe.evaluate.evaluation import evaluate_output  # noqa: E402
from handtraj.tensorpipe.process import run_process  # noqa: E402

#: name -> extra ``tensorpipe simulate`` options (every setting: 2 moving hands, 15 s)
SETTINGS = {
    "periodic": ["--motion", "periodic", "--seed", "0"],
    "traction": ["--motion", "traction", "--seed", "1"],
    "torsion": ["--motion", "torsion", "--seed", "2"],
    "periodic-s3": ["--motion", "periodic", "--seed", "3"],
    "near-1.0m": ["--motion", "periodic", "--seed", "4", "--distance", "1.0"],
    "far-1.8m": ["--motion", "traction", "--seed", "5", "--distance", "1.8"],
    "pixel-noise-3": ["--motion", "periodic", "--seed", "6", "--pixel-noise", "3.0"],
    "leather-0.45": ["--motion", "torsion", "--seed", "7", "--leather-height", "0.45"],
}
METHODS = ("naive", "itp-sweep", "itp")
#: exact synthetic scenes of tests/process/synthetic.py: name -> (occluder_row, pixel_noise)
SYNTHETIC = {"clean": (None, 0.0), "plate": (200, 0.0), "noise-1.5px": (None, 1.5), "plate+noise": (200, 1.5)}


def synthetic(work: Path, config: Path | None, methods) -> None:
    """The exact scenes of the process tests (spheres, no palm, no sensor noise): joint errors."""
    sys.path.insert(0, str(REPO / "tests" / "process"))
    from synthetic import make_scene, render_depth, write_scene_session  # noqa: E402
    from handtraj.kernels.camera import PinholeCamera  # noqa: E402

    scene = make_scene(frames=45, seed=0)
    camera = PinholeCamera.thesis_kinect_v2()
    print("\n| synthetic scene | method | vis mean | vis p95 | occ mean | occ p95 | lifted |")
    print("|---|---|---|---|---|---|---|")
    for name, (row, noise) in SYNTHETIC.items():
        session = work / f"synthetic_{name}"
        if not session.exists():
            write_scene_session(session, scene, occluder_row=row, pixel_noise=noise)
        # occluded: the plate is nearer than the joint along its pixel
        occluded = np.zeros(scene.points.shape[:3], dtype=bool)
        if row is not None:
            for f in range(len(scene.t)):
                depth = render_depth(scene.points[f], camera, row)
                u, v = np.rint(scene.uv[f, ..., 0]).astype(int), np.rint(scene.uv[f, ..., 1]).astype(int)
                occluded[f] = depth[v.clip(0, camera.height - 1), u.clip(0, camera.width - 1)] < scene.points[f, ..., 2] - 0.02
        for method in methods:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = run_process(session, None, lifting=method, config=config)
            points = result.keypoints.points.numpy()
            valid = result.keypoints.valid.numpy()
            error = np.linalg.norm(points - scene.points, axis=-1) * 1000
            cells = []
            for mask in (valid & ~occluded, valid & occluded):
                e = error[mask]
                cells += [f"{e.mean():.1f}", f"{np.percentile(e, 95):.1f}"] if e.size else ["-", "-"]
            print(f"| {name} | {method} | {' | '.join(cells)} | {valid.mean():.2f} |", flush=True)


def simulate(work: Path, name: str, duration: float) -> Path:
    session = work / f"session_{name}_{duration:g}s"
    if not (session / "ground_truth" / "truth.npz").exists():
        cmd = [*CLI, "simulate", "--hands", "2", "--duration", str(duration), "--out", str(session), *SETTINGS[name]]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, cwd=REPO)
    return session


def joint_metrics(session: Path, out: Path) -> dict[str, float]:
    truth = np.load(session / "ground_truth" / "truth.npz")
    ours = np.load(out / "keypoints3d.npz")
    error = np.linalg.norm(ours["keypoints"] - truth["keypoints3d"], axis=-1) * 1000.0
    valid = ours["valid"]
    occluded = truth["occluded"]
    detected = np.isfinite(ours["uv"][..., :2]).all(-1) & (ours["uv"][..., 2] > 0)
    row = {}
    for label, mask in (("vis", valid & ~occluded), ("occ", valid & occluded)):
        e = error[mask]
        row[f"{label}_mean"] = float(e.mean()) if e.size else float("nan")
        row[f"{label}_p95"] = float(np.percentile(e, 95)) if e.size else float("nan")
    row["lifted"] = float((valid & detected).sum() / max(detected.sum(), 1))
    row["traj"] = float(ours["raw_valid"].mean())
    row["true_offset"] = float(truth["clock_offset_s"])
    return row


def trajectory_metrics(session: Path, out: Path, offset: float | None) -> dict[str, float]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = evaluate_output(out, session / "ground_truth" / "vicon.csv", time_offset_s=offset,
                                 plots_dir=False, write=False)
    pos, ori, n = 0.0, 0.0, 0
    for hand in report["hands"].values():
        samples = hand["position"]["samples"]
        if not samples:
            continue
        pos += hand["position"]["rmse_mm"] ** 2 * samples
        ori += hand["orientation"]["offset_removed"]["mean_deg"] * samples
        n += samples
    return {"pos": (pos / n) ** 0.5 if n else float("nan"), "ori": ori / n if n else float("nan"),
            "offset": float(report["clock"]["offset_s"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settings", nargs="*", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_lifting"))
    parser.add_argument("--config", type=Path, default=None, help="processing YAML laid over the defaults")
    parser.add_argument("--synthetic", action="store_true", help="also the exact scenes of tests/process/synthetic.py")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    print(f"# machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}, python {platform.python_version()}; config: {args.config or 'defaults'}")
    header = ("setting", "method", "vis mean", "vis p95", "occ mean", "occ p95", "lifted", "traj", "pos mm",
              "ori deg", "clock s (true)")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    totals: dict[str, list[dict]] = {m: [] for m in args.methods}
    for name in args.settings:
        session = simulate(args.work, name, args.duration)
        for method in args.methods:
            out = args.work / f"out_{name}_{method}"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                run_process(session, out, keypoints=session / "openpose_json", lifting=method, force=True,
                            config=args.config)
            row = joint_metrics(session, out)
            row.update(trajectory_metrics(session, out, row["true_offset"]))
            row["est_offset"] = trajectory_metrics(session, out, None)["offset"]
            totals[method].append(row)
            ok = "ok" if abs(row["est_offset"] - row["true_offset"]) < 0.1 else "WRONG"
            print(f"| {name} | {method} | {row['vis_mean']:.1f} | {row['vis_p95']:.1f} | {row['occ_mean']:.1f} | "
                  f"{row['occ_p95']:.1f} | {row['lifted']:.2f} | {row['traj']:.2f} | {row['pos']:.1f} | "
                  f"{row['ori']:.1f} | {row['est_offset']:.2f} ({row['true_offset']:.2f}) {ok} |", flush=True)
    for method, rows in totals.items():
        if not rows:
            continue
        mean = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0] if k not in ("offset", "est_offset", "true_offset")}
        right = sum(abs(r["est_offset"] - r["true_offset"]) < 0.1 for r in rows)
        print(f"| **mean** | {method} | {mean['vis_mean']:.1f} | {mean['vis_p95']:.1f} | {mean['occ_mean']:.1f} | "
              f"{mean['occ_p95']:.1f} | {mean['lifted']:.2f} | {mean['traj']:.2f} | {mean['pos']:.1f} | "
              f"{mean['ori']:.1f} | {right}/{len(rows)} right |")
    if args.synthetic:
        synthetic(args.work, args.config, args.methods)


if __name__ == "__main__":
    main()
