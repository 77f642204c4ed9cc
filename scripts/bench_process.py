"""Speed and accuracy of ``tensorpipe process``: per stage, whole command vs reading the files, 1k-100k frames.

Speed (default): for every size N a session of N frames is made from a base of rendered frames of
the exact synthetic scene (``tests/process/synthetic.py``; sessions above the base size list the
base frames' files cyclically in frames.csv, so their files are page-cache warm: this measures
compute and memory scaling, not disk). Each size runs in a child process so its peak memory (max
RSS) is its own. Printed per size: frames/s of every stage (load, sample, lift, orientation,
resample, filter, upsample), of the whole ``run_process`` and of just reading the session's depth
files (``np.load`` every ``.npy``, the least any processing must do) and JPGs.

Figures (``--figures``): on the synthetic scene with the finger tips behind an occluding plate
(thesis Figure 39) and 1 px keypoint noise: per-joint 3D error of naive / itp-sweep / itp;
position and orientation error of the output trajectory (zero-phase vs causal filter) against
the exact trajectory; the phase lag of causal vs zero-phase filtering in ms.

    .venv/bin/python scripts/bench_process.py --sizes 1000 10000 100000
    .venv/bin/python scripts/bench_process.py --figures
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "process"))  # the exact synthetic scene lives with the tests

from synthetic import make_scene, write_scene_session  # noqa: E402

from handtraj.tensorpipe.machine import describe_machine
from handtraj.tensorpipe.process.filters import lowpass, lowpass_masked, smooth_quaternions  # noqa: E402
from handtraj.kernels.hand_model import KEYPOINT_NAMES  # noqa: E402
from handtraj.kernels.orientation import (  # noqa: E402
    frames_from_keypoints,
    quaternion_to_rotation,
    rotation_angle_between,
    rotation_to_quaternion,
)
from handtraj.kernels.resample import resample_positions, resample_rotations, segments, uniform_clock  # noqa: E402




def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ---------------------------------------------------------------------------- sessions
def base_session(work: Path, frames: int) -> Path:
    path = work / f"base_{frames}"
    if not (path / "session.json").exists():
        if path.exists():
            shutil.rmtree(path)
        write_scene_session(path, make_scene(frames=frames, seed=0), pixel_noise=0.5)
    return path


def sized_session(work: Path, base: Path, frames: int) -> Path:
    """A session of ``frames`` rows whose files are the base frames, listed cyclically."""
    from handtraj.tensorpipe.keypoints.store import load_keypoints, write_keypoints

    lines = (base / "frames.csv").read_text().splitlines()
    header, rows = lines[0], [line.split(",") for line in lines[1:]]
    if frames <= len(rows):
        return base
    path = work / f"cyclic_{frames}"
    if (path / "keypoints").exists():
        return path
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    os.symlink(base / "frames", path / "frames")
    manifest = json.loads((base / "session.json").read_text())
    manifest.update(frame_count=frames, ended_cleanly=True)
    (path / "session.json").write_text(json.dumps(manifest, indent=1))
    t0 = float(rows[0][1])
    rng = np.random.default_rng(1)
    stamps = t0 + np.cumsum(np.full(frames, 1 / 15.0) * (1 + 0.2 * rng.uniform(-1, 1, frames)))
    with open(path / "frames.csv", "w") as fh:
        fh.write(header + "\n")
        for i in range(frames):
            row = rows[i % len(rows)]
            fh.write(f"{i},{stamps[i]:.6f},{row[2]},{row[3]}\n")
    keypoints = load_keypoints(base).keypoints.numpy()
    write_keypoints(path, keypoints[np.arange(frames) % len(rows)], np.arange(frames), "synthetic", {"cyclic_of": str(base)})
    return path


# ---------------------------------------------------------------------------- one size (child process)
def bench_one(session_dir: Path, out_dir: Path, read_frames: int) -> dict:
    from handtraj.tensorpipe.config import load_processing_config
    from handtraj.tensorpipe.keypoints.store import load_keypoints
    from handtraj.tensorpipe.process.pipeline import _gather_keypoints, lift_measured, measure_session_depths, run_process
    from handtraj.tensorpipe.session import Session

    baseline_mb = peak_rss_mb()
    cfg = load_processing_config()
    timings: dict[str, float] = {}

    tick = time.perf_counter()
    session = Session.open(session_dir)
    keypoint_set = load_keypoints(session_dir, session=session)
    order = np.argsort(session.timestamps, kind="stable")
    keypoints = _gather_keypoints(keypoint_set, len(session), order, "bench")
    timings["load"] = time.perf_counter() - tick
    frames = len(session)

    tick = time.perf_counter()
    measured, _ = measure_session_depths(session, order, keypoints, cfg, torch.device("cpu"), torch.float64)
    timings["sample"] = time.perf_counter() - tick

    tick = time.perf_counter()
    uv, confidence = keypoints[..., :2].double(), keypoints[..., 2].double()
    lifted = lift_measured(uv, measured, confidence, session.camera, cfg)
    timings["lift"] = time.perf_counter() - tick

    tick = time.perf_counter()
    R, rvalid = frames_from_keypoints(lifted.points, cfg.trajectory.orientation_keypoints)
    q = rotation_to_quaternion(R)
    timings["orientation"] = time.perf_counter() - tick

    t = torch.from_numpy(session.timestamps[order].astype(np.float64))
    valid = (lifted.valid[:, :, 5] & rvalid).movedim(0, 1)
    position = lifted.points[:, :, 5].movedim(0, 1)
    clock = uniform_clock(float(t[0]), float(t[-1]), 15.0)
    tick = time.perf_counter()
    pu, vu, _ = resample_positions(t, position, valid, clock, 0.3)
    qu, _, _ = resample_rotations(t, q.movedim(0, 1), valid, clock, 0.3)
    timings["resample"] = time.perf_counter() - tick

    tick = time.perf_counter()
    pf = lowpass_masked(pu, vu, 15.0)
    qf = smooth_quaternions(qu, vu, 15.0)
    timings["filter"] = time.perf_counter() - tick

    out_clock = uniform_clock(float(clock[0]), float(clock[-1]), 100.0)
    tick = time.perf_counter()
    resample_positions(clock, pf, vu, out_clock, 1 / 15.0 + 1e-6)
    resample_rotations(clock, qf, vu, out_clock, 1 / 15.0 + 1e-6)
    timings["upsample"] = time.perf_counter() - tick
    del lifted, measured

    tick = time.perf_counter()
    result = run_process(session_dir, out_dir)
    timings["process"] = time.perf_counter() - tick
    process_peak = peak_rss_mb()

    count = min(read_frames, frames)
    tick = time.perf_counter()
    for i in range(count):
        np.load(session.file(i, "depth"), allow_pickle=False)
    timings["read_depth_per_frame"] = (time.perf_counter() - tick) / count
    tick = time.perf_counter()
    for i in range(min(count, 1000)):
        session.rgb(i)
    timings["read_rgb_per_frame"] = (time.perf_counter() - tick) / min(count, 1000)
    return {
        "frames": frames, "timings_s": timings, "baseline_rss_mb": baseline_mb, "peak_rss_mb": process_peak,
        "valid_fraction": [result.metadata["counts"][h]["valid_fraction"] for h in ("left", "right")],
    }


def speed(args) -> None:
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    base = base_session(work, args.base_frames)
    print(f"machine: {describe_machine()}")
    print(f"base: {args.base_frames} rendered frames in {base}; larger sessions list them cyclically (page-cache warm)\n")
    header = (f"{'frames':>8} {'load':>9} {'sample':>9} {'lift':>9} {'orient':>9} {'resample':>9} {'filter':>9} "
              f"{'upsample':>9} {'process':>9} {'read dep':>9} {'read rgb':>9} {'time s':>8} {'peak MB':>8} {'x read':>7}")
    print("frames/s per stage (read dep = np.load of every depth .npy; read rgb = JPG decode); "
          "x read = process time / time to np.load every depth file")
    print(header)
    for size in args.sizes:
        session = sized_session(work, base, size)
        out = work / f"out_{size}"
        if out.exists():
            shutil.rmtree(out)
        child = subprocess.run(
            [sys.executable, __file__, "--child", str(session), str(out), str(args.read_frames)],
            capture_output=True, text=True, check=False,
        )
        if child.returncode != 0:
            print(f"{size:>8} failed: {child.stderr[-2000:]}")
            continue
        data = json.loads(child.stdout.strip().splitlines()[-1])
        n, tm = data["frames"], data["timings_s"]
        rate = {k: n / v if v > 0 else float("inf") for k, v in tm.items() if not k.startswith("read")}
        read_depth_rate = 1 / tm["read_depth_per_frame"]
        read_rgb_rate = 1 / tm["read_rgb_per_frame"]
        ratio = tm["process"] / (n * tm["read_depth_per_frame"])
        print(f"{n:>8} {rate['load']:>9.0f} {rate['sample']:>9.0f} {rate['lift']:>9.0f} {rate['orientation']:>9.0f} "
              f"{rate['resample']:>9.0f} {rate['filter']:>9.0f} {rate['upsample']:>9.0f} {rate['process']:>9.0f} "
              f"{read_depth_rate:>9.0f} {read_rgb_rate:>9.0f} {tm['process']:>8.2f} {data['peak_rss_mb']:>8.0f} {ratio:>7.2f}")
        shutil.rmtree(out, ignore_errors=True)


# ---------------------------------------------------------------------------- figures
def delay_seconds(reference: np.ndarray, delayed: np.ndarray, rate_hz: float, max_lag_s: float = 1.5) -> float:
    """Lag of ``delayed`` behind ``reference`` (cross-correlation peak, parabolic refinement)."""
    reference = reference - reference.mean()
    delayed = delayed - delayed.mean()
    lags = np.arange(-int(max_lag_s * rate_hz), int(max_lag_s * rate_hz) + 1)
    n = len(reference)
    scores = np.array([np.dot(reference[max(0, -l): n - max(0, l)], delayed[max(0, l): n - max(0, -l)]) for l in lags])
    k = int(np.argmax(scores))
    offset = 0.0
    if 0 < k < len(lags) - 1:
        a, b, c = scores[k - 1], scores[k], scores[k + 1]
        offset = 0.5 * (a - c) / (a - 2 * b + c)
    return (lags[k] + offset) / rate_hz


def longest_run_delay(reference: np.ndarray | None, delayed: np.ndarray, rate_hz: float = 100.0) -> float:
    """:func:`delay_seconds` in ms on the longest stretch where both signals are finite (>= 4 s), else NaN."""
    if reference is None:
        return float("nan")
    runs = segments(torch.from_numpy(np.isfinite(reference) & np.isfinite(delayed)))
    start, stop = max(runs, key=lambda r: r[1] - r[0]) if runs else (0, 0)
    if stop - start < 4 * rate_hz:
        return float("nan")
    return 1000 * delay_seconds(reference[start:stop], delayed[start:stop], rate_hz)


def exact_trajectory(times: np.ndarray, points: np.ndarray, t_query: torch.Tensor, triple=(0, 9, 12)):
    """Truth position (keypoint 5) and ``triple`` frame at ``t_query`` from exact keypoints ``(F, 2, 21, 3)``."""
    points = torch.from_numpy(np.asarray(points, dtype=np.float64))
    R, _ = frames_from_keypoints(points, triple)
    q = rotation_to_quaternion(R).movedim(0, 1)
    valid = torch.ones(2, len(times), dtype=torch.bool)
    t = torch.from_numpy(np.asarray(times, dtype=np.float64))
    position, _, _ = resample_positions(t, points[:, :, 5].movedim(0, 1), valid, t_query, 1.0)
    quaternion, _, _ = resample_rotations(t, q, valid, t_query, 1.0)
    return position.movedim(0, 1), quaternion_to_rotation(quaternion).movedim(0, 1)


def figures(args) -> None:
    from handtraj.tensorpipe.config import load_processing_config
    from handtraj.tensorpipe.process.pipeline import run_process

    print(f"machine: {describe_machine()}\n")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    keypoints = None
    if args.session:
        # a `tensorpipe simulate` session: its OpenPose detections in, its truth.npz as reference
        session = Path(args.session)
        truth = np.load(session / "ground_truth" / "truth.npz")
        truth_t, truth_points = truth["timestamps"], truth["keypoints3d"]
        occluded = truth["occluded"]
        keypoints = session / "openpose_json"
        print(f"scene: simulated session {session} ({len(truth_t)} frames), detections from {keypoints}, "
              f"truth from ground_truth/truth.npz; {100 * occluded.mean():.0f}% of joint-frames occluded\n")
    else:
        scene = make_scene(frames=args.figure_frames, seed=5)
        session = work / "figures_session"
        if session.exists():
            shutil.rmtree(session)
        occluder_row = args.occluder_row if args.occluder_row >= 0 else None
        write_scene_session(session, scene, occluder_row=occluder_row, pixel_noise=args.pixel_noise, seed=5)
        truth_t, truth_points, occluded = scene.t, scene.points, None
        plate = f"plate at 0.85 m over image rows < {occluder_row} (finger tips)" if occluder_row is not None else "no occluder"
        print(f"scene: exact synthetic session, {len(scene.t)} frames at ~15 Hz (jittered), both hands at ~1 m, "
              f"{plate}, {args.pixel_noise:g} px keypoint noise\n")

    print("per-joint 3D error, mm (mean over frames and hands; valid fraction in brackets)")
    results = {}
    for lifting in ("naive", "itp-sweep", "itp"):
        results[lifting] = run_process(session, None, lifting=lifting, keypoints=keypoints)
    print(f"{'joint':<12}" + "".join(f"{m:>18}" for m in results))
    errors = {m: np.linalg.norm(r.keypoints.points.numpy() - truth_points[r.positions], axis=-1) for m, r in results.items()}
    for j, name in enumerate(KEYPOINT_NAMES):
        cells = []
        for m in results:
            e = errors[m][:, :, j]
            cells.append(f"{1000 * np.nanmean(e):9.1f} [{np.isfinite(e).mean():4.2f}]")
        print(f"{name:<12}" + "".join(f"{c:>18}" for c in cells))
    print(f"{'all':<12}" + "".join(f"{1000 * np.nanmean(errors[m]):9.1f} [{np.isfinite(errors[m]).mean():4.2f}]".rjust(18) for m in results))
    print(f"{'median':<12}" + "".join(f"{1000 * np.nanmedian(errors[m]):9.1f}".ljust(18).rjust(18) for m in results))
    if occluded is not None:
        for label, mask in (("visible", ~occluded), ("occluded", occluded)):
            print(f"{label:<12}" + "".join(
                f"{1000 * np.nanmean(np.where(mask[r.positions], errors[m], np.nan)):9.1f}".ljust(18).rjust(18)
                for m, r in results.items()))

    print("\ntrajectory error against the exact trajectory (output clock 100 Hz, both hands; position keypoint 5;"
          " orientation from the thesis triple (0, 9, 12) and, last rows, the palm triple (0, 9, 17))")
    print(f"{'lifting':<10} {'triple':<11} {'filter':<12} {'pos mean mm':>12} {'pos p95 mm':>11} {'rot mean deg':>13} "
          f"{'rot p95 deg':>12} {'lag ms':>8} {'vs 0-ph':>8} {'valid':>6}")
    print("  (lag: right hand x behind the truth / behind the zero-phase output, on the longest valid stretch >= 4 s)")
    zero_phase_x: dict = {}
    runs = [(lifting, (0, 9, 12), label, overrides) for lifting in ("naive", "itp-sweep", "itp")
            for label, overrides in (("raw", {"filter": {"enabled": False}}), ("zero-phase", {}),
                                     ("causal", {"filter": {"zero_phase": False}}))]
    runs += [(lifting, (0, 9, 17), "zero-phase", {}) for lifting in ("naive", "itp")]
    for lifting, triple, label, overrides in runs:
        overrides = dict(overrides, trajectory={"orientation_keypoints": list(triple)})
        cfg = load_processing_config(overrides=overrides)
        result = run_process(session, None, lifting=lifting, config=cfg, keypoints=keypoints)
        out = result.trajectories
        position, rotation = exact_trajectory(truth_t, truth_points, out.t, triple)
        pos_err = torch.linalg.vector_norm(out.position - position, dim=-1).numpy()
        rot_err = np.degrees(rotation_angle_between(out.rotation, rotation).numpy())
        x_out = out.position[:, 1, 0].numpy()
        x_true = position[:, 1, 0].numpy()
        # lag of the output behind the truth and, for the causal filter, behind the zero-phase output of
        # the same lifting; on the longest gap-free stretch (a cross-correlation across gaps means nothing)
        if label == "zero-phase":
            zero_phase_x[(lifting, triple)] = x_out
        reference = zero_phase_x.get((lifting, triple)) if label == "causal" else None
        lag = longest_run_delay(x_true, x_out)
        lag_zero = longest_run_delay(reference, x_out) if reference is not None else float("nan")
        print(f"{lifting:<10} {str(triple):<11} {label:<12} {1000 * np.nanmean(pos_err):>12.1f} "
              f"{1000 * np.nanpercentile(pos_err, 95):>11.1f} {np.nanmean(rot_err):>13.2f} "
              f"{np.nanpercentile(rot_err, 95):>12.2f} {lag:>8.0f} {lag_zero:>8.0f} {np.isfinite(pos_err).mean():>6.2f}")

    rate = 15.0
    t = np.arange(0, 60, 1 / rate)
    print("\nphase lag of the Butterworth low-pass (order 6, 1 Hz) at 15 Hz, measured by cross-correlation:")
    for f in (0.1, 0.3, 0.5):
        x = np.sin(2 * np.pi * f * t)
        causal = lowpass(torch.from_numpy(x), rate, 1.0, 6, zero_phase=False).numpy()
        zero = lowpass(torch.from_numpy(x), rate, 1.0, 6, zero_phase=True).numpy()
        print(f"  {f:.1f} Hz movement: causal (thesis lfilter) {1000 * delay_seconds(x, causal, rate):6.0f} ms, "
              f"zero-phase {1000 * delay_seconds(x, zero, rate):6.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    parser.add_argument("--base-frames", type=int, default=1000)
    parser.add_argument("--read-frames", type=int, default=3000, help="frames read to time the file reading")
    parser.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "handtraj_bench_process"))
    parser.add_argument("--figures", action="store_true")
    parser.add_argument("--figure-frames", type=int, default=300)
    parser.add_argument("--session", default=None, help="figures on a `tensorpipe simulate` session (truth.npz)")
    parser.add_argument("--occluder-row", type=int, default=190, help="plate over rows above this; -1 = none")
    parser.add_argument("--pixel-noise", type=float, default=1.0, help="keypoint noise, px (standard deviation)")
    parser.add_argument("--child", nargs=3, metavar=("SESSION", "OUT", "READ_FRAMES"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        session, out, read_frames = args.child
        print(json.dumps(bench_one(Path(session), Path(out), int(read_frames))))
        return
    if args.figures:
        figures(args)
    else:
        speed(args)


if __name__ == "__main__":
    main()
