"""Time `tensorpipe export` of processed sessions in both formats (default: the demo's output).

    .venv/bin/tensorpipe demo --out /tmp/exp_demo
    .venv/bin/python scripts/bench_export.py /tmp/exp_demo/trajectories [--fps 25] [--repeat 3]

Prints the machine, its load, and per stage the best of ``--repeat`` runs: reading the sessions,
the LeRobot dataset (parquet + H.264 video) and the HDF5 file (without and with images). Reading
the two CSVs with the plain ``csv`` module is the reference every ratio is given against.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path


def best(repeat: int, run) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        run()
        times.append(time.perf_counter() - started)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("outputs", nargs="+")
    parser.add_argument("--fps", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    from handtraj.tensorpipe.export.episodes import load_episodes
    from handtraj.tensorpipe.export.hdf5 import write_hdf5
    from handtraj.tensorpipe.export.lerobot import write_lerobot
    from handtraj.tensorpipe.process.outputs import read_trajectory_csv, trajectory_path

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f} (shared machine)")
    episodes, skipped = load_episodes(args.outputs, fps=args.fps)
    steps = sum(len(e) for e in episodes)
    print(f"{len(episodes)} episodes, {steps} steps at {episodes[0].fps} Hz; skipped {len(skipped)}")
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        reference = best(args.repeat, lambda: [read_trajectory_csv(trajectory_path(o, h)) for o in args.outputs
                                                for h in ("left", "right")])
        rows = {
            "read sessions (load_episodes)": best(args.repeat, lambda: load_episodes(args.outputs, fps=args.fps)),
            "lerobot (parquet + video)": best(args.repeat, lambda: write_lerobot(episodes, scratch / "ds", force=True)),
            "lerobot --no-video": best(args.repeat, lambda: write_lerobot(episodes, scratch / "nv", video=False,
                                                                         force=True)),
            "hdf5": best(args.repeat, lambda: write_hdf5(episodes, scratch / "d.hdf5", force=True)),
            "hdf5 --images": best(args.repeat, lambda: write_hdf5(episodes, scratch / "i.hdf5", images=True,
                                                                  force=True)),
        }
        print(f"{'stage':34s} {'seconds':>8s} {'x CSV read':>11s}")
        print(f"{'reference: read the CSVs':34s} {reference:8.3f} {1.0:11.1f}")
        for name, seconds in rows.items():
            print(f"{name:34s} {seconds:8.3f} {seconds / reference:11.1f}")


if __name__ == "__main__":
    main()
