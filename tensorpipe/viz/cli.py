"""``tensorpipe view``, ``render`` and ``report``: the visual outputs of a processing output folder."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click

from handtraj.tensorpipe.config import ConfigError
from handtraj.tensorpipe.output_guard import OutputGuardError
from handtraj.tensorpipe.process.outputs import OutputError
from handtraj.tensorpipe.viz.config import VizConfig, load_viz_config

OUT_ARGUMENT = click.argument("out", type=click.Path(file_okay=False, path_type=Path))
CONFIG_OPTION = click.option("--config", "config_path", type=click.Path(dir_okay=False, exists=True, path_type=Path),
                             help="YAML with viz settings laid over configs/viz.yaml.")
FORCE_OPTION = click.option("--force", is_flag=True, help="Replace the files an earlier run of this command wrote "
                                                           "(a file it did not write is never replaced).")


def _config(path: Path | None) -> VizConfig:
    try:
        return load_viz_config(path)
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None


def _check_output(path: Path | None, force: bool) -> None:
    # Files inside OUT are derived and regenerated; a file the user names is only replaced on request.
    if path is not None and path.exists() and not force:
        raise click.ClickException(f"{path} already exists; pass --force to replace it")


@click.command("view")
@OUT_ARGUMENT
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), help="The .rrd to write [OUT/recording.rrd].")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True, help="Log every n-th frame's images and keypoints.")
@click.option("--depth-every", type=click.IntRange(min=1), default=None,
              help="Log every n-th logged frame's depth (depth is most of the file) [rerun.depth_every].")
@click.option("--no-images", is_flag=True, help="Leave RGB and depth out (small file; trajectories and skeletons only).")
@CONFIG_OPTION
@FORCE_OPTION
def view(out: Path, output: Path | None, every: int, depth_every: int | None, no_images: bool, config_path: Path | None,
         force: bool) -> None:
    """Write a Rerun recording (.rrd) of processing output OUT: RGB, depth, 2D keypoints, 3D skeletons,
    orientation frames, trajectories and ground truth, on one timeline."""
    from handtraj.tensorpipe.viz.rerun_log import write_recording

    _check_output(output, force)
    try:
        config = _config(config_path)
        if depth_every is not None:
            config = dataclasses.replace(config, rerun=dataclasses.replace(config.rerun, depth_every=depth_every))
        result = write_recording(out, output, every=every, with_images=not no_images, config=config)
    except OutputError as exc:
        raise click.ClickException(str(exc)) from None
    for problem in result.problems:
        click.echo(f"warning: {problem}", err=True)
    click.echo(f"wrote {result.path} ({result.frames_logged} frames, {result.path.stat().st_size / 1e6:.1f} MB)")
    click.echo(f"open it with:  rerun {result.path}    (the viewer comes with `pip install rerun-sdk`)")


@click.command("render")
@OUT_ARGUMENT
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), help="The MP4 to write [OUT/render/overlay.mp4].")
@click.option("-f", "--frame", "frames", type=click.IntRange(min=0), multiple=True,
              help="Session position to write as a PNG still (repeatable) [evenly spaced ones, render.stills].")
@click.option("--stills-only", is_flag=True, help="Write the PNG stills, no video.")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True, help="Draw every n-th processed frame in the video.")
@CONFIG_OPTION
@FORCE_OPTION
def render(out: Path, output: Path | None, frames: tuple[int, ...], stills_only: bool, every: int,
           config_path: Path | None, force: bool) -> None:
    """Write an MP4 of the registered RGB with the 2D skeletons, orientation frames and a 3D inset,
    and PNG stills of chosen frames, into OUT/render/."""
    from handtraj.tensorpipe.viz.overlay_video import render_video

    _check_output(output, force)
    try:
        result = render_video(out, output, still_positions=list(frames) if frames else None, video=not stills_only,
                              every=every, config=_config(config_path), force=force)
    except (OutputError, OutputGuardError) as exc:
        raise click.ClickException(str(exc)) from None
    for problem in result.problems:
        click.echo(f"warning: {problem}", err=True)
    if result.video is not None:
        click.echo(f"wrote {result.video} ({result.frames_written} frames)")
    for still in result.stills:
        click.echo(f"wrote {still}")


@click.command("report")
@OUT_ARGUMENT
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), help="The HTML page to write [OUT/report.html].")
@CONFIG_OPTION
@FORCE_OPTION
def report(out: Path, output: Path | None, config_path: Path | None, force: bool) -> None:
    """Write a self-contained HTML report of processing output OUT (plots and stills embedded)."""
    from handtraj.tensorpipe.viz.report import write_report

    _check_output(output, force)
    try:
        path = write_report(out, output, config=_config(config_path), force=force)
    except (OutputError, OutputGuardError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"wrote {path}")
    click.echo(f"open it in a browser:  file://{path.resolve()}")
