"""``tensorpipe detect``: 2D hand keypoints into the session's keypoint store."""

from __future__ import annotations

from pathlib import Path

import click

from handtraj.tensorpipe.config import ConfigError
from handtraj.tensorpipe.keypoints.detect import BACKENDS, detect_session, load_detect_config
from handtraj.tensorpipe.keypoints.store import KeypointStoreError
from handtraj.tensorpipe.session import SessionError


@click.command(name="detect")
@click.argument("session", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--backend", type=click.Choice(BACKENDS), default=None,
              help="Detector (default from configs/detect.yaml: mediapipe, the embedded CPU detector).")
@click.option("--json", "json_folder", type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="openpose-json: the folder OpenPose wrote with --write_json.")
@click.option("--coordinates", type=click.Choice(["auto", "registered", "color"]), default=None,
              help="openpose-json: the files' pixels are of the registered 512x424 frame or the 1920x1080 colour image.")
@click.option("--match-by", type=click.Choice(["index", "position"]), default=None,
              help="openpose-json: file-name numbers are frames.csv indices (default) or 0-based positions.")
@click.option("--calibration", type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="iai_kinect2 calibration folder (calib_color.yaml, calib_pose.yaml) for colour coordinates.")
@click.option("--image", type=click.Choice(["auto", "registered", "color"]), default=None,
              help="mediapipe: detect on the registered frame or the stored colour frame.")
@click.option("--model-folder", type=click.Path(exists=True, file_okay=False), default=None,
              help="openpose: OpenPose's models/ folder.")
@click.option("--no-tracking", is_flag=True, help="Skip the left/right consistency pass.")
@click.option("--start", type=click.IntRange(min=0), default=0, help="First session position.")
@click.option("--stop", type=click.IntRange(min=0), default=None, help="Position after the last one.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="YAML file laid over configs/detect.yaml.")
def detect(session: Path, backend, json_folder, coordinates, match_by, calibration, image, model_folder,
           no_tracking, start, stop, config_path) -> None:
    """Detect 2D hand keypoints of SESSION into SESSION/keypoints/<backend>.npz + .json.

    \b
    Backends:
      mediapipe      embedded, CPU only, no downloads (pip install 'handtraj[detect]')
      openpose       OpenPose's Python API (pyopenpose), the thesis' flags
      openpose-json  files written by `openpose --hand --write_json DIR` (--json DIR)
    """

    overrides: dict = {}
    if backend:
        overrides["backend"] = backend
    if json_folder is not None and not backend:
        overrides["backend"] = "openpose-json"
    if coordinates:
        overrides.setdefault("openpose_json", {})["coordinates"] = coordinates
    if match_by:
        overrides.setdefault("openpose_json", {})["match_by"] = match_by
    if image:
        overrides.setdefault("mediapipe", {})["image"] = image
    if model_folder:
        overrides.setdefault("openpose", {})["model_folder"] = str(model_folder)
    if no_tracking:
        overrides["tracking"] = {"enabled": False}
    try:
        config = load_detect_config(config_path, overrides)
        summary = detect_session(session, config, json_folder=json_folder, calibration_folder=calibration,
                                 start=start, stop=stop, show_progress=True)
    except ImportError as exc:
        raise click.ClickException(str(exc)) from None
    except (ConfigError, KeypointStoreError, SessionError, FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    for line in summary.lines():
        click.echo(line)
