"""``tensorpipe process SESSION --out OUT``: the click command over :func:`pipeline.run_process`.

The pipeline (torch, kornia, scipy) is imported when the command runs, so ``process --help``
stays light.
"""

from __future__ import annotations

import shlex
import sys
import warnings
from pathlib import Path

import click

from handtraj.tensorpipe.config import LIFTING_METHODS, ConfigError
from handtraj.tensorpipe.session import SessionError

#: ``--lifting`` choices (pipeline.LIFTING_MODES, without importing the pipeline)
LIFTING_MODES = tuple(LIFTING_METHODS)


@click.command(name="process")  # help: the docstring (the top-level CLI lists its own one-liner)
@click.argument("session", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder (new, empty, or a previous process output).")
@click.option("--keypoints", type=click.Path(path_type=Path), default=None,
              help="Keypoint store (.npz) or folder of OpenPose *_keypoints.json; default: the session's newest store.")
@click.option("--lifting", type=click.Choice(LIFTING_MODES), default=None,
              help="fit = the hand model fitted to all frames (default, lifting.method), itp = the thesis' ITP with "
                   "the exact solve, itp-sweep = the thesis' 5 mm sweep, naive = depth under every keypoint.")
@click.option("--config", "config_file", type=click.Path(path_type=Path), default=None,
              help="YAML file with settings laid over configs/default.yaml.")
@click.option("--preset", default=None, help="Bundled preset under the config file (e.g. thesis_grasp).")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--force", is_flag=True, help="Write into a non-empty folder that is not a previous process output.")
@click.option("--progress/--no-progress", default=None, help="Progress bar (default: when stderr is a terminal).")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="torch CPU threads. 1 is fastest for this workload of many small tensor operations, "
                   "and it does not stall when other jobs share the cores.")
def process(session: Path, out_dir: Path, keypoints: Path | None, lifting: str | None, config_file: Path | None,
            preset: str | None, device: str, force: bool, progress: bool | None, threads: int) -> None:
    """Session + keypoints to filtered, resampled 6-DoF hand trajectories."""
    from handtraj.tensorpipe.keypoints.store import KeypointStoreError

    from .outputs import OutputError
    from .pipeline import ProcessError, ProcessWarning, run_process, summary_lines

    show_progress = sys.stderr.isatty() if progress is None else progress
    with warnings.catch_warnings():
        # degradations are logged and listed in the summary; no Python warning trace on the terminal
        warnings.simplefilter("ignore", ProcessWarning)
        try:
            # keep_arrays=False: memory flat in the session's length (the files are the same)
            result = run_process(session, out_dir, keypoints=keypoints, lifting=lifting, config=config_file,
                                 device=device, preset=preset, force=force, progress=show_progress,
                                 command=_command_line(), keep_arrays=False, threads=threads)
        except (ConfigError, KeypointStoreError, SessionError, OutputError, ProcessError) as exc:
            raise click.ClickException(str(exc)) from None
    for line in summary_lines(result):
        click.echo(line)
    for message in result.warnings:
        click.echo(f"warning: {message}", err=True)


def _command_line() -> str | None:
    """The shell command that started this run (None when called through another program, e.g. tests)."""
    if Path(sys.argv[0]).name != "tensorpipe":
        return None
    return shlex.join(["tensorpipe", *sys.argv[1:]])
