"""``tensorpipe record``, ``tensorpipe import`` and ``tensorpipe check``."""

from __future__ import annotations

import json
import logging
import signal
import sys
from pathlib import Path

import click

from handtraj.tensorpipe.config import ConfigError

log = logging.getLogger(__name__)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WIDTHxHEIGHT such as 512x424, got {text!r}") from None
    return width, height


def _parse_stall(text: str) -> tuple[float, float]:
    try:
        every, length = (float(v) for v in text.split(":"))
    except ValueError:
        raise click.BadParameter(f"expected EVERY_S:LENGTH_S such as 10:0.5, got {text!r}") from None
    return every, length


class _Progress:
    """tqdm bar of written frames with offered / dropped / queue length beside it."""

    def __init__(self, total: int | None, enabled: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=total, unit="frame", desc="recording", disable=not enabled, dynamic_ncols=True,
                        file=sys.stderr)

    def __call__(self, counters: dict[str, int], queued: int) -> None:
        self.bar.n = counters["written"]
        if self.bar.total is not None and self.bar.n > self.bar.total:
            # the total is an estimate (duration x nominal rate); a device delivering a frame
            # early or a little faster goes past it, and the bar must not read 92/90
            self.bar.total = self.bar.n
        self.bar.set_postfix(offered=counters["offered"], dropped=counters["dropped"], queue=queued, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


@click.command(name="record")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--device", "device_name", type=click.Choice(["fake", "kinect"]), default="kinect", show_default=True)
@click.option("--duration", type=float, default=None, help="Seconds to record (default: until Ctrl-C).")
@click.option("--frames", "max_frames", type=int, default=None, help="Stop after this many frames offered by the device.")
@click.option("--rate", type=float, default=None, help="Fake device frame rate in Hz (the Kinect runs at 30).")
@click.option("--size", type=str, default=None, help="Fake device frame size WIDTHxHEIGHT (default 512x424).")
@click.option("--jitter", type=float, default=None, help="Fake device: delivery jitter, standard deviation in ms.")
@click.option("--stall", type=str, default=None, help="Fake device: EVERY_S:LENGTH_S, stalls losing frames.")
@click.option("--keep-color/--no-keep-color", default=None, help="Also keep the full 1920x1080 colour + depth mapped onto it.")
@click.option("--serial", type=str, default=None, help="Kinect serial number (default: the first one).")
@click.option("--pipeline", type=click.Choice(["auto", "cuda", "opencl", "opengl", "cpu"]), default=None,
              help="libfreenect2 depth decoding back end.")
@click.option("--writers", type=int, default=None, help="Writer threads.")
@click.option("--queue", "queue_size", type=int, default=None, help="Frames buffered between capture and disk.")
@click.option("--fsync/--no-fsync", default=None, help="fsync each file before its rename (power-loss safety).")
@click.option("--resume", is_flag=True, help="OUT exists: record into a new part OUT/parts/NNN/ instead of refusing.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="YAML laid over configs/record.yaml.")
@click.option("--progress/--no-progress", default=True, help="Live counters on stderr.")
@click.option("--fake-fail-after", type=int, default=None, hidden=True,
              help="Fake device: behave as unplugged after N frames (tests).")
def record(out: Path, device_name: str, duration: float | None, max_frames: int | None, rate: float | None,
           size: str | None, jitter: float | None, stall: str | None, keep_color: bool | None, serial: str | None,
           pipeline: str | None, writers: int | None, queue_size: int | None, fsync: bool | None, resume: bool,
           config_path: Path | None, progress: bool, fake_fail_after: int | None) -> None:
    """Record a session from a Kinect v2 (or the fake device) into OUT.

    Stops after --duration / --frames or at Ctrl-C, which writes every queued frame and closes the
    session cleanly. OUT must not exist (or be empty) unless --resume.
    """
    from handtraj.tensorpipe.session import SessionError, SessionWriter

    from .devices import DeviceError, FakeDevice
    from .recorder import Recorder
    from .settings import load_record_settings

    overrides: dict = {"fake": {}, "kinect": {}, "recorder": {}, "session": {}}
    if rate is not None:
        if device_name == "kinect":
            raise click.ClickException("--rate applies to the fake device; the Kinect v2 runs at 30 Hz")
        overrides["fake"]["rate_hz"] = rate
    if size is not None:
        overrides["fake"]["width"], overrides["fake"]["height"] = _parse_size(size)
    if jitter is not None:
        overrides["fake"]["jitter_ms"] = jitter
    if stall is not None:
        overrides["fake"]["stall_every_s"], overrides["fake"]["stall_s"] = _parse_stall(stall)
    if fake_fail_after is not None:
        overrides["fake"]["fail_after_frames"] = fake_fail_after
    if keep_color is not None:
        overrides["fake"]["keep_color"] = overrides["kinect"]["keep_color"] = keep_color
    if serial is not None:
        overrides["kinect"]["serial"] = serial
    if pipeline is not None:
        overrides["kinect"]["pipeline"] = pipeline
    if writers is not None:
        overrides["recorder"]["writers"] = writers
    if queue_size is not None:
        overrides["recorder"]["queue_size"] = queue_size
    if fsync is not None:
        overrides["session"]["fsync"] = fsync
    if duration is not None and duration <= 0:
        raise click.BadParameter("--duration must be positive")
    if max_frames is not None and max_frames <= 0:
        raise click.BadParameter("--frames must be positive")
    try:
        settings = load_record_settings(config_path, overrides)
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None

    try:
        if device_name == "fake":
            device = FakeDevice(settings.fake)
        else:
            from .kinect import KinectV2Device

            device = KinectV2Device(settings.kinect)
    except DeviceError as exc:
        raise click.ClickException(str(exc)) from None

    # The Kinect's intrinsics are read at start(); the fake device knows them up front.
    try:
        device.start()
    except DeviceError as exc:
        raise click.ClickException(f"cannot start the device: {exc}") from None
    try:
        writer = SessionWriter(out, device.camera, nominal_rate_hz=device.nominal_rate_hz,
                               depth_unit=device.depth_unit, device=device.info,
                               frames_per_folder=settings.session.frames_per_folder, streams=device.streams,
                               resume=resume, fsync=settings.session.fsync,
                               jpeg_quality=settings.session.jpeg_quality)
    except SessionError as exc:
        device.stop()
        raise click.ClickException(str(exc)) from None
    writer.manifest["extra"]["record_settings"] = {"recorder": vars(settings.recorder).copy(),
                                                   "session": vars(settings.session).copy()}

    total = max_frames or (int(duration * device.nominal_rate_hz) if duration else None)
    bar = _Progress(total, progress)
    previous_term = _sigterm_as_interrupt()
    try:
        result = Recorder(device, writer, settings.recorder, on_progress=bar).run(duration, max_frames)
    finally:
        bar.close()
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    c = result.counters
    click.echo(f"{writer.path}: {c['written']} frames written, {c['dropped']} dropped of {c['offered']} offered "
               f"in {result.elapsed_s:.1f} s ({result.stop_reason}); queue high water {result.queue_high_water}",
               err=True)
    for error in result.errors:
        click.echo(f"warning: {error}", err=True)
    if not result.ended_cleanly:
        raise click.ClickException(
            f"recording stopped: {result.stop_reason}. The {c['written']} frames written are intact; "
            f"run `tensorpipe check {out}` to see them."
        )


def _sigterm_as_interrupt():
    """SIGTERM ends a recording like Ctrl-C (drain and close), when we run in the main thread."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


@click.command(name="import")
@click.argument("source", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("destination", type=click.Path(path_type=Path))
@click.option("--camera", "camera_path", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Calibration of the registered frame: OpenCV YAML (calib_ir.yaml) or a YAML with a camera: mapping.")
@click.option("--intrinsics", type=str, default=None, help="fx,fy,cx,cy[,width,height] in pixels.")
@click.option("--rate", type=float, default=30.0, show_default=True,
              help="Nominal rate for the SYNTHETIC timestamps (position / rate).")
@click.option("--copy", "copy_files", is_flag=True, help="Copy files instead of hard-linking them.")
@click.option("--depth-unit", type=click.Choice(["auto", "mm", "m"]), default="auto", show_default=True,
              help="Unit of float depth in the source (uint16 is always mm).")
@click.option("--frames-per-folder", type=int, default=500, show_default=True)
def import_session(source: Path, destination: Path, camera_path: Path | None, intrinsics: str | None, rate: float,
                   copy_files: bool, depth_unit: str, frames_per_folder: int) -> None:
    """Import a thesis-era folder of numbered .jpg + .npy frames (no manifest) as a session.

    The source has no timestamps: the session's are synthetic (position / --rate) and the
    manifest says so. The source files are hard-linked or copied, never moved or changed.
    """
    from handtraj.kernels.intrinsics import PinholeCamera
    from handtraj.tensorpipe.session import SessionError, SessionExistsError

    from .importer import camera_from_file, import_folder

    if camera_path is not None and intrinsics is not None:
        raise click.UsageError("give --camera or --intrinsics, not both")
    camera, camera_source = None, ""
    try:
        if camera_path is not None:
            camera, camera_source = camera_from_file(camera_path), str(camera_path)
        elif intrinsics is not None:
            values = [float(v) for v in intrinsics.split(",")]
            if len(values) not in (4, 6):
                raise ValueError("expected 4 or 6 numbers")
            width, height = (int(values[4]), int(values[5])) if len(values) == 6 else (512, 424)
            camera = PinholeCamera(*values[:4], width=width, height=height)
            camera_source = f"--intrinsics {intrinsics}"
    except (OSError, ValueError) as exc:
        raise click.ClickException(f"camera: {exc}") from None
    if camera is None:
        click.echo("warning: no --camera / --intrinsics: using the thesis' Kinect v2 intrinsics "
                   "(configs/kinect2.yaml); every device differs a little", err=True)
    if not rate > 0:
        raise click.BadParameter("--rate must be positive")
    try:
        result = import_folder(source, destination, camera=camera, camera_source=camera_source, rate_hz=rate,
                               link=not copy_files, source_depth_unit=depth_unit, frames_per_folder=frames_per_folder)
    except SessionExistsError:
        # the session's own message offers resuming, which only `record --resume` does
        raise click.ClickException(f"{destination} already holds data; refusing to overwrite it: "
                                   "import into a new folder") from None
    except SessionError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{result.session}: {result.frames} frames imported ({result.linked} hard-linked, {result.copied} copied, "
               f"{result.converted} depth maps converted from {result.source_depth} to {result.depth_unit}); "
               f"timestamps are SYNTHETIC: position / {rate:g} Hz", err=True)
    for message in result.unpaired + result.skipped:
        click.echo(f"warning: {message}", err=True)


@click.command(name="check")
@click.argument("session", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--gap-factor", type=float, default=1.5, show_default=True,
              help="An interval longer than this many median intervals is a gap.")
def check(session: Path, as_json: bool, gap_factor: float) -> None:
    """Validate a session: files, timestamps, gaps, depth statistics.

    Exit status 0: intact; 1: damaged (bad frames listed); 2: incomplete (cut off) but every
    listed frame is good.
    """
    from .checker import check_session, format_report

    report = check_session(session, gap_factor=gap_factor)
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else format_report(report))
    if report.status:
        # SystemExit rather than ctx.exit: tensorpipe.cli.main runs click with standalone_mode=False
        # and does not pass on the code click returns.
        sys.exit(report.status)
