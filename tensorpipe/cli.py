"""The ``tensorpipe`` command: one sub-command per pipeline stage.

Sub-commands are imported only when they run, so ``tensorpipe --help`` stays fast and a stage
whose optional dependency is missing does not break the others.
"""

from __future__ import annotations

import importlib
import logging
import sys

import click

from handtraj.tensorpipe import __version__

#: command name -> "module:attribute" of its click command
COMMANDS = {
    "record": "handtraj.tensorpipe.record.cli:record",
    "import": "handtraj.tensorpipe.record.cli:import_session",
    "check": "handtraj.tensorpipe.record.cli:check",
    "detect": "handtraj.tensorpipe.keypoints.cli:detect",
    "simulate": "handtraj.tensorpipe.simulate.cli:simulate",
    "process": "handtraj.tensorpipe.process.cli:process",
    "evaluate": "handtraj.tensorpipe.evaluate.cli:evaluate",
    "robot": "handtraj.tensorpipe.robot.cli:robot",
    "view": "handtraj.tensorpipe.viz.cli:view",
    "render": "handtraj.tensorpipe.viz.cli:render",
    "report": "handtraj.tensorpipe.viz.cli:report",
    "demo": "handtraj.tensorpipe.demo:demo",
    "export": "handtraj.tensorpipe.export.cli:export",
    "batch": "handtraj.tensorpipe.batch.cli:batch",
    "live": "handtraj.tensorpipe.live.cli:live",
}

HELP = {
    "record": "Record a session from a Kinect v2 (or the fake device).",
    "import": "Import a thesis-era folder of numbered .jpg + .npy frames as a session.",
    "check": "Validate a session: files, timestamps, gaps, depth statistics.",
    "detect": "Detect 2D hand keypoints into the session's keypoint store.",
    "simulate": "Simulate an inspection session with ground truth.",
    "process": "Session + keypoints to filtered, resampled 6-DoF hand trajectories.",
    "evaluate": "Compare trajectories with motion-capture ground truth.",
    "robot": "Check whether a KUKA LBR iiwa 14 can follow the trajectories; export them.",
    "view": "Write a Rerun recording of a processed session.",
    "render": "Write an MP4 / PNG stills of the 2D and 3D skeletons.",
    "report": "Write a self-contained HTML report.",
    "demo": "Simulate, process and evaluate a two-hand inspection in one go.",
    "export": "Export processed sessions as a LeRobot dataset or a robomimic-style HDF5 file.",
    "batch": "Process many sessions (resumable) on a local process pool or a Ray cluster; one combined table.",
    "live": "Stream hand poses and gripper aperture live (Kinect, fake device or a replayed session) over UDP / ROS 2.",
}


class LazyGroup(click.Group):
    """A click group whose sub-commands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        target = COMMANDS.get(name)
        if target is None:
            return None
        module_name, attribute = target.split(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            message = f"`tensorpipe {name}` is not available: {exc}"

            @click.command(name=name, help=HELP[name], context_settings={"ignore_unknown_options": True})
            @click.argument("args", nargs=-1, type=click.UNPROCESSED)
            def unavailable(args: tuple[str, ...]) -> None:
                raise click.ClickException(message)

            return unavailable
        return getattr(module, attribute)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # Help text without importing every stage.
        with formatter.section("Commands"):
            formatter.write_dl([(name, HELP[name]) for name in COMMANDS])


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="tensorpipe")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def cli(verbose: int) -> None:
    """Recorded RGB-D hand demonstrations to robot-ready 6-DoF hand trajectories."""
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def main(argv: list[str] | None = None) -> int:
    try:
        # With standalone_mode=False click returns a command's ctx.exit(code) as the result.
        result = cli.main(args=argv, prog_name="tensorpipe", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        return 130
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Exit as exc:
        return exc.exit_code
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
