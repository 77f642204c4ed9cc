"""Clock-offset estimation of ``tensorpipe evaluate`` on simulated sessions with a known offset.

Every setting (movement x seed x moving hands, 12-15 s) is simulated with ``simulate_session``,
processed with ``run_process`` (default settings, from the session's OpenPose JSON), and the
offset ``t_truth = t_ours + offset`` is estimated from the output and the simulated Vicon export
by both methods in the same run, as ``evaluate`` runs them:

- old: speed cross-correlation (masked, ranks, pooled over hands; ``clock.method: speed``),
  polished by minimising the registered position RMSE;
- new: every offset on a 1 / rate_hz grid scored by the trimmed residual of one rigid
  registration of both hands' 3D positions (``clock.method: registration``).

Success: |error| < 50 ms. The true offset is the simulator's ``clock_offset_s`` (varied over the
seeds, ``--offsets``); the estimators know only the search range (``clock.max_offset_s``).

    .venv/bin/python scripts/bench_clock.py                       # 18 settings, ~2.5 min on 2 cores
    .venv/bin/python scripts/bench_clock.py --seeds 0 1 2 --work /tmp/clock   # keep the sessions
    .venv/bin/python scripts/bench_clock.py --work /tmp/clock --set clock.lever=false   # a variant of "new"

The new estimator models the Vicon marker as a point on the hand a constant lever from the joint
our trajectory tracks (``clock.lever``, using the truth's orientation) and refines the best
candidate on a 2 ms grid (``clock.refine_step_s``); ``--set`` switches them for comparison.
Column "exact": the new estimator on the simulator's exact joint positions at our samples (no
trajectory error), which separates the estimator's own bias from our trajectory's errors.
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from handtraj.tensorpipe.machine import describe_machine

SUCCESS_S = 0.05




def make_session(work: Path, motion: str, seed: int, hands: int, duration: float,
                 clock_offset: float, process_config: Path | None = None) -> tuple[Path, Path, float]:
    """Simulate and process one setting (reused when ``work`` already holds it); with
    ``process_config`` (a processing YAML over the defaults) the output goes to ``out_<stem>``."""
    from handtraj.tensorpipe.process.pipeline import run_process
    from handtraj.tensorpipe.simulate.config import load_simulation_config
    from handtraj.tensorpipe.simulate.simulator import simulate_session

    name = f"{motion}_s{seed}_h{hands}_{duration:g}s_off{clock_offset:g}"
    session = work / name / "session"
    out = work / name / ("out" if process_config is None else f"out_{process_config.stem}")
    if not (out / "trajectory_right.csv").is_file():
        config = load_simulation_config(overrides={"motion": motion, "seed": seed, "hands": hands, "duration_s": duration,
                                                   "vicon": {"clock_offset_s": clock_offset}})
        if not session.is_dir():
            simulate_session(session, config)
        run_process(session, out, keypoints=session / "openpose_json", config=process_config)
    true_offset = float(np.load(session / "ground_truth" / "truth.npz")["clock_offset_s"])
    return out, session / "ground_truth" / "vicon.csv", true_offset


def estimate_on_exact_joints(out: Path, vicon: Path, overrides: dict | None = None) -> float:
    """The new estimator on the simulator's exact joint (index MCP, the point our trajectory
    tracks) in the camera frame, at our samples' times and validity, against the same Vicon
    export: what the estimator itself gets wrong, without our trajectory's errors."""
    from handtraj.tensorpipe.evaluate.align import estimate_time_offset_by_registration, resample_positions
    from handtraj.tensorpipe.evaluate.config import load_evaluate_config
    from handtraj.tensorpipe.process.outputs import read_trajectories
    from handtraj.tensorpipe.evaluate.truth import load_truth

    config = load_evaluate_config(overrides=overrides)
    ours = read_trajectories(out)
    tracks, _ = load_truth(vicon, config, list(ours))
    truth = np.load(vicon.parent / "truth.npz")
    world_from_camera = truth["world_from_camera"]
    pairs = []
    for hand, track in tracks.items():
        joint = truth["vicon_position"][:, {"left": 0, "right": 1}[hand]]
        camera = (joint - world_from_camera[:3, 3]) @ world_from_camera[:3, :3]
        exact, _ = resample_positions(truth["vicon_times"] - float(truth["clock_offset_s"]), camera, ours[hand].t)
        exact[~ours[hand].valid] = np.nan
        pairs.append((ours[hand].t, exact, track.times, track.positions, track.rotations))
    c = config.clock
    return estimate_time_offset_by_registration(pairs, c.rate_hz, c.max_offset_s, keep=c.keep_fraction,
                                                max_samples=c.max_samples, lever=c.lever, lever_prior_m=c.lever_prior_m,
                                                refine_step_s=c.refine_step_s).offset_s


def parse_settings(items: list[str]) -> dict:
    """``["clock.lever=false", ...]`` to a nested override mapping (values read as YAML)."""
    import yaml

    overrides: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        *parents, leaf = key.split(".")
        node = overrides
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = yaml.safe_load(value)
    return overrides


def estimate(out: Path, vicon: Path, method: str, overrides: dict | None = None) -> tuple[float, list[str], float]:
    """Offset, warnings and seconds taken by ``evaluate_output`` with ``clock.method = method``
    (and ``overrides`` laid over the settings)."""
    from handtraj.tensorpipe.evaluate.config import load_evaluate_config
    from handtraj.tensorpipe.evaluate.evaluation import evaluate_output

    settings = {**(overrides or {})}
    settings["clock"] = {**settings.get("clock", {}), "method": method}
    config = load_evaluate_config(overrides=settings)
    started = time.perf_counter()
    report = evaluate_output(out, vicon, config=config, plots_dir=False, write=False)
    return report["clock"]["offset_s"], report["warnings"], time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--motions", nargs="+", default=["traction", "periodic", "torsion"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--hands", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--durations", nargs="+", type=float, default=[12.0, 15.0],
                        help="recording lengths, s, used in turn over the settings")
    parser.add_argument("--offsets", nargs="+", type=float, default=[1.737, 0.6, 4.3],
                        help="true clock offsets (Vicon minus camera, s), one per seed in turn")
    parser.add_argument("--work", type=Path, default=None, help="keep (and reuse) the sessions here")
    parser.add_argument("--process-config", type=Path, default=None,
                        help="processing YAML laid over the defaults (output cached as out_<stem>)")
    parser.add_argument("--set", dest="settings", nargs="+", default=[], metavar="KEY=VALUE",
                        help="evaluate settings for the new estimator, e.g. clock.lever=false clock.refine_step_s=null")
    args = parser.parse_args()
    overrides = parse_settings(args.settings)
    torch.set_num_threads(1)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_clock_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"machine: {describe_machine()}")
    print(f"sessions in {work}; success = |error| < {SUCCESS_S * 1000:.0f} ms; new with {args.settings or 'defaults'}\n")
    header = f"{'motion':9} {'seed':>4} {'hands':>5} {'dur s':>5} {'true s':>7} | {'old s':>7} {'err ms':>8} | " \
             f"{'new s':>7} {'err ms':>8} {'new t s':>7} | {'exact':>7} | new warnings"
    print(header)
    print("-" * len(header))
    settings = list(itertools.product(args.motions, args.seeds, args.hands))
    errors: dict[str, list[float]] = {"speed": [], "registration": [], "exact": []}
    times: dict[str, list[float]] = {"speed": [], "registration": []}
    for index, (motion, seed, hands) in enumerate(settings):
        duration = args.durations[index % len(args.durations)]
        clock_offset = args.offsets[args.seeds.index(seed) % len(args.offsets)]
        out, vicon, true_offset = make_session(work, motion, seed, hands, duration, clock_offset, args.process_config)
        row = {}
        for method in ("speed", "registration"):
            offset, warnings, seconds = estimate(out, vicon, method, overrides if method == "registration" else None)
            errors[method].append(offset - true_offset)
            times[method].append(seconds)
            row[method] = (offset, warnings)
        (old, _), (new, new_warnings) = row["speed"], row["registration"]
        exact = estimate_on_exact_joints(out, vicon, overrides)
        errors["exact"].append(exact - true_offset)
        print(f"{motion:9} {seed:>4} {hands:>5} {duration:>5.0f} {true_offset:>7.3f} | {old:>7.3f} "
              f"{(old - true_offset) * 1000:>8.1f} | {new:>7.3f} {(new - true_offset) * 1000:>8.1f} "
              f"{times['registration'][-1]:>7.2f} | {(exact - true_offset) * 1000:>7.1f} | "
              f"{'; '.join(w.split(':')[0] for w in new_warnings) or '-'}",
              flush=True)
    print()
    for method, label in (("speed", "old: speed cross-correlation"), ("registration", "new: rigid registration"),
                          ("exact", "new on the exact joints")):
        e = np.abs(np.array(errors[method]))
        ok = e < SUCCESS_S
        timing = f", evaluate time median {np.median(times[method]):.2f} s" if method in times else ""
        print(f"{label:30} success {ok.sum()}/{len(e)} ({ok.mean():.0%}), median |error| {np.median(e) * 1000:.1f} ms, "
              f"max {e.max() * 1000:.1f} ms, "
              f"median |error| of successes {np.median(e[ok]) * 1000 if ok.any() else float('nan'):.1f} ms{timing}")


if __name__ == "__main__":
    main()
