"""The trajectory smoother (kernels/kalman.py) on its own: speed against a reference, and accuracy
on the lifted joints of the scenes of ``scripts/bench_scenes.py`` without lifting them again.

``speed``: the position filter + RTS smoother, the PSD grid search (``select_psd``) and the SO(3)
rotation smoother on random irregular data of ``--frames`` samples, 2 hands x 3 axes, the 9-point
PSD grid of ``filter.psd_search``; each timed against filterpy's ``KalmanFilter`` (one channel at a
time, the test reference) and, where given, against the previous implementation kept in
``--reference`` (a git revision: its kernels/kalman.py is loaded as a module), in the same run;
the largest difference of the outputs is printed next to each ratio.

``cache``: runs ``tensorpipe process`` (default settings, ``--lifting``) on each scene once and
stores what the trajectory stage was given (lifted joints, validity, sources, per-joint sigma,
times, the session's nominal rate) with the truth under ``--work``.

``accuracy``: runs the trajectory stage (:func:`trajectories_from_keypoints`) on the cached inputs
with the default settings (or ``--set key=value`` overrides, e.g. ``filter.psd_search=1``) and
scores it as ``bench_scenes.py`` does: output position against the true keypoint 5 at the frame
times beside the lifted keypoint 5's per-frame error (ratio < 1: the smoother beats its input),
orientation against the truth's palm frame with each hand's constant offset removed.

    .venv/bin/python scripts/bench_smoother.py speed --frames 1000 10000 --reference HEAD~1
    .venv/bin/python scripts/bench_smoother.py cache --scenes flap leap-pinch
    .venv/bin/python scripts/bench_smoother.py accuracy [--scenes ...] [--set filter.psd_search=1]
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

import bench_scenes  # noqa: E402
from handtraj.kernels import kalman  # noqa: E402
from handtraj.tensorpipe.machine import describe_machine  # noqa: E402


# ---------------------------------------------------------------------------- speed
def load_reference(revision: str):
    """kernels/kalman.py as it was at ``revision`` (git), loaded as a stand-alone module."""
    source = subprocess.run(["git", "-C", str(REPO), "show", f"{revision}:kernels/kalman.py"], check=True,
                            capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "kalman_reference.py"
    path.write_text(source, encoding="utf-8")
    spec = importlib.util.spec_from_file_location("kalman_reference", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def random_inputs(frames: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.concatenate(([0.0], np.cumsum((1 + 0.3 * rng.uniform(-1, 1, frames - 1)) / 15.0)))
    z = np.cumsum(rng.normal(0, 0.01, (2, 3, frames)), -1) + rng.normal(0, 0.005, (2, 3, frames))
    z[:, :, rng.choice(frames, frames // 10, replace=False)] = np.nan
    var = rng.uniform(1e-5, 1e-4, (2, 3, frames))
    rotvec = np.cumsum(rng.normal(0, 0.05, (2, frames, 3)), 1)
    q = kalman.quaternion_exp(torch.from_numpy(rotvec))
    q[:, rng.choice(frames, frames // 10, replace=False)] = float("nan")
    qvar = torch.from_numpy(rng.uniform(1e-3, 5e-3, (2, frames)))
    return torch.from_numpy(t), torch.from_numpy(z), torch.from_numpy(var), q, qvar


def best_time(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        tick = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - tick)
    return best, out


def filterpy_smooth(t, z, var, psd, order=2):
    """filterpy's KalmanFilter.batch_filter + rts_smoother, one channel at a time (the reference)."""
    from filterpy.kalman import KalmanFilter

    F, Q = kalman.motion_model(torch.diff(t, prepend=t[:1]), order, psd)
    Fs, Qs = list(F.numpy()), list(Q.numpy())
    out = np.zeros(z.shape)
    for idx in np.ndindex(z.shape[:-1]):
        zc, rc = z[idx].numpy(), var[idx].numpy()
        kf = KalmanFilter(dim_x=order, dim_z=1)
        first = np.flatnonzero(np.isfinite(zc))[0]
        kf.x = np.zeros(order)
        kf.x[0] = zc[first]
        kf.P = np.diag([rc[first], 1.0, 100.0][:order])
        kf.H = np.eye(1, order)
        zs = [None if not np.isfinite(v) else np.array([v]) for v in zc]
        mu, cov, _, _ = kf.batch_filter(zs, Fs=Fs, Qs=Qs, Rs=[np.array([[v]]) for v in rc])
        xs, _, _, _ = kf.rts_smoother(mu, cov, Fs=Fs, Qs=Qs)
        out[idx] = xs[:, 0]
    return out


def cmd_speed(args) -> int:
    print(f"machine: {describe_machine()}")
    print(f"torch threads: {torch.get_num_threads()}; best of {args.repeat}; 2 hands x 3 axes, ~15 Hz irregular, "
          f"10% missing; PSD grid {kalman.psd_grid(4.0, 30.0).numel()} points")
    ref = load_reference(args.reference) if args.reference else None
    grid = kalman.psd_grid(4.0, 30.0)
    rgrid = kalman.psd_grid(150.0, 30.0)
    print("| frames | part | new ms | new ms / 1000 frames | reference | ref ms | ratio | max abs diff |")
    print("|---|---|---|---|---|---|---|---|")
    for frames in args.frames:
        t, z, var, q, qvar = random_inputs(frames)
        psd = torch.tensor([2.0, 9.0], dtype=torch.float64)[:, None]
        parts = {
            "position smoother": lambda m: m.smooth_channels(z, var, t, psd, 2, gate=16.3, gate_dim=1)[0],
            "psd search (position)": lambda m: m.select_psd(z, var, t, grid, 2, pool_dims=(1,), gate=16.3, gate_dim=1),
            "rotation smoother": lambda m: m.rotation_smoother(q, qvar, t, torch.tensor([100.0, 300.0], dtype=torch.float64)).quaternion,
            "psd search (rotation)": lambda m: m.rotation_smoother(
                q.expand(rgrid.numel(), *q.shape), qvar.expand(rgrid.numel(), *qvar.shape), t,
                rgrid[:, None].expand(rgrid.numel(), 2), causal=True).log_likelihood,
        }
        for name, fn in parts.items():
            new_s, new_out = best_time(lambda: fn(kalman), args.repeat)
            rows = []
            if ref is not None:
                ref_s, ref_out = best_time(lambda: fn(ref), max(1, args.repeat // 2))
                diff = float((new_out - ref_out).abs().max())
                rows.append((f"previous ({args.reference})", ref_s, diff))
            if name == "position smoother" and args.filterpy and frames <= args.filterpy_max_frames:
                fp_s, fp_out = best_time(lambda: filterpy_smooth(t, z, var, 5.0), 1)
                ours = kalman.smooth_channels(z, var, t, 5.0, 2, derivative_prior_std=(1.0, 10.0))[0].numpy()
                rows.append(("filterpy (ungated, psd 5)", fp_s, float(np.abs(ours - fp_out).max())))
                fp_new, _ = best_time(lambda: kalman.smooth_channels(z, var, t, 5.0, 2), args.repeat)
                rows[-1] = (rows[-1][0], fp_s, rows[-1][2], fp_new)
            for row in rows or [("-", float("nan"), float("nan"))]:
                label, ref_s, diff = row[:3]
                mine = row[3] if len(row) > 3 else new_s
                print(f"| {frames} | {name} | {1000 * mine:.1f} | {1e6 * mine / frames:.2f} | {label} | "
                      f"{1000 * ref_s:.1f} | {ref_s / mine:.1f}x | {diff:.1e} |", flush=True)
    if args.stage:
        stage_speed(args, ref)
    return 0


def stage_keypoints(frames: int, seed: int = 0):
    """Two hands moving smoothly (random sinusoids, 15 Hz irregular) with 5 mm white joint noise."""
    from handtraj.kernels.hand_model import NUM_KEYPOINTS

    rng = np.random.default_rng(seed)
    t = np.concatenate(([0.0], np.cumsum((1 + 0.3 * rng.uniform(-1, 1, frames - 1)) / 15.0)))
    base = rng.normal(0, 0.05, (1, 2, NUM_KEYPOINTS, 3)) + np.array([0.0, 0.0, 1.0])
    motion = 0.05 * np.sin(2 * np.pi * 0.7 * t[:, None, None, None] + rng.uniform(0, 6, (1, 2, 1, 3)))
    turn = 0.3 * np.sin(2 * np.pi * 0.4 * t)[:, None, None, None] * base[..., ::-1]
    points = base + motion + turn + rng.normal(0, 0.005, (frames, 2, NUM_KEYPOINTS, 3))
    valid = rng.uniform(size=(frames, 2, NUM_KEYPOINTS)) > 0.05
    return torch.from_numpy(points), torch.from_numpy(valid), t


def load_module(name: str, source: str):
    path = Path(tempfile.mkdtemp()) / f"{name}.py"
    path.write_text(source, encoding="utf-8")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def stage_speed(args, ref) -> None:
    """The whole trajectory stage (default settings) three ways: the reference revision's stage
    with its own kernels/kalman.py, the same stage with this kernels/kalman.py (same algorithm:
    the outputs must agree to rounding), and this revision's stage (its default may do more, e.g.
    the noise search). The time inside kernels/kalman.py is measured by wrapping its functions."""
    import handtraj.tensorpipe.process.trajectory as trajectory

    stages = {"this stage, this kalman": (trajectory, kalman)}
    if ref is not None:
        source = subprocess.run(["git", "-C", str(REPO), "show", f"{args.reference}:tensorpipe/process/trajectory.py"],
                                check=True, capture_output=True, text=True).stdout
        old_stage = load_module("trajectory_reference", source.replace(
            "from handtraj.kernels.kalman import", "from kalman_reference import"))
        mixed = load_module("trajectory_reference_new_kalman", source)
        stages = {"reference stage, reference kalman": (old_stage, ref),
                  "reference stage, this kalman": (mixed, kalman), **stages}
    spent = [0.0]

    def timed(fn):
        def wrapper(*a, **k):
            tick = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[0] += time.perf_counter() - tick
        return wrapper

    def run_with(module, kalman_module, points, valid, t):
        names = [n for n in dir(module) if callable(getattr(module, n, None))
                 and getattr(getattr(module, n), "__module__", "") == kalman_module.__name__]
        saved = {name: getattr(module, name) for name in names}
        try:
            for name in names:
                setattr(module, name, timed(getattr(kalman_module, name)))
            spent[0] = 0.0
            tick = time.perf_counter()
            out = module.trajectories_from_keypoints(points, valid, t)
            return time.perf_counter() - tick, spent[0], out
        finally:
            for name, value in saved.items():
                setattr(module, name, value)

    print()
    print("| frames | trajectory stage | whole stage s | of it kernels/kalman s | kalman ms / 1000 frames | "
          "max position diff to the first row m |")
    print("|---|---|---|---|---|---|")
    for frames in args.frames:
        points, valid, t = stage_keypoints(frames)
        first = None
        for label, (module, kalman_module) in stages.items():
            runs = [run_with(module, kalman_module, points, valid, t) for _ in range(max(1, args.repeat // 2))]
            whole, inside, out = min(runs, key=lambda r: r[0])
            position = out.output.position.numpy()
            first = position if first is None else first
            diff = float(np.nanmax(np.abs(position - first)))
            print(f"| {frames} | {label} | {whole:.2f} | {inside:.3f} | {1e6 * inside / frames:.0f} | {diff:.1e} |",
                  flush=True)


# ---------------------------------------------------------------------------- cache / accuracy
def cmd_cache(args) -> int:
    import handtraj.tensorpipe.process.pipeline as pipeline

    leap_dir = bench_scenes.leap_folder()
    captured = {}
    original = pipeline.smoothed_frames  # what run_process hands the lifted joints to

    def capture(points, valid, timestamps, cfg, resample_rate, source=None, joint_sigma_m=None):
        captured.update(points=points.double().numpy(), valid=valid.numpy(), timestamps=np.asarray(timestamps),
                        rate=float(resample_rate),
                        source=None if source is None else source.numpy(),
                        sigma=np.full(valid.shape, np.nan) if joint_sigma_m is None else joint_sigma_m.double().numpy())
        return original(points, valid, timestamps, cfg, resample_rate, source=source, joint_sigma_m=joint_sigma_m)

    pipeline.smoothed_frames = capture
    for scene in args.scenes:
        name = scene if scene.startswith("leap-") else f"{scene}_{args.duration:g}s"
        target = args.work / "inputs" / f"{name}_{args.lifting}.npz"
        if target.exists():
            continue
        session = bench_scenes.scene_session(scene, args.work / "scenes" / name, args.duration, leap_dir)
        truth = dict(np.load(session / "ground_truth" / "truth.npz"))
        tick = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = pipeline.run_process(session, args.work / "out" / f"{name}_{args.lifting}",
                                          keypoints=session / "openpose_json", lifting=args.lifting, force=True)
        positions = np.asarray(result.positions)
        target.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(target, positions=positions, true_points=truth["keypoints3d"][positions],
                            true_palm=truth["palm_rotation"][positions], true_t=truth["timestamps"][positions],
                            present=truth.get("present", np.ones(2, dtype=bool)),
                            source=captured["source"] if captured["source"] is not None else np.zeros(0),
                            **{k: v for k, v in captured.items() if k != "source"})
        print(f"# cached {scene} ({len(positions)} frames, {time.perf_counter() - tick:.0f} s)", flush=True)
    return 0


def parse_overrides(items: list[str]) -> dict:
    import yaml

    overrides: dict = {}
    for item in items:
        key, value = item.split("=", 1)
        node = overrides
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = yaml.safe_load(value)
    return overrides


def score_trajectory(stages, data) -> dict:
    """bench_scenes.score's trajectory columns on a cached scene."""
    true, present = data["true_points"], data["present"].astype(bool)
    points, valid = data["points"], data["valid"]
    valid = valid & np.isfinite(points).all(-1) & np.isfinite(true).all(-1) & present[None, :, None]
    error = np.linalg.norm(np.nan_to_num(points - true), axis=-1) * 1000.0
    times = data["true_t"]
    pos_err, kp5_err, ori_err, same_out, same_in = [], [], [], [], []
    for hand in np.flatnonzero(present):
        p, r, ok = bench_scenes.trajectory_at(stages.output, times, hand)
        ok &= np.isfinite(true[:, hand, 5]).all(-1)
        pos_err.append(np.linalg.norm(p[ok] - true[ok, hand, 5], axis=-1) * 1000.0)
        kp5_err.append(error[valid[:, hand, 5], hand, 5])
        both = ok & valid[:, hand, 5]
        same_out.append(np.linalg.norm(p[both] - true[both, hand, 5], axis=-1) * 1000.0)
        same_in.append(error[both, hand, 5])
        ori_err.append(bench_scenes.offset_removed_deg(data["true_palm"][ok, hand], r[ok]))
    pos, kp5, ori = np.concatenate(pos_err), np.concatenate(kp5_err), np.concatenate(ori_err)
    return {"traj_mm": pos.mean(), "kp5_mm": kp5.mean(), "ratio": pos.mean() / kp5.mean(),
            "same": np.concatenate(same_out).mean() / np.concatenate(same_in).mean(),
            "ori_median": float(np.median(ori)) if ori.size else float("nan"),
            "ori_p95": float(np.percentile(ori, 95)) if ori.size else float("nan")}


def cmd_accuracy(args) -> int:
    from handtraj.tensorpipe.config import load_processing_config
    from handtraj.tensorpipe.process import trajectories_from_keypoints

    overrides = parse_overrides(args.set)
    cfg = load_processing_config(overrides=overrides) if overrides else load_processing_config()
    print(f"trajectory stage on cached {args.lifting} inputs ({args.work / 'inputs'}); overrides: {overrides or 'none'}")
    print("| scene | frames | traj pos mm | kp5 per-frame mm | traj / kp5 | same frames | ori median deg | ori p95 deg | "
          "position PSD (x,y,z) | position noise scale | orientation PSD | orientation noise scale |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    ratios, same = [], []
    for scene in args.scenes:
        name = scene if scene.startswith("leap-") else f"{scene}_{args.duration:g}s"
        path = args.work / "inputs" / f"{name}_{args.lifting}.npz"
        if not path.exists():
            print(f"| {scene} | not cached ({path}) |")
            continue
        data = dict(np.load(path))
        source = torch.from_numpy(data["source"]) if data["source"].size else None
        stages = trajectories_from_keypoints(torch.from_numpy(data["points"]), torch.from_numpy(data["valid"]),
                                             data["timestamps"], cfg, data["rate"], source=source,
                                             joint_sigma_m=torch.from_numpy(data["sigma"]))
        r = score_trajectory(stages, data)
        ratios.append(r["ratio"])
        same.append(r["same"])
        psd = stages.filter_psd or {}
        present = np.flatnonzero(data["present"])
        fmt = lambda v: "; ".join(",".join(f"{x:.2g}" for x in np.atleast_1d(v[h])) for h in present) if v else "-"  # noqa: E731
        scale = psd.get("noise_scale", {})
        print(f"| {scene} | {len(data['positions'])} | {r['traj_mm']:.1f} | {r['kp5_mm']:.1f} | {r['ratio']:.2f} | {r['same']:.2f} | "
              f"{r['ori_median']:.1f} | {r['ori_p95']:.1f} | {fmt(psd.get('position'))} | {fmt(scale.get('position'))} | "
              f"{fmt(psd.get('orientation'))} | {fmt(scale.get('orientation'))} |", flush=True)
    if ratios:
        print(f"traj / kp5: max {max(ratios):.2f}, mean {np.mean(ratios):.2f}; on the same frames: max {max(same):.2f}, "
              f"mean {np.mean(same):.2f} over {len(ratios)} scenes")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    speed = sub.add_parser("speed")
    speed.add_argument("--frames", type=int, nargs="+", default=[1000, 10000])
    speed.add_argument("--reference", default=None, help="git revision of the previous kernels/kalman.py")
    speed.add_argument("--repeat", type=int, default=3)
    speed.add_argument("--no-filterpy", dest="filterpy", action="store_false")
    speed.add_argument("--filterpy-max-frames", type=int, default=2000)
    speed.add_argument("--no-stage", dest="stage", action="store_false", help="skip the whole-stage timing")
    for name in ("cache", "accuracy"):
        p = sub.add_parser(name)
        p.add_argument("--scenes", nargs="+", default=bench_scenes.SCENES, choices=bench_scenes.SCENES)
        p.add_argument("--duration", type=float, default=8.0)
        p.add_argument("--lifting", default="fit")
        p.add_argument("--work", type=Path, default=Path("/tmp/bench_smoother"))
        if name == "accuracy":
            p.add_argument("--set", nargs="*", default=[], help="processing overrides key=value (YAML values)")
    args = parser.parse_args(argv)
    return {"speed": cmd_speed, "cache": cmd_cache, "accuracy": cmd_accuracy}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
