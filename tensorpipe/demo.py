"""``tensorpipe demo``: the main job on a bundled example, in one command.

Simulates a two-hand periodic inspection (a session in the recording format, the detector's
OpenPose JSON and a Vicon Nexus CSV of ground truth), processes it straight from the OpenPose
JSON, evaluates the trajectories against the Vicon export and writes the HTML report. Every step
is the same code the stand-alone commands run; the demo only chains them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from handtraj.tensorpipe.config import ConfigError
from handtraj.tensorpipe.output_guard import _sha256

#: marker file that identifies a folder written by ``tensorpipe demo`` (so --force may replace it)
DEMO_MARKER = "demo.json"


def _prepare(out: Path, force: bool) -> None:
    """Refuse a folder the demo did not write; with ``force``, delete exactly the files a finished
    demo recorded in its marker (unchanged since), never anything else."""
    if out.exists() and any(out.iterdir()):
        if not (out / DEMO_MARKER).is_file():
            raise click.ClickException(
                f"{out} exists and is not empty; the demo never overwrites data it did not write. "
                "Choose another --out."
            )
        if not force:
            raise click.ClickException(f"{out} holds a previous demo; pass --force to replace it, or choose another --out")
        _remove_previous_demo(out)
    out.mkdir(parents=True, exist_ok=True)


def _demo_files(out: Path) -> dict[str, str]:
    """Every file under ``out`` except the marker: relative path -> SHA-256."""
    return {str(p.relative_to(out)): _sha256(p) for p in sorted(out.rglob("*"))
            if (p.is_file() or p.is_symlink()) and p != out / DEMO_MARKER}


def _remove_previous_demo(out: Path) -> None:
    try:
        recorded = json.loads((out / DEMO_MARKER).read_text(encoding="utf-8")).get("files")
    except (OSError, ValueError, AttributeError):
        recorded = None
    if not isinstance(recorded, dict):
        raise click.ClickException(f"{out / DEMO_MARKER}: the previous demo did not finish, so what it wrote is not "
                                   "known; delete the folder yourself or choose another --out")
    for name, digest in _demo_files(out).items():
        if recorded.get(name) != digest:
            raise click.ClickException(f"{out / name} was not written by the demo (or changed since); refusing to "
                                       "delete it. Move it away or choose another --out")
    for name in recorded:
        (out / name).unlink(missing_ok=True)
    (out / DEMO_MARKER).unlink()
    for folder in sorted((p for p in out.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True):
        if not any(folder.iterdir()):
            folder.rmdir()


@click.command(name="demo", help="Simulate, process and evaluate a two-hand inspection in one go.")
@click.option("--out", "out", type=click.Path(path_type=Path, file_okay=False), default=Path("demo_out"),
              show_default=True, help="Folder for the session, trajectories, metrics and report.")
@click.option("--motion", type=click.Choice(["periodic", "traction", "torsion"]), default="periodic", show_default=True)
@click.option("--duration", type=float, default=12.0, show_default=True, help="Seconds of simulated demonstration.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--lifting", type=click.Choice(["itp", "itp-sweep", "naive"]), default="itp", show_default=True)
@click.option("--report/--no-report", default=True, show_default=True, help="Write the HTML report.")
@click.option("--force", is_flag=True, help="Replace a previous demo in --out.")
def demo(out: Path, motion: str, duration: float, seed: int, lifting: str, report: bool, force: bool) -> None:
    # the stages import torch: here, so `demo --help` stays light
    from handtraj.tensorpipe.evaluate import evaluate_output
    from handtraj.tensorpipe.evaluate.evaluation import format_table
    from handtraj.tensorpipe.process.pipeline import run_process, summary_lines
    from handtraj.tensorpipe.simulate import load_simulation_config, simulate_session

    started = time.perf_counter()
    _prepare(out, force)
    (out / DEMO_MARKER).write_text(json.dumps({"motion": motion, "duration_s": duration, "seed": seed,
                                               "lifting": lifting}, indent=2))
    session_dir, trajectories_dir = out / "session", out / "trajectories"

    try:
        sim_config = load_simulation_config(overrides={"motion": motion, "hands": 2, "duration_s": duration, "seed": seed})
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"[1/4] simulating {duration:g} s of a two-hand {motion} inspection ...")
    simulation = simulate_session(session_dir, sim_config, progress=True)
    click.echo(f"      {simulation.frames} frames stored of {simulation.offered} offered by the device; "
               f"{100 * simulation.occluded_fraction:.0f}% of joints occluded")

    click.echo(f"[2/4] processing from the OpenPose JSON (lifting: {lifting}) ...")
    result = run_process(session_dir, trajectories_dir, keypoints=simulation.openpose_dir, lifting=lifting, progress=True)
    for line in summary_lines(result):
        click.echo(f"      {line}")

    click.echo("[3/4] evaluating against the Vicon export ...")
    metrics = evaluate_output(trajectories_dir, simulation.vicon_csv)
    click.echo(format_table(metrics))
    import numpy as np

    with np.load(simulation.truth) as truth:
        true_offset = float(truth["clock_offset_s"])
    estimated = (metrics.get("clock") or {}).get("offset_s")
    if estimated is not None:
        click.echo(f"      clock offset estimated {estimated:+.3f} s (the simulator used {true_offset:+.3f} s)")

    report_path = None
    if report:
        from handtraj.tensorpipe.viz import write_report

        click.echo("[4/4] writing the report ...")
        report_path = write_report(trajectories_dir, progress=False)

    marker = json.loads((out / DEMO_MARKER).read_text())
    marker["files"] = _demo_files(out)  # what --force may delete next time, and nothing else
    (out / DEMO_MARKER).write_text(json.dumps(marker, indent=2))
    click.echo("")
    click.echo(f"done in {time.perf_counter() - started:.1f} s")
    click.echo(f"session:       {session_dir}")
    click.echo(f"trajectories:  {trajectories_dir / 'trajectory_left.csv'}, {trajectories_dir / 'trajectory_right.csv'}")
    click.echo(f"metrics:       {trajectories_dir / 'evaluation' / 'metrics.json'}")
    click.echo(f"plots:         {trajectories_dir / 'evaluation' / 'plots'}")
    if report_path is not None:
        click.echo(f"report:        {report_path}")
    click.echo(f"next:          tensorpipe robot {trajectories_dir} --export joint --export ros   "
               "(can a KUKA iiwa follow them?)")
