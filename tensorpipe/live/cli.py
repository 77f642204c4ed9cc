"""``tensorpipe live``: poses streamed while the person demonstrates (or a session replayed)."""

from __future__ import annotations

import json
from pathlib import Path

import click


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise click.BadParameter(f"--udp must be HOST:PORT, got {text!r}")
    return host.strip("[]") or "127.0.0.1", int(port)


@click.command()
@click.option("--replay", "replay", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Replay this session at its recorded timestamps instead of a device.")
@click.option("--device", "device_name", type=click.Choice(["kinect", "fake"]), default=None,
              help="Live from a Kinect v2 or the fake device of `record` (default: kinect without --replay).")
@click.option("--keypoints", "keypoints", type=click.Path(exists=True, path_type=Path), default=None,
              help="Replay only: a keypoint store or OpenPose JSON folder instead of running the detector.")
@click.option("--udp", "udp", type=str, default=None, help="Send JSON lines to HOST:PORT (default: configs/live.yaml).")
@click.option("--no-udp", is_flag=True, help="Do not send UDP messages.")
@click.option("--ros/--no-ros", "ros", default=None,
              help="Publish ROS 2 PoseStamped + TF (default: when rclpy is importable).")
@click.option("--rerun", "rerun_view", is_flag=True, help="Show the poses in a Rerun viewer (needs rerun-sdk).")
@click.option("--rerun-save", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the Rerun view to this .rrd file instead of a viewer.")
@click.option("--record", "record_to", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Also record the frames to this new session folder, as `record` writes them.")
@click.option("--stats", "stats_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write latencies, drops and rates as JSON here at the end.")
@click.option("--frames", "max_frames", type=int, default=None, help="Stop after this many frames.")
@click.option("--duration", type=float, default=None, help="Device: stop after this many seconds.")
@click.option("--speed", type=float, default=1.0, show_default=True, help="Replay speed factor.")
@click.option("--unpaced", is_flag=True, help="Replay as fast as the pipeline takes frames (no real-time pacing).")
@click.option("--lossless", is_flag=True, help="Queues wait instead of dropping (replay: every frame is lifted).")
@click.option("--queue-size", type=int, default=None, help="Frames queued in front of each stage.")
@click.option("--fit-iterations", type=int, default=None, help="Online fit: L-BFGS iterations per frame.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Processing YAML over configs/default.yaml (depth, filter, palm frame, gripper).")
@click.option("--live-config", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="YAML over configs/live.yaml.")
@click.option("--quiet", is_flag=True, help="No live status line.")
def live(replay, device_name, keypoints, udp, no_udp, ros, rerun_view, rerun_save, record_to, stats_path, max_frames,
         duration, speed, unpaced, lossless, queue_size, fit_iterations, config_path, live_config, quiet) -> None:
    """Stream per-hand 6-DoF poses and gripper aperture at camera rate (UDP JSON lines, ROS 2, Rerun).

    Capture -> detect -> online lifting fit -> causal filter -> palm frame and aperture, each stage
    on its own thread behind a bounded queue: a frame the pipeline cannot keep up with is dropped
    and counted. The UDP message schema is in the README ("Live") and tensorpipe/live/messages.py.
    """
    from handtraj.tensorpipe.config import ConfigError, load_processing_config
    from handtraj.tensorpipe.session import SessionError

    from .settings import load_live_settings

    if replay is not None and device_name is not None:
        raise click.UsageError("give --replay SESSION or --device, not both")
    if keypoints is not None and replay is None:
        raise click.UsageError("--keypoints replays stored keypoints and needs --replay SESSION")
    if max_frames is not None and max_frames <= 0:
        raise click.BadParameter("--frames must be positive")
    overrides: dict = {"pipeline": {}, "fit": {}, "udp": {}}
    if lossless:
        overrides["pipeline"]["when_full"] = "wait"
    if queue_size is not None:
        overrides["pipeline"]["queue_size"] = queue_size
    if fit_iterations is not None:
        overrides["fit"]["iterations"] = fit_iterations
    if quiet:
        overrides["pipeline"]["print_every_s"] = 0.0
    if udp is not None:
        overrides["udp"]["host"], overrides["udp"]["port"] = _address(udp)
    try:
        settings = load_live_settings(live_config, overrides)
        config = load_processing_config(config_path, overrides={"filter": {"zero_phase": False}})
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None
    try:
        result = run_live(settings, config, replay=replay, device_name=device_name or "kinect", keypoints=keypoints,
                          udp=not no_udp, ros=ros, rerun_view=rerun_view, rerun_save=rerun_save, record_to=record_to,
                          max_frames=max_frames, duration=duration, speed=speed, paced=not unpaced)
    except (SessionError, ValueError, RuntimeError, OSError, ImportError) as exc:
        # a session or keypoint file that cannot be read, a device that cannot start, a missing detector
        raise click.ClickException(str(exc)) from None
    summary = result.as_dict()
    for line in summary_lines(result):
        click.echo(line, err=True)
    if stats_path is not None:
        stats_path.write_text(json.dumps(summary, indent=2) + "\n")
        click.echo(f"statistics: {stats_path}", err=True)
    if result.stop_reason.startswith("source error"):
        raise click.ClickException(result.stop_reason)


def run_live(settings, config, *, replay=None, device_name="kinect", keypoints=None, udp=True, ros=None,
             rerun_view=False, rerun_save=None, record_to=None, max_frames=None, duration=None, speed=1.0,
             paced=True, extra_sinks=(), keypoint_provider=None):
    """The whole command from Python (tests, benchmarks); returns the :class:`~.pipeline.LiveResult`."""
    from .hand_state import HandState, OnlineLift
    from .pipeline import LivePipeline, print_status

    need_rgb = keypoints is None or record_to is not None
    if replay is not None:
        from handtraj.tensorpipe.session import Session

        from .sources import ReplaySource

        session = Session.open(replay)
        if len(session) == 0:
            raise ValueError(f"session {replay} has no frames")
        source = ReplaySource(session, paced=paced, need_rgb=need_rgb, speed=speed, limit=max_frames)
    else:
        from handtraj.tensorpipe.record.devices import DeviceError

        from .sources import DeviceSource

        session = None
        try:
            if device_name == "fake":
                from handtraj.tensorpipe.record.devices import FakeDevice
                from handtraj.tensorpipe.record.settings import load_record_settings

                device = FakeDevice(load_record_settings().fake)
            else:
                from handtraj.tensorpipe.record.kinect import KinectV2Device
                from handtraj.tensorpipe.record.settings import load_record_settings

                device = KinectV2Device(load_record_settings().kinect)
            source = DeviceSource(device, settings.source.read_timeout_s, settings.source.device_timeout_s,
                                  limit=max_frames, duration_s=duration)
        except DeviceError as exc:
            raise RuntimeError(f"cannot start the {device_name} device: {exc}") from None
    if keypoint_provider is not None:
        provider = keypoint_provider
    elif keypoints is not None:
        from .detection import StoredKeypoints

        provider = StoredKeypoints(keypoints, session)
    else:
        from handtraj.tensorpipe.keypoints.detect import load_detect_config

        from .detection import TrackerKeypoints

        detect = load_detect_config()
        provider = TrackerKeypoints(detect.mediapipe, detect.outside_margin_px)
    sinks = list(extra_sinks)
    if udp:
        from .udp import UdpSink

        sinks.append(UdpSink(settings.udp.host, settings.udp.port))
    from .ros import ros_available

    if ros or (ros is None and ros_available()):
        if not ros_available():
            raise RuntimeError("--ros: rclpy is not importable (source your ROS 2 setup first)")
        from .ros import RosSink

        r = settings.ros
        sinks.append(RosSink(r.node_name, r.topic_prefix, r.frame_id, r.child_prefix))
    if rerun_view or rerun_save is not None:
        from .rerun_view import RerunSink

        sinks.append(RerunSink(str(rerun_save) if rerun_save is not None else None))
    recording = None
    if record_to is not None:
        from .recording import RecordingSink

        recording = RecordingSink(record_to, source.camera, source.nominal_rate_hz,
                                  "float32_m" if replay is not None else device.depth_unit, source.info)
    # the queues wait: fit.background auto calibrates in the step, so a replay's poses do not
    # depend on the machine's speed
    lift_args = (source.camera, config, settings.fit, settings.pipeline.when_full == "wait")
    lift = None
    if settings.pipeline.lift_process:
        from .lift_process import LiftProcess

        try:
            lift = LiftProcess(*lift_args)
        except OSError as exc:  # no interpreter to start (an embedded Python), no processes left
            import warnings

            warnings.warn(f"the lift's worker process could not start ({exc}); lifting on the stage's thread",
                          RuntimeWarning, stacklevel=2)
    if lift is None:
        lift = OnlineLift(*lift_args)
    hands = [HandState(h, config, settings.palm) for h in range(2)]
    pipeline = LivePipeline(source, provider, lift, hands, config.depth, settings, sinks, recording,
                            on_status=print_status if settings.pipeline.print_every_s else None,
                            tracking=config.tracking)
    try:
        result = pipeline.run()
    finally:
        lift.close()  # its worker processes (lift, calibration)
    result.source = {"replay": str(replay) if replay else None, "device": None if replay else device_name,
                     "keypoints": getattr(provider, "source", None), "paced": paced, "speed": speed}
    result.settings = {"pipeline": vars(settings.pipeline).copy(), "fit": vars(settings.fit).copy(),
                       "palm": vars(settings.palm).copy()}
    return result


def summary_lines(result) -> list[str]:
    lines = [f"live: {result.frames} frames, sent left {result.published['left']} / right {result.published['right']} "
             f"in {result.elapsed_s:.1f} s ({result.rate_hz['left']:.1f} / {result.rate_hz['right']:.1f} Hz per hand); "
             f"{result.stop_reason}"]
    drops = ", ".join(f"{name} {q['dropped']} of {q['offered']}" for name, q in result.queues.items() if q["dropped"])
    lines.append(f"  dropped: {drops or 'none'}")
    for stage, stats in result.latency["from_capture"].items():
        if stats["count"]:
            lines.append(f"  {stage:>9}: p50 {stats['p50_ms']:.1f} ms, p95 {stats['p95_ms']:.1f} ms, max {stats['max_ms']:.1f} ms "
                         f"from capture ({stats['count']} frames)")
    if result.recording:
        r = result.recording
        lines.append(f"  recorded {r['written']} of {r['offered']} frames to {r['path']} ({r['dropped']} dropped)")
    for error in result.errors:
        lines.append(f"  warning: {error}")
    return lines
