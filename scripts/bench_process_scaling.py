"""``tensorpipe process`` on simulated sessions of different lengths against the plain read pass.

For each session (``--sessions``, or simulated here with ``tensorpipe simulate --duration S``
for every ``--durations`` value, cached under ``--work``), three child processes so each one's
peak memory (max RSS) is its own:

1. the read pass: ``np.load`` of every depth ``.npy`` listed in ``frames.csv`` (run twice, the
   first to warm the page cache; the second is timed), the least any processing must do;
2. ``run_process`` (default settings, exact ITP, CPU) as the CLI calls it (``keep_arrays=False``
   where the code has it), timed inside the child, so interpreter and torch import are left out;
   its stage timings come from ``metadata.json``;
3. with ``--profile``: the same under cProfile, printing the functions with the most cumulative
   and own time;
4. with ``--stages``: the same with the peak RSS of each top-level stage of ``run_process``
   (the functions of :data:`STAGES` that the pipeline module has): the kernel's peak counter is
   reset (``/proc/self/clear_refs``, Linux) when a stage starts and read when it ends, so each
   figure is that stage's own high-water mark, printed with the RSS it started from.

Printed per session: frames, read s, process s, process / read, peak RSS of each, and the ratio
of the longest session's peak RSS to the shortest's.

``--baseline-tree DIR`` runs the process child a second time on the code in DIR (an earlier commit
unpacked with ``git archive COMMIT | tar -x -C DIR``, imported as ``handtraj`` through a shim on
``PYTHONPATH``), prints both and the ratio of their times, and checks that the two runs wrote the
same bytes into the trajectory CSVs and keypoints3d.npz. ``--threads`` sets torch's intra-op threads in every child (default 1:
on a shared, oversubscribed machine more threads than free cores cost far more than they give).

    .venv/bin/python scripts/bench_process_scaling.py --durations 60 600 --profile
    .venv/bin/python scripts/bench_process_scaling.py --sessions /tmp/sim60 /tmp/sim600 --profile
    .venv/bin/python scripts/bench_process_scaling.py --sessions /tmp/sim600 --lifting itp --baseline-tree /tmp/base
    .venv/bin/python scripts/bench_process_scaling.py --sessions /tmp/sim60 /tmp/sim600 --repeat 6 --lifting itp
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


#: the stages whose own peak RSS ``--stages`` measures: functions of the pipeline and trajectory
#: modules, those each version of the code has (called once, or once per piece of the output);
#: the trajectory stage's parts (stage 4, the filters of kernels/kalman.py) are nested in it
STAGES = ("load_keypoints", "_gather_keypoints", "fill_gaps_in_chunks", "measure_session_depths", "lift_measured",
          "trajectories_from_keypoints", "smoothed_frames", "joint_variance", "_per_frame", "select_psd", "select_noise",
          "rotation_log_likelihood",
          "rotation_smoother", "smooth_channels", "resample_frames", "_write_csv_pieces", "_npz_arrays",
          "write_outputs", "finish_outputs")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def watch_stages(module) -> list[dict]:
    """Wrap the :data:`STAGES` functions of ``module`` and of the trajectory module; each call
    appends its name, its depth of nesting, the RSS it started from and its own peak RSS (MB) to
    the returned list. A stage resets the kernel's high-water mark when it starts; the mark
    reached so far is first folded into the enclosing stage's peak, so nested stages keep every
    enclosing figure right."""
    import functools
    import itertools

    from handtraj.tensorpipe.process import trajectory

    records: list[dict] = []
    open_stages: list[dict] = []
    entered = itertools.count()

    def wrap(name, function):
        @functools.wraps(function)
        def stage(*args, **kwargs):
            if open_stages:
                open_stages[-1]["peak_mb"] = max(open_stages[-1]["peak_mb"], _status_mb("VmHWM"))
            record = {"stage": name, "depth": len(open_stages), "order": next(entered), "start_mb": _status_mb("VmRSS"),
                      "peak_mb": 0.0}
            open_stages.append(record)
            Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
            try:
                return function(*args, **kwargs)
            finally:
                open_stages.pop()
                record["peak_mb"] = max(record["peak_mb"], _status_mb("VmHWM"))
                if open_stages:
                    open_stages[-1]["peak_mb"] = max(open_stages[-1]["peak_mb"], record["peak_mb"])
                records.append(record)
        return stage

    for name in STAGES:
        for owner in (module, trajectory):  # each module calls the name it holds
            if hasattr(owner, name):
                setattr(owner, name, wrap(name, getattr(owner, name)))
    return records


def stage_summary(records: list[dict]) -> list[dict]:
    """One row per stage in the order first called: calls, the RSS its first call started from, its highest peak."""
    rows: dict[str, dict] = {}
    for r in sorted(records, key=lambda r: r["order"]):
        row = rows.setdefault(r["stage"], {"stage": r["stage"], "calls": 0, "start_mb": 0.0, "peak_mb": 0.0,
                                           "depth": r.get("depth", 0)})
        if not row["calls"]:
            row["start_mb"] = r["start_mb"]  # where its first call started
        row["calls"] += 1
        row["peak_mb"] = max(row["peak_mb"], r["peak_mb"])
    return list(rows.values())


def child_read(session: Path) -> dict:
    import numpy as np

    lines = (session / "frames.csv").read_text().splitlines()[1:]
    column = (session / "frames.csv").read_text().splitlines()[0].split(",").index("depth")
    files = [session / line.split(",")[column] for line in lines if line.strip()]
    for f in files:  # warm the page cache: both passes below then read from memory
        np.load(f, allow_pickle=False)
    tick = time.perf_counter()
    total = 0
    for f in files:
        total += int(np.load(f, allow_pickle=False).size)
    return {"frames": len(files), "read_s": time.perf_counter() - tick, "rss_mb": peak_rss_mb(), "pixels": total}


def child_process(session: Path, profile: int, lifting: str | None, keep: Path | None, stages: bool = False,
                  config: Path | None = None) -> dict:
    import inspect
    import warnings

    from handtraj.tensorpipe.process import pipeline
    from handtraj.tensorpipe.process.pipeline import ProcessWarning, run_process

    warnings.simplefilter("ignore", ProcessWarning)
    records = watch_stages(pipeline) if stages else None
    with tempfile.TemporaryDirectory() as tmp:
        out = keep if keep is not None else Path(tmp) / "out"
        if profile:
            import cProfile
            import pstats

            profiler = cProfile.Profile()
            profiler.enable()
        tick = time.perf_counter()
        # as the CLI runs it: without the whole-session arrays in the result (where the code has that)
        lean = {"keep_arrays": False} if "keep_arrays" in inspect.signature(run_process).parameters else {}
        result = run_process(session, out, lifting=lifting, config=config, force=True, **lean)
        seconds = time.perf_counter() - tick
        report = {"process_s": seconds, "rss_mb": peak_rss_mb(), "timing_s": result.metadata["timing_s"]}
        if records is not None:
            # resetting the kernel's high-water mark resets getrusage's too: the run's peak is the
            # largest of the stages' peaks and what followed the last one
            report["stages"] = records
            report["rss_mb"] = max([_status_mb("VmHWM")] + [r["peak_mb"] for r in records])
        if profile:
            profiler.disable()
            stats = pstats.Stats(profiler)
            rows = []
            for (filename, line, name), (_, calls, own, cumulative, _) in stats.stats.items():
                where = f"{Path(filename).parent.name}/{Path(filename).name}:{line}({name})"
                rows.append((where, calls, own, cumulative))
            report["top_cumulative"] = sorted(rows, key=lambda r: -r[3])[:profile]
            report["top_own"] = sorted(rows, key=lambda r: -r[2])[:profile]
    return report


def run_child(kind: str, session: Path, profile: int = 0, *, lifting: str | None = None, threads: int = 1,
              tree: Path | None = None, keep: Path | None = None, stages: bool = False,
              config: Path | None = None) -> dict:
    env = dict(os.environ)
    if tree is not None:
        shim = Path(tempfile.mkdtemp(prefix="handtraj_baseline_")) / "handtraj"
        shim.mkdir()
        for top in ("kernels", "tensorpipe", "configs"):
            (shim / top).symlink_to(tree.resolve() / top)
        env["PYTHONPATH"] = str(shim.parent) + os.pathsep + env.get("PYTHONPATH", "")
    done = subprocess.run([sys.executable, __file__, "--child", kind, str(session), str(profile), lifting or "",
                           str(threads), str(keep or ""), "1" if stages else "", str(config or "")], capture_output=True, text=True, check=False, env=env)
    if done.returncode != 0:
        raise SystemExit(f"{kind} on {session} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def same_outputs(a: Path, b: Path) -> bool:
    """The trajectory CSVs byte for byte, keypoints3d.npz member by member (names, order, bytes: the
    archive also holds each member's write time, which differs between any two runs)."""
    import zipfile

    if any((a / n).read_bytes() != (b / n).read_bytes() for n in ("trajectory_left.csv", "trajectory_right.csv")):
        return False
    with zipfile.ZipFile(a / "keypoints3d.npz") as za, zipfile.ZipFile(b / "keypoints3d.npz") as zb:
        return za.namelist() == zb.namelist() and all(za.read(m) == zb.read(m) for m in za.namelist())


def simulated(work: Path, duration: float) -> Path:
    path = work / f"sim_{duration:g}s"
    if not (path / "session.json").is_file():
        subprocess.run([sys.executable, "-m", "handtraj.tensorpipe.cli", "simulate", "--out", str(path),
                        "--duration", f"{duration:g}", "--hands", "2", "--seed", "0"], check=True)
    return path


def repeated(work: Path, session: Path, times: int) -> Path:
    """``session`` played ``times`` times in a row: one longer session of hard links to its files.

    Frames, their depth and image files and the OpenPose files are linked (no copy, same bytes);
    each repetition's timestamps continue one median frame interval after the previous one's last.
    The motion jumps back to its start at every repetition: a stand-in for a longer recording
    where simulating one (about 3 frames/s here) would take hours.
    """
    path = work / f"{session.name}_x{times}"
    if (path / "session.json").is_file():
        return path
    lines = (session / "frames.csv").read_text().splitlines()
    header, rows = lines[0], [line.split(",") for line in lines[1:] if line.strip()]
    stamps = [float(r[1]) for r in rows]
    period = stamps[-1] - stamps[0] + sorted(b - a for a, b in zip(stamps, stamps[1:]))[len(stamps) // 2]
    manifest = json.loads((session / "session.json").read_text())
    per_folder = int(manifest.get("frames_per_folder", 500))
    opened = session / manifest["extra"]["openpose_json"]
    by_number = {int(p.name.rsplit("_", 2)[-2]): p for p in opened.glob("*_keypoints.json")}
    tmp = work / f".{path.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "openpose_json").mkdir(parents=True)
    out = [header]
    for k in range(times):
        for row, stamp in zip(rows, stamps):
            index = k * len(rows) + int(row[0])
            folder = f"frames/{index // per_folder * per_folder:06d}"
            (tmp / folder).mkdir(parents=True, exist_ok=True)
            names = [f"{folder}/{index:06d}.jpg", f"{folder}/{index:06d}.npy"]
            for source, name in zip(row[2:4], names):
                os.link(session / source, tmp / name)
            if int(row[0]) in by_number:
                os.link(by_number[int(row[0])], tmp / "openpose_json" / f"{path.name}_{index:012d}_keypoints.json")
            out.append(f"{index},{stamp + k * period!r},{names[0]},{names[1]}")
    (tmp / "frames.csv").write_text("\n".join(out) + "\n")
    manifest.update(frame_count=len(out) - 1, counters={"offered": len(out) - 1, "written": len(out) - 1, "dropped": 0})
    manifest["extra"] = {**manifest["extra"], "openpose_json": "openpose_json", "repeated": {"of": str(session), "times": times}}
    (tmp / "session.json").write_text(json.dumps(manifest, indent=2))
    tmp.rename(path)
    return path


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        kind, session, profile = sys.argv[2], Path(sys.argv[3]), int(sys.argv[4])
        lifting, threads, keep = sys.argv[5] or None, int(sys.argv[6]), Path(sys.argv[7]) if sys.argv[7] else None
        stages, config = bool(sys.argv[8]), Path(sys.argv[9]) if sys.argv[9] else None
        if kind == "read":
            print(json.dumps(child_read(session)))
            return
        import torch

        torch.set_num_threads(threads)
        print(json.dumps(child_process(session, profile, lifting, keep, stages, config)))
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sessions", nargs="*", type=Path, default=None)
    parser.add_argument("--durations", nargs="*", type=float, default=[60.0, 600.0])
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "handtraj_bench_scaling")
    parser.add_argument("--profile", nargs="?", type=int, const=25, default=0,
                        help="cProfile the process run of the longest session; show N functions (25)")
    parser.add_argument("--lifting", default=None, help="lifting method (default: the config's)")
    parser.add_argument("--config", type=Path, default=None, help="YAML laid over the default settings")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads in the children (1)")
    parser.add_argument("--baseline-tree", type=Path, default=None,
                        help="also run process on the code in this folder (kernels/, tensorpipe/, configs/)")
    parser.add_argument("--stages", action="store_true",
                        help="also print each pipeline stage's own peak RSS (Linux /proc) for every session")
    parser.add_argument("--repeat", nargs="*", type=int, default=[],
                        help="also the last session played N times in a row (hard links), for each N")
    args = parser.parse_args()
    opts = {"lifting": args.lifting, "threads": args.threads, "config": args.config}
    args.work.mkdir(parents=True, exist_ok=True)
    sessions = args.sessions or [simulated(args.work, d) for d in args.durations]
    sessions += [repeated(args.work, sessions[-1], n) for n in args.repeat]
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (shared machine: ratios within this run); "
          f"lifting {args.lifting or 'default'}, {args.threads} torch thread(s), config {args.config or 'default'}")
    print(f"{'session':28s} {'frames':>7s} {'read s':>8s} {'process s':>10s} {'x read':>7s} "
          f"{'read MB':>8s} {'proc MB':>8s}  stages (s)")
    rows = []
    for session in sessions:
        read = run_child("read", session)
        keep = Path(tempfile.mkdtemp(prefix="handtraj_scaling_out_"))
        proc = run_child("process", session, **opts, keep=keep / "current", stages=args.stages)
        stages = ", ".join(f"{k[:-2]} {v:.2f}" for k, v in proc["timing_s"].items() if k != "total_s")
        print(f"{session.name:28s} {read['frames']:7d} {read['read_s']:8.2f} {proc['process_s']:10.2f} "
              f"{proc['process_s'] / read['read_s']:7.1f} {read['rss_mb']:8.0f} {proc['rss_mb']:8.0f}  {stages}")
        for record in stage_summary(proc.get("stages", [])):
            print(f"    {'  ' * record['depth']}stage {record['stage']:28s} x{record['calls']:<3d} starts at {record['start_mb']:6.0f} MB, "
                  f"its peak {record['peak_mb']:6.0f} MB (+{record['peak_mb'] - record['start_mb']:.0f})")
        if args.baseline_tree is not None:
            base = run_child("process", session, **opts, tree=args.baseline_tree, keep=keep / "baseline")
            stages = ", ".join(f"{k[:-2]} {v:.2f}" for k, v in base["timing_s"].items() if k != "total_s")
            print(f"{'  baseline tree':28s} {'':7s} {'':8s} {base['process_s']:10.2f} "
                  f"{base['process_s'] / read['read_s']:7.1f} {'':8s} {base['rss_mb']:8.0f}  {stages}")
            same = same_outputs(keep / "current", keep / "baseline")
            ratios = ", ".join(f"{k[:-2]} {base['timing_s'][k] / v:.2f}x" for k, v in proc["timing_s"].items()
                               if k in base["timing_s"] and v > 0)
            print(f"{'  baseline / current':28s} process {base['process_s'] / proc['process_s']:.2f}x; {ratios}; "
                  f"trajectory CSVs and keypoints3d.npz members {'byte-identical' if same else 'DIFFER'}")
        shutil.rmtree(keep, ignore_errors=True)
        rows.append((session, read, proc))
    if len(rows) > 1:
        print(f"peak RSS of process, longest / shortest session: {rows[-1][2]['rss_mb'] / rows[0][2]['rss_mb']:.2f}x; "
              f"process time per frame, longest / shortest: "
              f"{(rows[-1][2]['process_s'] / rows[-1][1]['frames']) / (rows[0][2]['process_s'] / rows[0][1]['frames']):.2f}x")
    if args.profile:
        session = rows[-1][0]
        proc = run_child("process", session, args.profile, **opts)
        print(f"\ncProfile of run_process on {session.name} ({proc['process_s']:.1f} s under the profiler)")
        for title, key in (("cumulative", "top_cumulative"), ("own time", "top_own")):
            print(f"  by {title}:   calls      own s   cumul s")
            for where, calls, own, cumulative in proc[key]:
                print(f"    {where[:80]:80s} {calls:8d} {own:8.2f} {cumulative:8.2f}")


if __name__ == "__main__":
    main()
