"""Lifting and trajectory accuracy on a fixed set of scenes as hard as real hands and real motion.

Scenes (every one seeded, generated once and cached under ``--work``; 2 moving hands, nominal
noise of configs/simulate.yaml, each simulated person with their own bone proportions):

- ``traction``, ``periodic``, ``torsion``: the thesis' slow inspections, leather between the hands;
- ``flap``, ``grab``, ``clap``, ``shake``: fast free-hand motion (2.5-5 Hz wrist flaps and shakes,
  1.5-3 Hz grabs and claps), no leather;
- ``periodic-0.6m``, ``periodic-1.0m``, ``periodic-1.5m``: the distance sweep;
- ``traction-low-0.95m``, ``periodic-low-0.95m``: hands at 0.95 m with the ``low`` noise level
  (sub-pixel to 1 px detector noise, half the ToF noise): the regime of a good detector close up;
- ``leap-*``: the five real Leap Motion recordings (real motion and real finger proportions of a
  real hand, one hand) in front of the simulated Kinect at 1.2 m (``tensorpipe simulate --leap``);
  ``leap-confidence-demo-low``, ``leap-brian-low``: two of them at the ``low`` noise level, real
  motion in the held-out set's regime; ``leap-confidence-demo-poses``, ``leap-brian-poses``: the
  same two as sets of single poses (``leap.shuffle``: each frame a pose from anywhere in the
  recording, no motion between frames) at 0.95 m and the ``low`` level, the regime of an annotated
  pose set (their trajectory columns measure nothing real: the poses do not form a motion).

For each lifting method named on the command line (passed through to ``tensorpipe process
--lifting`` unchanged; a name the pipeline rejects gives an "unavailable" row) the session is
processed from its OpenPose JSON with the default settings and scored against the exact truth
(``ground_truth/truth.npz``), over the hands present:

- joints: MPJPE (mm) mean and p95 of visible and of occluded joints (the truth's ``occluded``: the
  joint's own skin is not what the camera sees), and the mean over all joints;
- bones: per-bone error (%) of ``metadata.json``'s bone lengths against the person's true bones,
  mean over the bones and the worst bone;
- ms/frame/hand: wall time of the whole ``process`` run over frames x hands present;
- trajectory: position error (mm) of the output trajectory (interpolated at the frame times)
  against the true keypoint 5, next to the per-frame error of the lifted keypoint 5, and their
  ratio (below 1: the smoother beats its input); orientation error (deg, median and p95) of the
  output rotation against the truth's palm frame (the simulator's hand frame, or the Leap
  sensor's own palm normal and direction) with each hand's constant offset removed (the output
  frame's axes are a different convention).

    .venv/bin/python scripts/bench_scenes.py                       # naive itp itp-sweep, all scenes
    .venv/bin/python scripts/bench_scenes.py naive itp --scenes flap leap-pinch
    .venv/bin/python scripts/bench_scenes.py naive itp --write-docs
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]

from handtraj.kernels.hand_model import KEYPOINT_NAMES, NUM_KEYPOINTS  # noqa: E402
from handtraj.tensorpipe.config import ConfigError  # noqa: E402
from handtraj.tensorpipe.evaluate.metrics import geodesic_angles_deg  # noqa: E402
from handtraj.tensorpipe.machine import describe_machine  # noqa: E402
from handtraj.tensorpipe.process import run_process  # noqa: E402
from handtraj.tensorpipe.process.outputs import read_metadata  # noqa: E402
from handtraj.tensorpipe.simulate import load_simulation_config, simulate_session  # noqa: E402
from handtraj.tensorpipe.simulate.config import NOISE_LEVELS, merge_overrides  # noqa: E402

METHODS = ("naive", "itp", "itp-sweep")
#: name -> overrides of configs/simulate.yaml (seeds fixed: each scene is its own person)
SYNTHETIC = {
    "traction": {"motion": "traction", "seed": 101},
    "periodic": {"motion": "periodic", "seed": 102},
    "torsion": {"motion": "torsion", "seed": 103},
    "flap": {"motion": "flap", "seed": 104},
    "grab": {"motion": "grab", "seed": 105},
    "clap": {"motion": "clap", "seed": 106},
    "shake": {"motion": "shake", "seed": 107},
    "periodic-0.6m": {"motion": "periodic", "seed": 108, "scene": {"distance_m": 0.6}},
    "periodic-1.0m": {"motion": "periodic", "seed": 109, "scene": {"distance_m": 1.0}},
    "periodic-1.5m": {"motion": "periodic", "seed": 110, "scene": {"distance_m": 1.5}},
    # the held-out set's regime (hands at 0.95 m, a detector's 1-2 px): low noise (NOISE_LEVELS["low"])
    "traction-low-0.95m": {"motion": "traction", "seed": 111, "scene": {"distance_m": 0.95}, "noise": "low"},
    "periodic-low-0.95m": {"motion": "periodic", "seed": 112, "scene": {"distance_m": 0.95}, "noise": "low"},
}
LEAP = ("confidence-demo", "brian", "test-paddle-rightwards", "pinch", "HandSplay-110fps")
#: Leap recordings also at the held-out set's noise regime (a detector's 1-2 px: the low level), real motion
LEAP_LOW = ("confidence-demo", "brian")
#: ... and as a set of single poses (leap.shuffle: each frame a pose from anywhere in the recording,
#: no motion between frames) at 0.95 m, low noise: the regime of an annotated pose set
LEAP_POSES = ("confidence-demo", "brian")
SCENES = (list(SYNTHETIC) + [f"leap-{name}" for name in LEAP] + [f"leap-{name}-low" for name in LEAP_LOW]
          + [f"leap-{name}-poses" for name in LEAP_POSES])
DOCS = REPO / "docs" / "benchmarks.md"
BEGIN, END = "<!-- scenes:begin -->", "<!-- scenes:end -->"


def leap_folder() -> Path:
    """``$HANDTRAJ_SHARED_DATA/leap-recordings``, else ``shared/data`` beside or above the checkout."""
    env = os.environ.get("HANDTRAJ_SHARED_DATA")
    candidates = [Path(env)] if env else [REPO.parent / "shared" / "data", REPO.parents[1] / "shared" / "data"]
    for base in candidates:
        if (base / "leap-recordings").is_dir():
            return base / "leap-recordings"
    return candidates[0] / "leap-recordings"


def _percentile(e: np.ndarray, q: float) -> float:
    return float(np.percentile(e, q)) if e.size else float("nan")


def _mean(e: np.ndarray) -> float:
    return float(e.mean()) if e.size else float("nan")


def trajectory_at(traj, times: np.ndarray, hand: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The output trajectory of ``hand`` at ``times``: position ``(T, 3)``, rotation ``(T, 3, 3)``, ok ``(T,)``.

    Linear in position and geodesic in rotation between the two samples around each time; only
    where both are valid (never across a gap).
    """
    t = traj.t.double().numpy()
    position = traj.position.double().numpy()[:, hand]
    rotation = traj.rotation.double().numpy()[:, hand]
    valid = traj.valid.numpy()[:, hand] & np.isfinite(position).all(-1) & np.isfinite(rotation).all((-1, -2))
    hi = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    lo = hi - 1
    ok = valid[lo] & valid[hi] & (times >= t[0]) & (times <= t[-1])
    w = np.clip((times - t[lo]) / np.maximum(t[hi] - t[lo], 1e-12), 0, 1)
    p = (1 - w)[:, None] * position[lo] + w[:, None] * position[hi]
    r_lo = Rotation.from_matrix(np.where(ok[:, None, None], rotation[lo], np.eye(3)))
    r_hi = Rotation.from_matrix(np.where(ok[:, None, None], rotation[hi], np.eye(3)))
    r = (r_lo * Rotation.from_rotvec((r_lo.inv() * r_hi).as_rotvec() * w[:, None])).as_matrix()
    return p, r, ok


def offset_removed_deg(truth: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """Geodesic error (deg) after the best constant rotation ``M``: ``angle(truth @ M, estimate)``.

    ``M`` is the chordal mean of ``truth^T estimate`` (projection of their sum onto SO(3)).
    """
    if not len(truth):
        return np.zeros(0)
    u, _, vt = np.linalg.svd(np.einsum("nji,njk->ik", truth, estimate))
    m = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    return geodesic_angles_deg(truth @ m, estimate)


def score(result, truth: dict, metadata: dict, seconds: float) -> dict:
    positions = np.asarray(result.positions)
    present = truth.get("present", np.ones(2, dtype=bool)).astype(bool)
    points = result.keypoints.points.double().numpy()
    true = truth["keypoints3d"][positions]
    valid = result.keypoints.valid.numpy() & np.isfinite(points).all(-1) & np.isfinite(true).all(-1) & present[None, :, None]
    occluded = truth["occluded"][positions]
    error = np.linalg.norm(np.nan_to_num(points - true), axis=-1) * 1000.0
    row = {"frames": len(positions), "hands": int(present.sum())}
    for name, mask in (("vis", valid & ~occluded), ("occ", valid & occluded), ("all", valid)):
        row[f"{name}_mean"], row[f"{name}_p95"] = _mean(error[mask]), _percentile(error[mask], 95)
    row["valid"] = float(valid[:, present].mean())
    # bones: the one table metadata.json reports against each present hand's true bones
    used = metadata["bone_lengths"]["per_keypoint_m"]
    est = np.array([np.nan] + [used[KEYPOINT_NAMES[j]] for j in range(1, NUM_KEYPOINTS)], dtype=float)
    bone_err = np.concatenate([100 * np.abs(est[1:] - truth["bone_lengths"][h, 1:]) / truth["bone_lengths"][h, 1:]
                               for h in np.flatnonzero(present)])
    row["bone_mean"], row["bone_max"] = _mean(bone_err), float(np.max(bone_err))
    row["ms_per_frame_hand"] = 1000.0 * seconds / max(len(positions) * int(present.sum()), 1)
    # trajectory against the truth at the frame times; the lifting's keypoint 5 at the same frames
    times = truth["timestamps"][positions]
    pos_err, kp5_err, ori_err = [], [], []
    for hand in np.flatnonzero(present):
        p, r, ok = trajectory_at(result.trajectories, times, hand)
        ok &= np.isfinite(true[:, hand, 5]).all(-1)
        pos_err.append(np.linalg.norm(p[ok] - true[ok, hand, 5], axis=-1) * 1000.0)
        kp5_err.append(error[valid[:, hand, 5], hand, 5])
        palm = truth["palm_rotation"][positions][:, hand]
        ori_err.append(offset_removed_deg(palm[ok], r[ok]))
    pos, kp5, ori = np.concatenate(pos_err), np.concatenate(kp5_err), np.concatenate(ori_err)
    row["traj_mm"], row["kp5_mm"] = _mean(pos), _mean(kp5)
    row["ratio"] = row["traj_mm"] / row["kp5_mm"] if kp5.size and pos.size else float("nan")
    row["ori_median"], row["ori_p95"] = (float(np.median(ori)), _percentile(ori, 95)) if ori.size else (float("nan"),) * 2
    row["traj_valid"] = float(pos.size / max(len(times) * int(present.sum()), 1))
    return row


def run_method(session: Path, out: Path, method: str) -> dict | None:
    """Process ``session`` with ``--lifting method`` and score it; None when the method is unknown."""
    truth = dict(np.load(session / "ground_truth" / "truth.npz"))
    tick = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = run_process(session, out, keypoints=session / "openpose_json", lifting=method, force=True)
    except ConfigError as exc:
        print(f"# {method}: unavailable ({exc})", file=sys.stderr)
        return None
    seconds = time.perf_counter() - tick
    return score(result, truth, read_metadata(out), seconds)


HEADER = ("scene", "lifting", "frames", "vis mean", "vis p95", "occ mean", "occ p95", "all mean", "bone err % mean / max",
          "ms/frame/hand", "traj pos mm", "kp5 per-frame mm", "traj / kp5", "ori median deg", "ori p95 deg", "traj valid %")


def row_text(scene: str, method: str, r: dict | None) -> str:
    if r is None:
        return f"| {scene} | {method} | " + " | ".join(["unavailable"] + ["-"] * (len(HEADER) - 3)) + " |"
    return (f"| {scene} | {method} | {r['frames']} | {r['vis_mean']:.1f} | {r['vis_p95']:.1f} | {r['occ_mean']:.1f} | "
            f"{r['occ_p95']:.1f} | {r['all_mean']:.1f} | {r['bone_mean']:.1f} / {r['bone_max']:.0f} | "
            f"{r['ms_per_frame_hand']:.1f} | {r['traj_mm']:.1f} | {r['kp5_mm']:.1f} | {r['ratio']:.2f} | "
            f"{r['ori_median']:.1f} | {r['ori_p95']:.1f} | {100 * r['traj_valid']:.0f} |")


def write_docs(text: str) -> None:
    section = f"{BEGIN}\n{text}\n{END}"
    current = DOCS.read_text(encoding="utf-8") if DOCS.exists() else "# Benchmarks\n"
    if BEGIN in current and END in current:
        current = current[: current.index(BEGIN)] + section + current[current.index(END) + len(END):]
    else:
        current = current.rstrip() + "\n\n" + section + "\n"
    DOCS.write_text(current, encoding="utf-8")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("methods", nargs="*", default=list(METHODS),
                        help="lifting methods, passed to `tensorpipe process --lifting` as they are")
    parser.add_argument("--scenes", nargs="+", default=SCENES, choices=SCENES)
    parser.add_argument("--duration", type=float, default=8.0, help="seconds per synthetic scene (Leap: the recording)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_scenes"), help="scene cache and outputs")
    parser.add_argument("--write-docs", action="store_true", help="write the table into docs/benchmarks.md")
    args = parser.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    leap_dir = leap_folder()
    machine = describe_machine()
    print(f"machine: {machine}")
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    print(lines[0]), print(lines[1])
    for scene in args.scenes:
        name = scene if scene.startswith("leap-") else f"{scene}_{args.duration:g}s"
        session = scene_session(scene, args.work / "scenes" / name, args.duration, leap_dir)
        for method in args.methods:
            row = run_method(session, args.work / "out" / f"{session.name}_{method}", method)
            lines.append(row_text(scene, method, row))
            print(lines[-1], flush=True)
    text = "\n".join(lines)
    if args.write_docs:
        command = " ".join([".venv/bin/python scripts/bench_scenes.py", *args.methods]
                           + (["--scenes", *args.scenes] if args.scenes != SCENES else [])
                           + (["--duration", f"{args.duration:g}"] if args.duration != 8.0 else []) + ["--write-docs"])
        write_docs(
            "## Accuracy on scenes as hard as real hands (`scripts/bench_scenes.py`)\n\n"
            "Per scene and lifting method: joint error (mm) of visible and occluded joints, bone-length error of the "
            "lengths the run used (metadata.json) against the person's true bones, time per frame and hand of the "
            "whole `process` run (one torch thread, its default), and the output trajectory against the truth at the frame times: position against "
            "the true keypoint 5 next to the lifting's own per-frame error of keypoint 5, orientation against the "
            "truth's palm frame with each hand's constant offset removed. Synthetic scenes: 2 moving hands, "
            f"{args.duration:g} s, nominal noise (`*-low-0.95m`: the low level at 0.95 m), each its own person (per-bone "
            "proportions); `leap-*`: real Leap "
            "Motion recordings (one real hand) at 1.2 m, the Kinect 35 deg above the hand (`leap:` in configs/simulate.yaml), "
            "`leap-*-low` at the low noise level, `leap-*-poses` as sets of single poses (each frame a pose from "
            "anywhere in the recording, `leap.shuffle`) at 0.95 m and the low level (their trajectory columns "
            "measure nothing real). "
            "See the script's docstring for the scene list.\n\n"
            f"Machine: {machine} (shared with other jobs while measured; times are indicative).\n\n"
            f"    {command}\n\n" + text)
    return 0


def scene_session(scene: str, session: Path, duration_s: float, leap_dir: Path) -> Path:
    """The scene's session at ``session`` (simulated once; an unfinished one is simulated again)."""
    session.parent.mkdir(parents=True, exist_ok=True)
    if (session / "ground_truth" / "truth.npz").exists():
        return session
    if session.exists():  # an interrupted run of this script left it: it is ours to redo
        shutil.rmtree(session)
    tick = time.perf_counter()
    if scene.startswith("leap-"):
        name, variant = scene[5:], ""
        for suffix in ("-low", "-poses"):
            if name.endswith(suffix):
                name, variant = name[:-len(suffix)], suffix
        path = leap_dir / f"{name}.json.lz"
        if not path.exists():
            raise FileNotFoundError(f"Leap recording {path} not found (set HANDTRAJ_SHARED_DATA)")
        overrides = {"seed": 200 + LEAP.index(name) + {"": 0, "-low": 50, "-poses": 70}[variant]}
        if variant == "-poses":
            overrides["leap"] = {"shuffle": True, "distance_m": 0.95}
        config = load_simulation_config(overrides=merge_overrides(NOISE_LEVELS["low"], overrides) if variant else overrides)
        result = simulate_session(session, config, leap=path)
    else:
        settings = dict(SYNTHETIC[scene])
        noise = NOISE_LEVELS[settings.pop("noise", "nominal")]
        config = load_simulation_config(overrides=merge_overrides(noise, {"hands": 2, "duration_s": duration_s, **settings}))
        result = simulate_session(session, config)
    print(f"# simulated {scene}: {result.frames} frames in {time.perf_counter() - tick:.0f} s", file=sys.stderr, flush=True)
    return session


if __name__ == "__main__":
    sys.exit(main())
