"""The ``tensorpipe simulate`` command."""

from __future__ import annotations

from pathlib import Path

import click

from handtraj.tensorpipe.calibration import read_opencv_calibration
from handtraj.tensorpipe.config import ConfigError
from handtraj.tensorpipe.session import SessionError

from .config import MOTIONS, NOISE_LEVELS, load_simulation_config, merge_overrides
from .simulator import simulate_session


def _overrides(**flags) -> dict:
    """CLI flags to a nested mapping over the YAML settings (None = not given)."""
    mapping = {
        "motion": ("motion",), "hands": ("hands",), "duration": ("duration_s",), "seed": ("seed",),
        "distance": ("scene", "distance_m"), "depth_noise": ("depth", "noise_at_1m_m"),
        "flying_pixels": ("depth", "flying_pixel_probability"), "invalid_fraction": ("depth", "invalid_fraction"),
        "pixel_noise": ("detector", "pixel_sigma_px"), "keypoint_drop": ("detector", "drop_visible"),
        "occluded_drop": ("detector", "drop_occluded"), "swap_rate": ("detector", "swap"),
        "outlier_rate": ("detector", "outlier"), "rate": ("timing", "device_rate_hz"),
        "store_time": ("timing", "store_time_mean_s"), "stall_probability": ("timing", "stall_probability"),
        "leather_height": ("leather", "height_m"), "clock_offset": ("vicon", "clock_offset_s"),
        "calibration": ("camera", "calibration"),
        "leap_distance": ("leap", "distance_m"), "leap_elevation": ("leap", "elevation_deg"),
        "leap_azimuth": ("leap", "azimuth_deg"),
    }
    out: dict = {}
    for flag, value in flags.items():
        if value is None:
            continue
        node = out
        keys = mapping[flag]
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = value
    return out


@click.command(name="simulate", help="Simulate an inspection session with ground truth.")
@click.option("--motion", type=click.Choice(MOTIONS), default=None,
              help="Inspection movement (thesis Figure 56: traction, periodic, torsion) or a fast free-hand one "
                   "(flap, grab, clap, shake). [periodic]")
@click.option("--leap", "leap", type=click.Path(path_type=Path, dir_okay=False, exists=True), default=None,
              help="A Leap Motion recording (*.json.lz) as the scene: its real hand motion instead of --motion.")
@click.option("--leap-distance", type=float, default=None, help="Kinect to the recorded hand, metres. [1.2]")
@click.option("--leap-elevation", type=float, default=None, help="The Kinect looks down at the recorded hand by this much, deg. [35]")
@click.option("--leap-azimuth", type=float, default=None, help="The Kinect turned about the vertical, deg. [0]")
@click.option("--noise", "noise", type=click.Choice(sorted(NOISE_LEVELS)), default=None,
              help="Named noise level laid over the settings before the other flags. [nominal]")
@click.option("--hands", type=click.IntRange(1, 2), default=None, help="Moving hands: 1 (right) or 2. [2]")
@click.option("--out", "out", type=click.Path(path_type=Path), required=True, help="Session folder to create.")
@click.option("--duration", type=float, default=None, help="Seconds (with --leap: at most this much of the recording). [15]")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Random seed (everything is deterministic from it). [0]")
@click.option("--config", "config_path", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="YAML over configs/simulate.yaml.")
@click.option("--distance", type=float, default=None, help="Camera to the hands, metres. [1.4]")
@click.option("--depth-noise", type=float, default=None, help="ToF noise sigma at 1 m, metres (grows with z^2).")
@click.option("--flying-pixels", type=float, default=None, help="Probability that a depth-edge pixel flies.")
@click.option("--invalid-fraction", type=float, default=None, help="Random depth dropouts.")
@click.option("--pixel-noise", type=float, default=None, help="Keypoint noise sigma, pixels.")
@click.option("--keypoint-drop", type=float, default=None, help="Drop probability of a visible keypoint.")
@click.option("--occluded-drop", type=float, default=None, help="Drop probability of an occluded keypoint.")
@click.option("--swap-rate", type=float, default=None, help="Frames with left/right swapped.")
@click.option("--outlier-rate", type=float, default=None, help="Keypoints thrown far off.")
@click.option("--rate", type=float, default=None, help="Device frame rate, Hz. [30]")
@click.option("--store-time", type=float, default=None, help="Mean time to store a frame, s (sets the stored rate, frame drops).")
@click.option("--stall-probability", type=float, default=None, help="Per stored frame: the disk stalls.")
@click.option("--leather-height", type=float, default=None, help="Leather height, metres (more occlusion).")
@click.option("--clock-offset", type=float, default=None, help="Vicon clock minus camera clock, s.")
@click.option("--calibration", type=click.Path(path_type=Path, dir_okay=False, exists=True), default=None,
              help="OpenCV YAML camera calibration (iai_kinect2 calib_ir.yaml) instead of the thesis intrinsics.")
def simulate(out: Path, config_path: Path | None, leap: Path | None, noise: str | None, **flags) -> None:
    if flags.get("calibration") is not None:
        flags["calibration"] = str(flags["calibration"])
    try:
        overrides = _overrides(**flags)
        if leap is not None and "duration_s" in overrides:  # with --leap, --duration cuts the recording
            overrides.setdefault("leap", {})["duration_s"] = overrides.pop("duration_s")
        config = load_simulation_config(config_path, merge_overrides(NOISE_LEVELS[noise or "nominal"], overrides))
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None
    camera = None
    if config.camera.calibration:
        try:
            camera = read_opencv_calibration(config.camera.calibration)
        except (OSError, ValueError) as exc:
            raise click.ClickException(f"camera calibration: {exc}") from None

    try:
        result = simulate_session(out, config, camera=camera, leap=leap)
    except (SessionError, FileExistsError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:  # a full disk: one line naming the file; the session says it did not end cleanly
        raise click.ClickException(f"{exc.filename or out}: {exc.strerror or exc}; {out} is incomplete "
                                   "(its manifest says ended_cleanly: false)") from None
    what = (f"Leap recording {leap.name}" if leap is not None else
            f"{config.motion} ({config.hands} moving hand{'s' if config.hands == 2 else ''})")
    click.echo(f"simulated {what}, {result.frames} of {result.offered} device frames stored, in {result.seconds:.1f} s")
    click.echo(f"session:      {result.session}")
    click.echo(f"openpose:     {result.openpose_dir}")
    click.echo(f"ground truth: {result.vicon_csv} (Vicon Nexus CSV), {result.truth}")
    click.echo(f"occluded joints: {100 * result.occluded_fraction:.0f}% of joint-frames")
