"""`tensorpipe evaluate OUT --truth FILE`: compare trajectories with motion-capture ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import click

from handtraj.tensorpipe.config import ConfigError


@click.command(help="Compare trajectories with motion-capture ground truth.")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--truth", "truth", required=True, type=click.Path(path_type=Path),
              help="Vicon Nexus CSV export, or a 't x y z qx qy qz qw' file (TUM style).")
@click.option("--hand", type=click.Choice(["left", "right"]), default=None,
              help="Evaluate one hand (default: every hand with a trajectory and a marker).")
@click.option("--marker", default=None, help="Ground-truth marker for --hand's position (default LFIN / RFIN).")
@click.option("--time-offset", "time_offset", type=float, default=None,
              help="Fixed clock offset in seconds, t_truth = t_ours + offset (default: estimated).")
@click.option("--transform", "transform", type=click.Path(path_type=Path), default=None,
              help="Known camera-to-truth 4x4 transform (.json/.yaml/.npy/.txt), instead of registration.")
@click.option("--scale/--no-scale", default=None, help="Estimate a scale in the registration (default: config).")
@click.option("--config", "config_path", type=click.Path(path_type=Path), default=None,
              help="YAML overriding configs/evaluate.yaml.")
@click.option("--plots", "plots_dir", type=click.Path(path_type=Path), default=None,
              help="Folder for PNG plots (default OUT/evaluation/plots).")
@click.option("--no-plots", is_flag=True, help="Write no plots.")
@click.option("--lenient", is_flag=True, help="Read malformed ground-truth rows as missing instead of failing.")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON instead of the table.")
@click.option("--force", is_flag=True, help="Replace the files a previous evaluate wrote (never other files).")
def evaluate(out: Path, truth: Path, hand: str | None, marker: str | None, time_offset: float | None,
             transform: Path | None, scale: bool | None, config_path: Path | None, plots_dir: Path | None,
             no_plots: bool, lenient: bool, as_json: bool, force: bool) -> None:
    from .evaluation import evaluate_output, format_table

    if marker is not None and hand is None:
        first = marker.split(":")[-1][:1].upper()
        if first not in ("L", "R"):
            raise click.ClickException(f"--marker {marker}: say which hand it is on with --hand left/right")
        hand = "left" if first == "L" else "right"
    try:
        report = evaluate_output(out, truth, hands=[hand] if hand else None, marker=marker, time_offset_s=time_offset,
                                 transform_path=transform, estimate_scale=scale,
                                 plots_dir=False if no_plots else plots_dir, config_path=config_path,
                                 strict=not lenient, force=force, say=lambda text: click.echo(text, err=True))
    except (ValueError, KeyError, OSError, ConfigError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        raise click.ClickException(str(message)) from None
    if as_json:
        click.echo(json.dumps(report, indent=2))
    else:
        click.echo(format_table(report))
        click.echo(f"written: {Path(out) / 'evaluation' / 'metrics.json'}, {Path(out) / 'evaluation' / 'table.md'}")
        for problem in report.get("problems", [])[:10]:
            click.echo(f"warning: {problem}", err=True)
