"""``tensorpipe demo``: the main job on a bundled example, in one command.

Simulates a two-hand periodic inspection (a session in the recording format, the detector's
OpenPose JSON and a Vicon Nexus CSV of ground truth), processes it straight from the OpenPose
JSON, evaluates the trajectories against the Vicon export and writes the HTML report. Every step
is the same code the stand-alone commands run; the demo only chains them.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import click

#: marker file that identifies a folder written by ``tensorpipe demo`` (so --force may replace it)
DEMO_MARKER = "demo.json"


def _prepare(out: Path, force: bool) -> None:
    if out.exists() and any(out.iterdir()):
        if not (out / DEMO_MARKER).is_file():
            raise click.ClickException(
                f"{out} exists and is not empty; the demo never overwrites data it did not write. "
                "Choose another --out."
            )
        if not force:
            raise click.ClickException(f"{out} holds a previous demo; pass --force to replace it, or choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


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
    from handtraj.tensorpipe.config import ConfigError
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
