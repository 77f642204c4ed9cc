"""Speed of the lifting stage alone: the hand-model fit against naive and exact ITP, 1 to 10 minutes.

The issue's target for the default lifting (``fit``) is 2 ms per frame and hand on 2 CPU cores
(a 10-minute session in under 40 s). ``scripts/bench_scenes.py`` times whole ``process`` runs of
8 s scenes, where fixed costs (start-up, the first L-BFGS call importing ``torch._dynamo``, about
1 s) dominate; this script times ``lift_measured`` only, on the first ``N`` frames of one long
session, for each ``N`` of ``--minutes``:

1. the session (simulated once with ``tensorpipe simulate``, cached under ``--work``; or
   ``--session``) is read and the depth at its keypoints measured once;
2. for each length and lifting method, ``lift_measured`` runs ``--repeat`` times (the best is
   kept: the machine is shared); printed: seconds, ms per frame and hand (hands present), the
   ratio to ``naive`` in the same run, and the mean joint error against the simulator's truth
   for context.

    .venv/bin/python scripts/bench_fit_speed.py                      # 1 and 10 minutes
    .venv/bin/python scripts/bench_fit_speed.py --minutes 1 --repeat 3
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from handtraj.tensorpipe.config import load_processing_config  # noqa: E402
from handtraj.tensorpipe.keypoints.store import load_keypoints  # noqa: E402
from handtraj.tensorpipe.keypoints.tracking import enforce_consistency  # noqa: E402
from handtraj.tensorpipe.machine import describe_machine  # noqa: E402
from handtraj.tensorpipe.process.pipeline import _gather_keypoints, lift_measured, measure_session_depths  # noqa: E402
from handtraj.tensorpipe.session import Session  # noqa: E402

METHODS = ("naive", "itp", "fit")


def simulated(work: Path, seconds: float) -> Path:
    """A periodic two-hand session of ``seconds`` (seed 7), simulated once."""
    session = work / f"periodic_{seconds:g}s"
    if not (session / "ground_truth" / "truth.npz").exists():
        subprocess.run([sys.executable, "-m", "handtraj.tensorpipe.cli", "simulate", "--motion", "periodic",
                        "--duration", f"{seconds:g}", "--seed", "7", "--out", str(session)], check=True)
    return session


def _setting(default, text: str):
    """``text`` as the type of the setting's default (``bool("false")`` would be True)."""
    if isinstance(default, bool):
        if text.lower() not in ("true", "false", "1", "0"):
            raise SystemExit(f"--fit-variant: {text!r} is not a boolean (true / false)")
        return text.lower() in ("true", "1")
    return type(default)(text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--session", type=Path, default=None, help="a session with openpose_json/ (default: simulate)")
    parser.add_argument("--minutes", type=float, nargs="+", default=[1.0, 10.0], help="session lengths to time")
    parser.add_argument("--repeat", type=int, default=2, help="runs per length and method (the best is kept)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: as `tensorpipe process` runs)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_fit_speed"))
    parser.add_argument("--fit-variant", action="append", default=[], metavar="KEY=VALUE[,KEY=VALUE]",
                        help="also time the fit with these fit.* settings (repeatable), e.g. length_iterations=0")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"machine: {describe_machine()}; torch threads {torch.get_num_threads()}")
    session_dir = args.session or simulated(args.work, 60.0 * max(args.minutes))
    session = Session.open(session_dir)
    order = np.argsort(session.timestamps, kind="stable")
    source = session_dir / "openpose_json" if (session_dir / "openpose_json").is_dir() else session_dir
    keypoints = _gather_keypoints(load_keypoints(source, session=session), len(session), order, str(source))
    base = load_processing_config()
    # as process does before lifting: each hand's identity by continuity (a swapped frame puts
    # each hand where the other is, which the joint error below would count)
    enforce_consistency(keypoints.numpy(), session.timestamps[order].astype(np.float64), base.tracking, inplace=True)
    tick = time.perf_counter()
    measured, _ = measure_session_depths(session, order, keypoints, base, torch.device("cpu"), torch.float64)
    print(f"session {session_dir}: {len(order)} frames over {session.timestamps[order][-1] - session.timestamps[order][0]:.0f} s; "
          f"depth at the keypoints in {time.perf_counter() - tick:.1f} s")
    t_all = session.timestamps[order].astype(np.float64)
    truth_path = session_dir / "ground_truth" / "truth.npz"
    truth = np.load(truth_path)["keypoints3d"][order] if truth_path.exists() else None
    print("| minutes | frames | hands | method | seconds | ms/frame/hand | x naive | joint error mm |")
    print("|---|---|---|---|---|---|---|---|")
    for minutes in args.minutes:
        n = int(np.searchsorted(t_all, t_all[0] + 60.0 * minutes, side="right"))
        uv, confidence = keypoints[:n, ..., :2].double(), keypoints[:n, ..., 2].double()
        hands = int((torch.isfinite(uv).all(-1) & (confidence > 0)).any(-1).any(0).sum())
        naive_s = None
        runs = [(method, replace(base, lifting=replace(base.lifting, method=method))) for method in METHODS]
        for variant in args.fit_variant:
            settings = dict(item.split("=", 1) for item in variant.split(","))
            fit = replace(base.fit, **{key: _setting(getattr(base.fit, key), value) for key, value in settings.items()})
            runs.append((f"fit [{variant}]", replace(base, lifting=replace(base.lifting, method="fit"), fit=fit)))
        for method, cfg in runs:
            best, lifted = float("inf"), None
            for _ in range(args.repeat):
                tick = time.perf_counter()
                lifted = lift_measured(uv, measured[:n], confidence, session.camera, cfg, t_all[:n])
                best = min(best, time.perf_counter() - tick)
            naive_s = best if method == "naive" else naive_s
            error = "-"
            if truth is not None:
                points, valid = lifted.points.numpy(), lifted.valid.numpy() & np.isfinite(truth[:n]).all(-1)
                error = f"{1000 * np.linalg.norm(points - truth[:n], axis=-1)[valid].mean():.1f}"
            print(f"| {minutes:g} | {n} | {hands} | {method} | {best:.2f} | {1000 * best / max(n * hands, 1):.2f} | "
                  f"{best / naive_s:.1f} | {error} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
