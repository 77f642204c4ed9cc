"""``tensorpipe batch SESSIONS... --out DIR``: process many sessions, resumably, locally or on Ray."""

from __future__ import annotations

import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Iterable

import click

from .plan import PlanError, Settings, is_up_to_date, plan_jobs
from .table import write_tables

HELP = "Process many sessions (resumable) on a local process pool or a Ray cluster; one combined table."


def default_workers() -> int:
    """The CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _line(result: dict[str, Any]) -> str:
    name = result["name"]
    if result["status"] == "failed":
        return f"failed    {name}: {result.get('reason')}"
    hands = result.get("hands") or {}
    valid = "  ".join(f"{h} {100 * v['valid_fraction']:.1f}%" for h, v in hands.items()
                      if v.get("valid_fraction") is not None)
    errors = [f"{h} {v['position_rmse_mm']:.1f}" for h, v in hands.items() if v.get("position_rmse_mm") is not None]
    text = f"{result.get('run', 'processed'):9s} {name}: {result['frames']} frames, valid {valid}"
    if errors:
        text += f", position RMSE {' / '.join(errors)} mm"
    text += f", {result['time_s']:.1f} s"
    if result.get("reason"):
        text += f" ({result['reason']})"
    return text


def run_batch(sources: Iterable[str | Path], out: str | Path, settings: Settings = Settings(), *,
              workers: int | None = None, ray_address: str | None = None, use_ray: bool = False,
              redo: bool = False, echo: Callable[[str], None] | None = None,
              progress: bool = False) -> tuple[list[dict[str, Any]], Path, Path]:
    """Process every session in ``sources`` into ``out`` and write the combined table.

    Args:
        sources: session folders, list files and globs (:func:`.plan.expand_sources`).
        out: the batch's output folder: ``OUT/<name>/`` per session, ``OUT/batch.csv`` / ``.md``.
        settings: how every session is processed.
        workers: local worker processes (default: the CPUs); 1 = one after another in this process.
        use_ray / ray_address: run on Ray instead (address None = a local Ray instance).
        redo: process every session again, even the unchanged ones.
        echo: called with one line per session as it finishes (None: quiet).
        progress: a progress bar over the sessions on stderr.

    Returns:
        (results in the order of the sessions, path of batch.csv, path of batch.md).

    Raises:
        PlanError: settings that no session can run with.
    """
    workers = workers or default_workers()
    if settings.threads <= 0:
        settings = replace(settings, threads=max(1, default_workers() // workers))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = plan_jobs(sources, out, settings)
    results: dict[str, dict[str, Any]] = {}
    todo = []
    for job in jobs:
        stored = None if redo else is_up_to_date(job)
        if stored is not None:
            results[job.name] = {**stored, "run": "unchanged"}
        else:
            todo.append(job)

    from tqdm import tqdm

    bar = tqdm(total=len(jobs), unit="session", desc="batch", disable=not progress, file=sys.stderr)

    def done(result: dict[str, Any]) -> None:
        result.setdefault("run", "processed")
        results[result["name"]] = result
        if echo is not None:
            line = f"[{len(results):{len(str(len(jobs)))}d}/{len(jobs)}] {_line(result)}"
            bar.write(line, file=sys.stderr) if progress else echo(line)
        bar.update(1)

    for name in list(results):
        stored = results.pop(name)
        done(stored)
    try:
        if use_ray:
            # here, not at the top: the workers import torch, `batch --help` should not
            from .ray_runner import run_ray

            run_ray(todo, ray_address, done, workers=workers if not ray_address else None)
        else:
            from .pool import run_pool

            run_pool(todo, workers, done)
    finally:
        bar.close()
        ordered = [results[job.name] for job in jobs if job.name in results]
        csv_path, md_path = write_tables(out, ordered)
    return ordered, csv_path, md_path


@click.command(name="batch", help=HELP)
@click.argument("sessions", nargs=-1, required=True)
@click.option("--out", "out", required=True, type=click.Path(path_type=Path, file_okay=False),
              help="Batch folder: OUT/<session>/ per session, OUT/batch.csv and OUT/batch.md.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Local worker processes (default: the CPUs); 1 = one after another.")
@click.option("--ray", "ray_address", is_flag=False, flag_value="local", default=None, metavar="[ADDRESS]",
              help="Run on Ray: a cluster address (ray://host:10001, auto), or no value / 'local' for a Ray "
                   "instance on this machine. Give it after the sessions or as --ray=ADDRESS.")
@click.option("--keypoints", default=None,
              help="Keypoint store or OpenPose JSON folder, relative to each session (default: its newest store).")
@click.option("--detect", "detect", type=click.Choice(["mediapipe", "openpose", "openpose-json"]), default=None,
              help="Run the detector first (writes SESSION/keypoints/) and process its store; "
                   "openpose-json reads the folder --keypoints names.")
@click.option("--detect-config", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="YAML laid over configs/detect.yaml.")
@click.option("--lifting", type=click.Choice(["itp", "itp-sweep", "naive"]), default="itp", show_default=True)
@click.option("--config", "config_file", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="YAML with processing settings laid over configs/default.yaml.")
@click.option("--preset", default=None, help="Bundled processing preset (e.g. thesis_grasp).")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--evaluate", is_flag=True, help="Evaluate every session that has ground truth at --truth.")
@click.option("--truth", default="ground_truth/vicon.csv", show_default=True,
              help="Ground truth, relative to each session (Vicon Nexus CSV or TUM).")
@click.option("--evaluate-config", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="YAML overriding configs/evaluate.yaml.")
@click.option("--plots", is_flag=True, help="Write the evaluation plots too (slow).")
@click.option("--threads", type=click.IntRange(min=0), default=0,
              help="torch threads per session (default: the CPUs / workers).")
@click.option("--redo", is_flag=True, help="Process every session again, also those unchanged since the last run.")
@click.option("--progress/--no-progress", default=None, help="Progress bar (default: when stderr is a terminal).")
def batch(sessions: tuple[str, ...], out: Path, workers: int | None, ray_address: str | None,
          keypoints: str | None, detect: str | None, detect_config: Path | None, lifting: str,
          config_file: Path | None, preset: str | None, device: str, evaluate: bool, truth: str,
          evaluate_config: Path | None, plots: bool, threads: int, redo: bool, progress: bool | None) -> None:
    """SESSIONS: session folders, files listing one per line, or quoted globs ('lab/*/session_*')."""
    def absolute(path: Path | None) -> str | None:
        return str(path.expanduser().resolve()) if path is not None else None

    settings = Settings(lifting=lifting, config=absolute(config_file), preset=preset, device=device,
                        keypoints=keypoints, detect=detect, detect_config=absolute(detect_config),
                        evaluate=evaluate, truth=truth, evaluate_config=absolute(evaluate_config), plots=plots,
                        threads=threads)
    started = time.perf_counter()
    use_ray = ray_address is not None
    try:
        results, csv_path, md_path = run_batch(
            sessions, out, settings, workers=workers, use_ray=use_ray,
            ray_address=None if ray_address in (None, "local") else ray_address, redo=redo, echo=click.echo,
            progress=sys.stderr.isatty() if progress is None else progress)
    except (PlanError, ImportError) as exc:
        raise click.ClickException(str(exc)) from None
    failed = [r for r in results if r["status"] == "failed"]
    unchanged = sum(r.get("run") == "unchanged" for r in results)
    click.echo(f"{len(results)} session(s): {len(results) - len(failed)} ok ({unchanged} unchanged), "
               f"{len(failed)} failed, in {time.perf_counter() - started:.1f} s")
    click.echo(f"table: {csv_path}, {md_path}")
    if failed:
        click.get_current_context().exit(1)
