"""``tensorpipe live`` on a replayed 30 fps session: latency, drops, sustained rate, and how far the
live poses are from the offline ``tensorpipe process`` output with the causal filter.

Setup: a session simulated at 30 fps with every frame stored (``--store-time 0``; nominal noise,
periodic two-hand scene) and its OpenPose JSON, replayed with ``--keypoints`` (no detector), the
poses sent to a loopback UDP socket that this script reads.

1. **real time** (paced at the recorded timestamps, queues drop): latency p50 / p95 from the
   capture time to the end of each stage (capture = file read, detect = keypoints + depth at
   them, lift = online fit, smooth = palm frame + causal filter + gripper, published = on the
   wire), frames dropped per queue, messages per second per hand sustained; the online fit's step
   time while a calibration fit (wrist check, lengths) runs beside it against the rest of the same
   run (``--background auto|process|thread|inline``: where that fit runs; ``--lift-process on|off``: the
   online fit in a worker process of its own, or on the lift stage's thread). ``--against
   SECTION.KEY=VALUE,...`` alternates every run with a run of those settings, so the two compare
   in the same minutes.
2. **lossless** (``--unpaced --lossless``: every frame lifted, as fast as the machine allows): the
   live poses at their frame times against the offline ``process`` output of the same session
   and keypoints with ``filter.zero_phase: false`` (its 100 Hz CSV interpolated to the frame
   times: positions linearly, rotations by slerp), median / p95 position error (mm) and angle
   (deg), over all frames and over those after the bone lengths were calibrated (``calibrated``);
   both against the simulator's true keypoint 5 for context; the gripper aperture (thumb-index tip
   distance) live against offline and both against the true tips' distance.
3. **the live smoothing alone**: the offline lifting's 3D joints (``keypoints3d.npz``) through the
   live per-hand stage (palm template from the first frames, causal filter carried frame to
   frame) against the same offline output: what the online fit adds is the difference to 2.

4. ``--fit-sweep 10x6,30x6,20x6x1,15x6x0:lbfgs``: the online fit alone (iterations x window [x
   lag] [: solver, ``fit.solver``; the configured one without]) on the first ``--sweep-frames``
   frames, bones calibrated after half of them: its joints after calibration against the offline
   fit's joints and the truth, and its time per frame.

The reference in the same run: the offline ``process`` throughput (frames/s) on the same session.

    .venv/bin/python scripts/bench_live.py [--duration 10] [--session SESSION [--offline OUT] | --leap FILE.json.lz]
        [--fit-iterations 15] [--fit-solver batched|lbfgs] [--switch-interval 0.001] [--lift-process on|off] [--background auto|process|thread|inline]
        [--background-nice 19] [--real-time-runs 3 [--against fit.solver=lbfgs,fit.iterations=10]]
        [--fit-lag 1] [--fit-sweep 10x6,30x6,10x12,20x6x1 [--sweep-frames 120] [--only-sweep]]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation, Slerp

from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.live.cli import run_live
from handtraj.tensorpipe.live.messages import PoseReceiver
from handtraj.tensorpipe.live.settings import load_live_settings
from handtraj.tensorpipe.machine import describe_machine

def simulate(folder: Path, duration: float, leap: Path | None = None) -> Path:
    """The replayed session: the periodic two-hand scene, or with ``leap`` that real Leap Motion
    recording (one hand, as ``tensorpipe simulate --leap``; ``duration`` cuts it)."""
    from handtraj.tensorpipe.simulate import load_simulation_config, simulate_session

    overrides = {"seed": 11, "timing": {"store_time_mean_s": 0.0, "store_time_sd_s": 0.0, "stall_probability": 0.0}}
    if leap is None:
        overrides.update(duration_s=duration, motion="periodic", hands=2)
    else:
        overrides["leap"] = {"duration_s": duration}
    simulate_session(folder, load_simulation_config(overrides=overrides), leap=leap)
    return folder


#: (a calibration fit was running on the worker, seconds) per online fit step of the last live_run
STEPS: list[tuple[bool, float]] = []


def _timed_steps() -> None:
    """Record every lifted frame's solve time into :data:`STEPS`, with whether a calibration fit
    (the wrist check, the lengths) ran beside it (``LiftedFrame.seconds``, ``.calibrating``; the
    lift on the stage's thread or in its worker process alike): the slow-down it causes, as a ratio
    within one run (robust to a shared machine's swings from run to run)."""
    from handtraj.tensorpipe.live.hand_state import OnlineLift
    from handtraj.tensorpipe.live.lift_process import LiftProcess

    for kind in (OnlineLift, LiftProcess):
        def step(self, *args, _plain=kind.step, **kwargs):
            lifted = _plain(self, *args, **kwargs)
            if lifted is not None:
                STEPS.append((lifted.calibrating, lifted.seconds))
            return lifted

        kind.step = step


def steps_beside_a_fit() -> str:
    """The step times of the last run, with and without a calibration fit beside them."""
    beside = 1e3 * np.array([s for running, s in STEPS if running])
    alone = 1e3 * np.array([s for running, s in STEPS if not running])
    if not beside.size or not alone.size:
        return "no steps both with and without a calibration fit beside them"
    ratio = np.median(beside) / np.median(alone)
    return (f"p50 {np.median(beside):.1f} ms over {beside.size} steps while a calibration fit ran beside them, "
            f"{np.median(alone):.1f} ms over {alone.size} otherwise ({ratio:.2f}x)")


def live_run(session: Path, settings_overrides: dict, paced: bool, config):
    receiver = PoseReceiver(buffer_bytes=1 << 22)
    settings = load_live_settings(overrides={**settings_overrides, "udp": {"port": receiver.port}})
    STEPS.clear()
    started = time.perf_counter()
    result = run_live(settings, config, replay=session, keypoints=session / "openpose_json", ros=False, paced=paced)
    wall = time.perf_counter() - started
    return result, receiver.close(), wall


def angle_deg(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Angle between ``(N, 4)`` w-first quaternions."""
    dot = np.abs(np.sum(q_a * q_b, axis=-1)).clip(0, 1)
    return np.degrees(2 * np.arccos(dot))


def offline_at(table, t: np.ndarray):
    """The offline trajectory at times ``t`` (NaN where not inside a run of valid samples)."""
    position = np.full((t.size, 3), np.nan)
    quaternion = np.full((t.size, 4), np.nan)
    after = np.searchsorted(table.t, t)
    inside = (after > 0) & (after < table.t.size)
    before = np.clip(after - 1, 0, table.t.size - 1)
    after = np.clip(after, 0, table.t.size - 1)
    ok = inside & table.valid[before] & table.valid[after]
    for i in np.flatnonzero(ok):
        a, b = before[i], after[i]
        w = (t[i] - table.t[a]) / (table.t[b] - table.t[a])
        position[i] = (1 - w) * table.position[a] + w * table.position[b]
        xyzw = Rotation.from_quat(np.roll(table.quaternion[[a, b]], -1, axis=-1))
        q = Slerp([0.0, 1.0], xyzw)([w]).as_quat()[0]
        quaternion[i] = np.roll(q, 1)
    return position, quaternion


def smoothing_only(offline: Path, config, settings) -> dict:
    import torch

    from handtraj.tensorpipe.live.hand_state import HandState
    from handtraj.tensorpipe.process.outputs import read_trajectory_csv

    lifted = np.load(offline / "keypoints3d.npz")
    t = lifted["t"]
    out = {}
    for hand, name in enumerate(("left", "right")):
        state = HandState(hand, config, settings.palm)
        poses = [state.step(float(t[k]), torch.from_numpy(lifted["keypoints"][k, hand]).double(),
                            torch.from_numpy(lifted["valid"][k, hand]), torch.from_numpy(lifted["joint_sigma_m"][k, hand]).double(),
                            True) for k in range(t.size)]
        keep = [k for k, p in enumerate(poses) if p.valid]
        if not keep:  # (a one-hand session: the other hand)
            print(f"   {name}: no valid pose")
            continue
        position = np.array([poses[k].position for k in keep])
        quaternion = np.array([poses[k].quaternion for k in keep])
        off_p, off_q = offline_at(read_trajectory_csv(offline / f"trajectory_{name}.csv"), t[keep])
        d_mm = 1e3 * np.linalg.norm(position - off_p, axis=-1)
        d_deg = angle_deg(quaternion, off_q)
        print(f"   {name}: {len(keep)} valid; vs offline causal: position mm {stats(d_mm)}; angle deg {stats(d_deg)}")
        out[name] = {"mm_median": float(np.nanmedian(d_mm)), "deg_median": float(np.nanmedian(d_deg))}
    return out


def fit_sweep(session: Path, offline: Path, config, variants: list[tuple], frames: int) -> dict:
    from handtraj.tensorpipe.machine import torch_threads

    with torch_threads(load_live_settings().pipeline.torch_threads):  # as the live lift stage runs it
        return _fit_sweep(session, offline, config, variants, frames)


def _fit_sweep(session: Path, offline: Path, config, variants: list[tuple], frames: int) -> dict:
    import torch

    from handtraj.tensorpipe.live.detection import StoredKeypoints, joint_depths
    from handtraj.tensorpipe.live.hand_state import OnlineLift, warm_up_solver
    from handtraj.tensorpipe.live.sources import ReplaySource
    from handtraj.tensorpipe.session import Session

    warm_up_solver()
    replay = Session.open(session)
    lifted = np.load(offline / "keypoints3d.npz")
    truth = np.load(session / "ground_truth" / "truth.npz")
    stored = StoredKeypoints(session / "openpose_json", replay)
    data = []
    for frame in ReplaySource(replay, paced=False, need_rgb=False, limit=frames).frames(threading.Event()):
        keypoints = stored.keypoints(frame)
        data.append((frame.timestamp_s, torch.from_numpy(keypoints),
                     joint_depths(frame.depth_m, keypoints, replay.camera, config.depth), frame.position))
    half = len(data) // 2
    rows = [p for *_, p in data[half:]]
    offline_truth = 1e3 * np.linalg.norm(lifted["keypoints"][rows] - truth["keypoints3d"][rows], axis=-1)[lifted["valid"][rows]]
    # every variant's lift steps the same frame in turn (interleaved), so the machine's phases
    # (its speed swings within minutes) reach them alike and their times compare within the run
    runs = []
    for solver, (iterations, window, *lag) in variants:
        lag = lag[0] if lag else 0
        fit = {"iterations": iterations, "window": window, "lag": lag, "calibration_frames": half}
        settings = load_live_settings(overrides={"fit": dict(fit, **({"solver": solver} if solver else {}))})
        lift = OnlineLift(replay.camera, config, settings.fit)
        lift.warm_up()
        runs.append({"name": f"{iterations}x{window}x{lag}:{settings.fit.solver}", "lift": lift, "lag": lag,
                     "seconds": [], "to_offline": [], "to_truth": []})
    for k, (t, keypoints, depth, _) in enumerate(data):
        for run in runs:
            result = run["lift"].step(t, keypoints, depth)
            if result is None:  # the lag's first frames
                continue
            frame = k - run["lag"]  # the frame this result is of
            position = data[frame][3]
            run["seconds"].append(result.seconds)
            if frame >= half:
                points, valid = result.points.numpy(), result.valid.numpy()
                both = valid & lifted["valid"][position]
                run["to_offline"].append(np.linalg.norm(points - lifted["keypoints"][position], axis=-1)[both])
                known = valid & np.isfinite(truth["keypoints3d"][position]).all(-1)
                run["to_truth"].append(np.linalg.norm(points - truth["keypoints3d"][position], axis=-1)[known])
    out = {}
    reference = None
    for run in runs:
        run["lift"].close()
        to_offline, to_truth = 1e3 * np.concatenate(run["to_offline"]), 1e3 * np.concatenate(run["to_truth"])
        ms = 1e3 * float(np.median(run["seconds"]))
        reference = reference or ms
        iterations, window, lag_solver = run["name"].split("x", 2)
        print(f"   {iterations} iterations, window {window}, lag {lag_solver.replace(':', ', solver ')}: {ms:.1f} ms/frame "
              f"({ms / reference:.2f}x the first); joints after calibration: to the offline fit median "
              f"{np.median(to_offline):.1f} mm, to the truth {np.median(to_truth):.1f} mm "
              f"(offline fit to the truth {np.nanmedian(offline_truth):.1f} mm)", flush=True)
        out[run["name"]] = {"ms_per_frame": ms, "to_offline_mm": float(np.median(to_offline)),
                            "to_truth_mm": float(np.median(to_truth))}
    return out


def stats(values: np.ndarray) -> str:
    values = values[np.isfinite(values)]
    if values.size == 0:
        return "n/a"
    return f"median {np.median(values):.2f}, p95 {np.percentile(values, 95):.2f} (n={values.size})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=10.0, help="simulated seconds")
    parser.add_argument("--session", type=Path, default=None, help="an existing session with openpose_json/")
    parser.add_argument("--leap", type=Path, default=None,
                        help="simulate this Leap Motion recording (*.json.lz, one real hand) instead of the periodic scene")
    parser.add_argument("--offline", type=Path, default=None,
                        help="an existing `process` output of --session with filter.zero_phase: false (skips the reference run)")
    parser.add_argument("--fit-iterations", type=int, default=None)
    parser.add_argument("--fit-solver", choices=("batched", "lbfgs"), default=None,
                        help="fit.solver (the online fit's L-BFGS: each hand its own, or torch.optim.LBFGS)")
    parser.add_argument("--fit-lag", type=int, default=None, help="frames the online fit waits for (fit.lag)")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    parser.add_argument("--fit-sweep", type=str, default=None,
                        help="online fit variants ITERATIONSxWINDOW[xLAG][:SOLVER],...")
    parser.add_argument("--sweep-frames", type=int, default=120)
    parser.add_argument("--only-sweep", action="store_true", help="with --offline: run part 4 only")
    parser.add_argument("--switch-interval", type=float, default=None,
                        help="pipeline.switch_interval_s (the GIL's switch interval during the run)")
    parser.add_argument("--lift-process", choices=("on", "off"), default=None,
                        help="pipeline.lift_process (the online fit in a worker process of its own)")
    parser.add_argument("--background-nice", type=int, default=None, help="fit.background_nice (0..19)")
    parser.add_argument("--background", choices=("auto", "process", "thread", "inline"), default=None,
                        help="fit.background (where the calibration fits run beside the steps)")
    parser.add_argument("--against", type=str, default=None, metavar="SECTION.KEY=VALUE[,...]",
                        help="part 1 alternates run by run with these live settings (e.g. fit.solver=lbfgs,fit.iterations=10)")
    parser.add_argument("--real-time-runs", type=int, default=1,
                        help="part 1 this many times (a shared machine's spread; the report keeps the last)")
    args = parser.parse_args(argv)
    print(describe_machine())
    work = Path(tempfile.mkdtemp(prefix="bench_live_"))
    session = args.session
    if session is None:
        tick = time.perf_counter()
        session = simulate(work / "session", args.duration, args.leap)
        what = f"the Leap recording {args.leap.name} (at most {args.duration:g} s)" if args.leap else f"{args.duration:g} s"
        print(f"simulated {what} at 30 fps in {time.perf_counter() - tick:.1f} s: {session}")
    config = load_processing_config(overrides={"filter": {"zero_phase": False}})
    overrides = {"pipeline": {"print_every_s": 0.0}}
    if args.fit_iterations:
        overrides.setdefault("fit", {})["iterations"] = args.fit_iterations
    if args.fit_solver is not None:
        overrides.setdefault("fit", {})["solver"] = args.fit_solver
    if args.fit_lag is not None:
        overrides.setdefault("fit", {})["lag"] = args.fit_lag
    if args.switch_interval is not None:
        overrides["pipeline"]["switch_interval_s"] = args.switch_interval
    if args.lift_process is not None:
        overrides["pipeline"]["lift_process"] = args.lift_process == "on"
    if args.background is not None:
        overrides.setdefault("fit", {})["background"] = args.background
    if args.background_nice is not None:
        overrides.setdefault("fit", {})["background_nice"] = args.background_nice
    settings = load_live_settings(overrides=overrides)
    against = None
    if args.against:  # the other settings, dotted keys, merged over this run's
        against = {section: dict(values) for section, values in overrides.items()}
        for item in args.against.split(","):
            key, _, value = item.partition("=")
            section, _, name = key.partition(".")
            against.setdefault(section, {})[name] = yaml.safe_load(value)
        load_live_settings(overrides=against)  # refused here, before any run, if not valid
    print(f"live settings: pipeline {vars(settings.pipeline)}, fit {vars(settings.fit)}, palm {vars(settings.palm)}")

    # the reference: offline process (causal filter) on the same session and keypoints
    from handtraj.tensorpipe.process import run_process
    from handtraj.tensorpipe.process.outputs import read_trajectory_csv
    from handtraj.tensorpipe.session import Session

    frames = len(Session.open(session))
    offline_s = None
    if args.offline is not None:
        (work / "offline").symlink_to(args.offline.resolve())
        print(f"\noffline `process` output given: {args.offline}")
    else:
        tick = time.perf_counter()
        run_process(session, work / "offline", keypoints=session / "openpose_json", config=config)
        offline_s = time.perf_counter() - tick
        print(f"\noffline `process` (filter.zero_phase: false): {frames} frames in {offline_s:.1f} s = "
              f"{frames / offline_s:.1f} frames/s")

    report: dict = {"machine": describe_machine(), "frames": frames, "offline_process_s": offline_s}
    variants = []
    for variant in args.fit_sweep.split(",") if args.fit_sweep else []:
        shape, _, solver = variant.partition(":")
        variants.append((solver or args.fit_solver, tuple(int(x) for x in shape.split("x"))))
    if args.only_sweep:
        print("\n4. the online fit alone:")
        report["fit_sweep"] = fit_sweep(session, work / "offline", config, variants, args.sweep_frames)
        if args.json:
            args.json.write_text(json.dumps(report, indent=2, default=str) + "\n")
        return 0
    # 1. real time
    sent, beside = [], []
    _timed_steps()
    if against is not None:
        print(f"\nreal time, alternating run by run with {args.against} (the machine's speed swings within minutes):")
    for run in range(args.real_time_runs):
        if against is not None:
            other, _, _ = live_run(session, against, True, config)
            line = steps_beside_a_fit()
            print(f"   run {run + 1}, {args.against}: sent {other.published['left']} / {other.published['right']}, "
                  f"published p95 {other.latency['from_capture']['published']['p95_ms']:.1f} ms, lift work p50 "
                  f"{other.latency['work']['lift']['p50_ms']:.1f} ms; {line}", flush=True)
        result, messages, wall = live_run(session, overrides, True, config)
        sent.append(result.published["left"])
        beside.append(steps_beside_a_fit())
        if against is not None:
            print(f"   run {run + 1}, these settings: sent {result.published['left']} / {result.published['right']}, "
                  f"published p95 {result.latency['from_capture']['published']['p95_ms']:.1f} ms, lift work p50 "
                  f"{result.latency['work']['lift']['p50_ms']:.1f} ms; {beside[-1]}", flush=True)
    print(f"\n1. real time (paced at the recorded timestamps, queues of {settings.pipeline.queue_size} dropping the oldest):")
    if args.real_time_runs > 1:
        print(f"   {args.real_time_runs} runs: poses sent per hand {sent} of {frames} frames; the last run:")
    print(f"   {result.frames} frames captured over {wall:.1f} s; sent left {result.published['left']}, "
          f"right {result.published['right']}; sustained {result.rate_hz['left']:.1f} / {result.rate_hz['right']:.1f} "
          f"messages/s per hand (camera: {frames / max(float(np.ptp(Session.open(session).timestamps)), 1e-9):.1f} fps)")
    print("   dropped: " + ", ".join(f"{k} {q['dropped']} of {q['offered']}" for k, q in result.queues.items()))
    for stage, s in result.latency["from_capture"].items():
        if s["count"]:
            print(f"   {stage:>9} from capture: p50 {s['p50_ms']:7.1f} ms, p95 {s['p95_ms']:7.1f} ms  ({s['count']} samples)")
    for stage, s in result.latency["work"].items():
        print(f"   {stage:>9} work per frame: p50 {s['p50_ms']:7.1f} ms, p95 {s['p95_ms']:7.1f} ms")
    print(f"   the online fit's steps (pipeline.lift_process: {settings.pipeline.lift_process}, "
          f"fit.background: {settings.fit.background}, nice {settings.fit.background_nice}), per run:")
    for line in beside:
        print(f"     {line}")
    report["real_time"] = result.as_dict()
    report["real_time"]["messages_received"] = len(messages)
    report["real_time"]["steps_beside_a_fit"] = beside

    # 2. lossless: accuracy against the offline causal output
    result, messages, wall = live_run(session, {**overrides, "pipeline": {**overrides["pipeline"], "when_full": "wait"}},
                                      False, config)
    print(f"\n2. lossless (unpaced, queues wait): {result.published} messages in {wall:.1f} s "
          f"({sum(result.published.values()) / wall:.1f} hand-frames/s); received {len(messages)}")
    truth = np.load(session / "ground_truth" / "truth.npz")
    report["lossless"] = {"wall_s": wall, "published": result.published, "hands": {}}
    for hand, name in enumerate(("left", "right")):
        mine = [m for m in messages if m["hand"] == name and m["valid"]]
        if not mine:
            print(f"   {name}: no valid live pose")
            continue
        t = np.array([m["t"] for m in mine])
        position = np.array([m["position"] for m in mine])
        quaternion = np.array([m["quaternion"] for m in mine])
        calibrated = np.array([m["calibrated"] for m in mine])
        table = read_trajectory_csv(work / "offline" / f"trajectory_{name}.csv")
        off_p, off_q = offline_at(table, t)
        d_mm = 1e3 * np.linalg.norm(position - off_p, axis=-1)
        d_deg = angle_deg(quaternion, off_q)
        rows = np.array([int(np.argmin(np.abs(truth["timestamps"] - x))) for x in t])
        true_p = truth["keypoints3d"][rows, hand, 5]
        live_truth_mm = 1e3 * np.linalg.norm(position - true_p, axis=-1)
        off_truth_mm = 1e3 * np.linalg.norm(off_p - true_p, axis=-1)
        print(f"   {name}: {len(mine)} valid live poses ({int(calibrated.sum())} after calibration)")
        print(f"     live vs offline causal: position mm {stats(d_mm)}; angle deg {stats(d_deg)}")
        print(f"       after calibration only: position mm {stats(d_mm[calibrated])}; angle deg {stats(d_deg[calibrated])}")
        print(f"     vs truth (keypoint 5): live mm {stats(live_truth_mm)} (after calibration {stats(live_truth_mm[calibrated])}); "
              f"offline causal mm {stats(off_truth_mm)}")
        # the gripper's degree of freedom: the thumb-index aperture, live against the offline CSV's
        # (linear between its 100 Hz samples) and against the true tips' distance
        aperture = np.array([np.nan if m.get("aperture") is None else m["aperture"] for m in mine], dtype=float)
        offline_aperture = (np.interp(t, table.t, table.aperture, left=np.nan, right=np.nan)
                            if table.aperture is not None else np.full(t.size, np.nan))
        true_aperture = np.linalg.norm(truth["keypoints3d"][rows, hand, 4] - truth["keypoints3d"][rows, hand, 8], axis=-1)
        d_aperture_mm = 1e3 * np.abs(aperture - offline_aperture)
        print(f"     aperture: live vs offline causal mm {stats(d_aperture_mm)}; to the true tips' distance: live mm "
              f"{stats(1e3 * np.abs(aperture - true_aperture))}, offline causal mm {stats(1e3 * np.abs(offline_aperture - true_aperture))}")
        report["lossless"]["hands"][name] = {
            "valid": len(mine), "calibrated": int(calibrated.sum()),
            "live_vs_offline_mm_median": float(np.nanmedian(d_mm)), "live_vs_offline_deg_median": float(np.nanmedian(d_deg)),
            "live_vs_offline_mm_median_calibrated": float(np.nanmedian(d_mm[calibrated])) if calibrated.any() else None,
            "live_vs_offline_deg_median_calibrated": float(np.nanmedian(d_deg[calibrated])) if calibrated.any() else None,
            "live_vs_truth_mm_median": float(np.nanmedian(live_truth_mm)),
            "offline_vs_truth_mm_median": float(np.nanmedian(off_truth_mm)),
            "aperture_live_vs_offline_mm_median": float(np.nanmedian(d_aperture_mm)) if np.isfinite(d_aperture_mm).any() else None,
        }
    (work / "live_messages.jsonl").write_text("".join(json.dumps(m) + "\n" for m in messages))

    # 3. the live per-hand stage on the offline lifting
    print("\n3. the live smoothing alone (offline-lifted joints through the live per-hand stage):")
    report["smoothing_only"] = smoothing_only(work / "offline", config, settings)
    if variants:
        print("\n4. the online fit alone:")
        report["fit_sweep"] = fit_sweep(session, work / "offline", config, variants, args.sweep_frames)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(f"\nwork folder: {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
