"""Start-up cost of the ``tensorpipe`` command: wall time per command and which heavy modules it imports.

For each command, runs it ``--repeat`` times in a fresh interpreter and prints the median wall
time next to two references measured in the same run: an interpreter that does nothing
(``python -c pass``) and one that only imports torch. Then ``python -X importtime`` of the same
command lists the heavy modules it imported (torch, kornia, cv2, matplotlib, scipy,
roboticstoolbox, mediapipe, rerun, ray) and the slowest imports by cumulative time.

    .venv/bin/python scripts/bench_startup.py                    # a 20-frame synthetic session
    .venv/bin/python scripts/bench_startup.py --session SESSION --repeat 5
    .venv/bin/python scripts/bench_startup.py --session SESSION --baseline-tree /tmp/base

``--baseline-tree DIR`` also times every command on the code in DIR (an earlier commit unpacked with
``git archive COMMIT | tar -x -C DIR``, imported as ``handtraj`` through a shim on ``PYTHONPATH``),
in the same run, and prints the heavy modules it imported.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "kornia", "cv2", "matplotlib", "scipy", "roboticstoolbox", "mediapipe", "rerun", "ray")
CLI = [sys.executable, "-m", "handtraj.tensorpipe.cli"]


def tree_env(tree: Path | None) -> dict | None:
    """The environment that imports ``handtraj`` from ``tree`` (None: this checkout's install)."""
    if tree is None:
        return None
    shim = Path(tempfile.mkdtemp(prefix="handtraj_baseline_")) / "handtraj"
    shim.mkdir()
    for top in ("kernels", "tensorpipe", "configs"):
        (shim / top).symlink_to(tree.resolve() / top)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(shim.parent) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def wall(argv: list[str], repeat: int, env: dict | None = None) -> float:
    times = []
    for _ in range(repeat):
        tick = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False, env=env)
        times.append(time.perf_counter() - tick)
    return statistics.median(times)


def import_profile(argv: list[str], env: dict | None = None) -> list[tuple[str, float, float]]:
    """(module, self s, cumulative s) of every import of one run, from ``-X importtime``."""
    done = subprocess.run([argv[0], "-X", "importtime", *argv[1:]], capture_output=True, text=True, check=False,
                          env=env)
    rows = []
    for line in done.stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        self_us, cumulative_us, name = (part.strip() for part in line[len("import time:"):].split("|"))
        rows.append((name, int(self_us) / 1e6, int(cumulative_us) / 1e6))
    return rows


def synthetic_session(folder: Path) -> Path:
    sys.path.insert(0, str(REPO / "tests" / "process"))
    from synthetic import make_scene, write_scene_session

    return write_scene_session(folder / "session", make_scene(frames=20, seed=0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--session", type=Path, default=None, help="session for `check` (default: synthetic)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--baseline-tree", type=Path, default=None,
                        help="also time the commands on the code in this folder (kernels/, tensorpipe/, configs/)")
    args = parser.parse_args()
    trees = {"": None} if args.baseline_tree is None else {"": None, " [baseline]": tree_env(args.baseline_tree)}
    with tempfile.TemporaryDirectory() as tmp:
        session = args.session or synthetic_session(Path(tmp))
        commands = {
            "tensorpipe --help": [*CLI, "--help"],
            "tensorpipe check SESSION": [*CLI, "check", str(session)],
            "tensorpipe batch --help": [*CLI, "batch", "--help"],
            "tensorpipe process --help": [*CLI, "process", "--help"],
        }
        load = os.getloadavg()
        print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average {load[0]:.1f} "
              f"(shared machine: compare ratios within this run), median of {args.repeat}")
        nothing = wall([sys.executable, "-c", "pass"], args.repeat)
        torch_only = wall([sys.executable, "-c", "import torch"], args.repeat)
        print(f"{'python -c pass':46s} {nothing:6.2f} s")
        print(f"{'python -c import-torch':46s} {torch_only:6.2f} s")
        for label, argv in commands.items():
            for suffix, env in trees.items():
                seconds = wall(argv, args.repeat, env)
                profile = import_profile(argv, env)
                heavy = sorted({name.split(".")[0] for name, _, _ in profile} & set(HEAVY))
                print(f"{label + suffix:46s} {seconds:6.2f} s  ({seconds / torch_only:4.2f}x import torch)  "
                      f"heavy modules: {', '.join(heavy) or 'none'}")
        print("\nslowest imports of `tensorpipe check` (cumulative s, top-level names):")
        top = [row for row in import_profile(commands["tensorpipe check SESSION"]) if "." not in row[0]]
        for name, _, cumulative in sorted(top, key=lambda r: -r[2])[:8]:
            print(f"  {name:30s} {cumulative:6.2f}")


if __name__ == "__main__":
    main()
