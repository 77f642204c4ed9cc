"""``tensorpipe batch`` on a local process pool and on local Ray against one session after another.

Writes ``--sessions`` short exact synthetic sessions (``tests/process/synthetic.py``, one seed
each, ``--frames`` frames), then runs the whole command three times, each from a fresh
interpreter so start-up and worker start are counted: ``--workers 1`` (one after another in one
process), ``--workers N`` (a pool of N processes) and ``--ray`` (a local Ray instance started by
``ray.init()`` with N CPUs; skipped when Ray is not installed). Prints the wall time of each, the
speed-up over one after another, the machine's load, and whether every per-session CSV and the
combined batch.csv (without its time column) are byte for byte the same.

    .venv/bin/python scripts/bench_batch.py                      # 20 sessions, 2 workers
    .venv/bin/python scripts/bench_batch.py --sessions 8 --frames 60 --no-ray
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import io
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "handtraj.tensorpipe.cli", "batch"]


def make_sessions(work: Path, count: int, frames: int) -> list[Path]:
    sys.path.insert(0, str(REPO / "tests" / "process"))
    from synthetic import make_scene, write_scene_session

    paths = []
    for seed in range(count):
        path = work / f"lab_{frames}" / f"session_{seed:03d}"  # sessions of another length are not reused
        if not (path / "session.json").is_file():
            write_scene_session(path, make_scene(frames=frames, seed=seed), pixel_noise=0.5, seed=seed, rgb=False)
        paths.append(path)
    return paths


def csv_bytes(out: Path) -> dict[str, bytes]:
    files = {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.glob("*/**/*.csv"))}
    rows = list(csv.reader(io.StringIO((out / "batch.csv").read_text())))
    column = rows[0].index("time_s")
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows([r[:column] + r[column + 1:] for r in rows])
    files["batch.csv"] = buffer.getvalue().encode()
    return files


def timed(argv: list[str]) -> tuple[float, float, float, float]:
    """(wall s, CPU s of the run and its workers, load before, load after) of one run of ``argv``.

    The CPU seconds (user + system of every process the run waited for) count a local Ray
    instance's daemons only partly: they outlive the task processes that report to it.
    """
    before = os.getloadavg()[0]
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    tick = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - tick
    after_usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after_usage.ru_utime - usage.ru_utime) + (after_usage.ru_stime - usage.ru_stime)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(argv[:6])} ... failed ({done.returncode}):\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return seconds, cpu, before, os.getloadavg()[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sessions", type=int, default=20)
    parser.add_argument("--frames", type=int, default=150, help="frames per session (15 Hz)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-ray", action="store_true")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "handtraj_bench_batch")
    args = parser.parse_args()
    sessions = make_sessions(args.work, args.sessions, args.frames)
    runs = {"one after another (--workers 1)": ["--workers", "1"],
            f"process pool (--workers {args.workers})": ["--workers", str(args.workers)]}
    if not args.no_ray and importlib.util.find_spec("ray") is not None:
        runs[f"local Ray (--ray, {args.workers} CPUs)"] = ["--workers", str(args.workers), "--ray"]
    elif not args.no_ray:
        print("ray is not installed (bash scripts/install.sh all,dev,cluster): Ray run skipped")
    print(f"{args.sessions} synthetic sessions of {args.frames} frames; {os.cpu_count()} CPUs on this machine, "
          f"shared with other jobs (load average = runnable processes, 1-min mean)")
    results = {}
    for label, flags in runs.items():
        out = args.work / ("out_" + flags[1] + ("_ray" if "--ray" in flags else ""))
        shutil.rmtree(out, ignore_errors=True)
        # the sessions as arguments, then the flags: --ray takes no address here
        seconds, cpu, before, after = timed([*CLI, *map(str, sessions), "--out", str(out), "--no-progress", *flags])
        results[label] = (seconds, csv_bytes(out))
        print(f"  {label:36s} {seconds:7.1f} s wall  {cpu:7.1f} s CPU  load {before:.1f} -> {after:.1f}")
    (serial_s, serial_csv), *_ = results.values()
    for label, (seconds, files) in list(results.items())[1:]:
        same = files == serial_csv
        print(f"{label}: {serial_s / seconds:.2f}x faster than one after another; "
              f"{len(files)} CSVs {'byte for byte identical' if same else 'DIFFER'}")


if __name__ == "__main__":
    main()
