"""``tensorpipe export OUT... --format lerobot|hdf5 --out DATASET``."""

from __future__ import annotations

import time

import click

from .episodes import load_episodes
from .target import ExportError


@click.command("export")
@click.argument("outputs", nargs=-1, required=True, type=click.Path(file_okay=False, path_type=str))
@click.option("--format", "format_", type=click.Choice(["lerobot", "hdf5"]), required=True,
              help="lerobot: a LeRobot v3.0 dataset folder; hdf5: one robomimic-style .hdf5 file.")
@click.option("--out", "target", required=True, type=click.Path(path_type=str),
              help="The dataset folder (lerobot) or file (hdf5) to write.")
@click.option("--fps", type=int, default=None,
              help="Export rate in Hz, a divisor of the trajectory rate (default: the highest such rate "
                   "not above the camera's).")
@click.option("--dtype", type=click.Choice(["float32", "float64"]), default=None,
              help="Of state and action (default: float32 for lerobot, float64 for hdf5).")
@click.option("--task", default="human hand demonstration", show_default=True,
              help="LeRobot task string of every episode.")
@click.option("--no-video", is_flag=True, help="lerobot: leave out the RGB video.")
@click.option("--images", is_flag=True, help="hdf5: add obs/rgb (N, H, W, 3).")
@click.option("--depth", is_flag=True, help="hdf5: add obs/depth (N, H, W, 1) metres.")
@click.option("--force", is_flag=True, help="Replace an earlier export at --out (never anything else).")
def export(outputs, format_, target, fps, dtype, task, no_video, images, depth, force) -> None:
    """Export processed sessions (OUT folders of `tensorpipe process`) as learning data.

    One episode per session. State and action: each hand's position (m), unit quaternion (w first)
    and gripper aperture (m), plus the arm's joint targets (rad) where `tensorpipe robot` exported
    them. Sessions that cannot be used are skipped with the reason.
    """
    started = time.perf_counter()
    episodes, skipped = load_episodes(outputs, fps=fps)
    for reason in skipped:
        click.echo(f"skipped: {reason}", err=True)
    try:
        if format_ == "lerobot":
            from .lerobot import write_lerobot

            record = write_lerobot(episodes, target, task=task, dtype=dtype or "float32", video=not no_video,
                                   force=force, skipped=skipped)
        else:
            from .hdf5 import write_hdf5

            record = write_hdf5(episodes, target, dtype=dtype or "float64", images=images, depth=depth,
                                force=force, skipped=skipped)
    except ExportError as exc:
        raise click.ClickException(str(exc)) from None
    steps = sum(e["steps"] for e in record["episodes"])
    for reason in record["skipped"][len(skipped):]:
        click.echo(f"skipped: {reason}", err=True)
    for episode in record["episodes"]:
        for note in episode["notes"]:
            click.echo(f"note: {episode['out_dir']}: {note}", err=True)
    click.echo(f"wrote {target} ({format_}): {len(record['episodes'])} episodes, {steps} steps at {record['fps']} Hz "
               f"in {time.perf_counter() - started:.1f} s")
