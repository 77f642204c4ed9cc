"""Run one backend over a session and write the keypoint store (what ``tensorpipe detect`` does)."""

from __future__ import annotations

import logging
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import numpy as np

from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.tensorpipe.config import ConfigError, load_settings, to_mapping
from handtraj.tensorpipe.keypoints.color_mapping import ColorCalibration, map_color_keypoints
from handtraj.tensorpipe.keypoints.keypoint_set import check_hand
from handtraj.tensorpipe.keypoints.mediapipe_backend import MediaPipeConfig, MediaPipeHandDetector
from handtraj.tensorpipe.keypoints.openpose_api import OpenPoseConfig, OpenPoseHandDetector
from handtraj.tensorpipe.keypoints.openpose_json import OpenPoseJsonConfig, read_openpose_folder
from handtraj.tensorpipe.keypoints.store import KeypointStoreError, empty_keypoints, summarize, write_keypoints
from handtraj.tensorpipe.keypoints.tracking import TrackingConfig, enforce_consistency
from handtraj.tensorpipe.session import Session

log = logging.getLogger(__name__)

BACKENDS = ("mediapipe", "openpose", "openpose-json")


@dataclass(frozen=True)
class DetectConfig:
    """Everything ``tensorpipe detect`` uses; defaults in ``configs/detect.yaml``."""

    backend: str = "mediapipe"
    outside_margin_px: float = 2.0  #: detector keypoints this far outside the image refuse the hand
    openpose_json: OpenPoseJsonConfig = field(default_factory=OpenPoseJsonConfig)
    openpose: OpenPoseConfig = field(default_factory=OpenPoseConfig)
    mediapipe: MediaPipeConfig = field(default_factory=MediaPipeConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"backend must be one of {list(BACKENDS)}, got {self.backend!r}")


def load_detect_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> DetectConfig:
    """``configs/detect.yaml``, then a user file, then overrides (CLI flags)."""
    return load_settings(DetectConfig, "detect.yaml", path, overrides, where="detect")


@dataclass
class DetectSummary:
    store: Path
    backend: str
    frames: int
    counts: dict[str, Any]

    def lines(self) -> list[str]:
        c = self.counts
        out = [f"{self.backend}: {self.frames} frames -> {self.store}",
               f"  left hand in {c.get('left_detected', 0)} frames, right hand in {c.get('right_detected', 0)}, "
               f"both in {c.get('both_detected', 0)}"]
        if c.get("tracking_frames_corrected"):
            out.append(f"  consistency pass corrected {c['tracking_frames_corrected']} frames "
                       f"({c.get('tracking_swaps', 0)} swaps, {c.get('tracking_duplicates_removed', 0)} duplicates)")
        else:
            out.append("  consistency pass corrected 0 frames")
        for key in ("frames_without_file", "files_without_frame"):
            if c.get(key):
                out.append(f"  {key.replace('_', ' ')}: {c[key]}")
        for reason, number in sorted((c.get("missing_by_reason") or {}).items()):
            out.append(f"  missing ({reason.replace('_', ' ')}): {number}")
        return out


def _image_source(session: Any, config: MediaPipeConfig | None, calibration: Any) -> tuple[str, Any]:
    """``("registered" | "color", calibration)`` for an image-based backend."""
    wanted = config.image if config is not None else "registered"
    if wanted == "registered":
        return "registered", None
    has_color = "color" in session.streams
    if not has_color:
        if wanted == "color":
            raise ConfigError(f"{session.path}: image: color, but the session stores no colour frames (record --keep-color)")
        return "registered", None

    try:
        calibration = calibration or ColorCalibration.from_session(session)
    except KeypointStoreError as exc:
        if wanted == "color":
            raise
        log.warning("%s; detecting on the registered frame instead", exc)
        return "registered", None
    return "color", calibration


def run_detector(
    session: Any,
    detector: Any,
    positions: np.ndarray,
    image: str = "registered",
    outside_margin_px: float = 2.0,
    progress: Optional[Callable[[int], None]] = None,
) -> tuple[np.ndarray, dict[int, list[str]], Counter]:
    """Detect frame by frame; a frame that cannot be read or makes the detector fail is skipped.

    Returns:
        ``(len(positions), 2, 21, 3)`` keypoints in pixels of ``image`` (registered or colour),
        reasons keyed by session position, counts by reason.
    """
    keypoints = empty_keypoints(len(positions))
    reasons: dict[int, list[str]] = {}
    counts: Counter = Counter()

    def skip(position: int, kind: str, reason: str) -> None:
        # the frame's hands stay missing; tracking restarts from a whole-frame search
        reasons.setdefault(position, []).append(f"both: {reason}")
        counts[kind] += 1
        detector.reset()
        if progress:
            progress(1)

    read = session.rgb if image == "registered" else session.color
    # the next frame is read and decoded on a second thread while the detector works on this one
    # (OpenCV's decoders release the GIL; decoding a 1920x1080 JPEG is a sizeable share of a frame)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="detect-read") as reader:
        ahead = reader.submit(read, int(positions[0])) if len(positions) else None
        for row, position in enumerate(positions):
            position = int(position)
            current = ahead
            ahead = reader.submit(read, int(positions[row + 1])) if row + 1 < len(positions) else None
            try:
                frame = current.result()
            except Exception as exc:  # FrameError (missing/corrupt JPG) or an I/O error
                skip(position, "unreadable_frame", f"frame unreadable: {exc}")
                continue
            try:
                hands = detector.detect(frame)
            except Exception as exc:  # a detector failure on one frame must not end the run
                log.warning("frame %d: %s failed: %s", position, detector.name, exc)
                skip(position, "detector_error", f"{detector.name} failed on this frame: {exc}")
                continue
            for text in getattr(detector, "frame_reasons", ()):  # why the detector found no hand
                reasons.setdefault(position, []).append(text)
                counts["not_detected"] += 1
            height, width = frame.shape[:2]
            for h, name in enumerate(HAND_NAMES):
                if not (hands[h, :, 2] > 0).any():
                    continue
                why = check_hand(hands[h], width, height, outside_margin_px)
                if why is not None:
                    reasons.setdefault(position, []).append(f"{name}: {why}")
                    counts["non_finite" if "finite" in why else "outside_image"] += 1
                    continue
                keypoints[row, h] = hands[h]
            if progress:
                progress(1)
    return keypoints, reasons, counts


def detect_session(
    session_dir: str | Path,
    config: DetectConfig,
    json_folder: str | Path | None = None,
    calibration_folder: str | Path | None = None,
    start: int = 0,
    stop: int | None = None,
    show_progress: bool = False,
) -> DetectSummary:
    """Run ``config.backend`` over a session and write ``SESSION/keypoints/<backend>.{npz,json}``."""
    session = Session.open(session_dir)
    calibration = None
    if calibration_folder is not None:
        calibration = ColorCalibration.from_iai_kinect2(calibration_folder)
    backend = config.backend
    settings: dict[str, Any] = {"backend": backend}
    counts: Counter = Counter()

    if backend == "openpose-json":
        if json_folder is None:
            raise ConfigError("--backend openpose-json needs --json FOLDER (OpenPose's --write_json output)")
        result = read_openpose_folder(json_folder, session, config.openpose_json, calibration)
        keypoints, positions, reasons = result.keypoints, result.positions, result.reasons
        settings.update(result.settings)
        extra_counts = dict(result.counts)
        counts.update(extra_counts.pop("missing_by_reason", {}))
        if stop is not None or start:
            keep = slice(start, stop)
            keypoints, positions = keypoints[keep], positions[keep]
            kept = set(positions.tolist())
            reasons = {p: r for p, r in reasons.items() if p in kept}
    else:
        positions = np.arange(len(session), dtype=np.int64)[start:stop]
        if backend == "mediapipe":
            detector = MediaPipeHandDetector(config.mediapipe)
            image, calibration = _image_source(session, config.mediapipe, calibration)
        else:
            detector = OpenPoseHandDetector(config.openpose)
            image = "registered"
        bar = None
        if show_progress:
            from tqdm import tqdm

            bar = tqdm(total=len(positions), unit="frame", desc=backend)
        try:
            keypoints, reasons, frame_counts = run_detector(session, detector, positions, image,
                                                            config.outside_margin_px, bar.update if bar else None)
        finally:
            if bar:
                bar.close()
            detector.close()
        counts.update(frame_counts)
        settings.update(detector.settings())
        settings["image"] = image
        if hasattr(detector, "counts"):
            settings["search_counts"] = dict(detector.counts)
        extra_counts = {}
        if image == "color":
            full = empty_keypoints(len(session))
            full[positions] = keypoints
            mapped, map_reasons, map_counts = map_color_keypoints(full, session, calibration)
            keypoints = mapped[positions]
            for p, texts in map_reasons.items():
                reasons.setdefault(p, []).extend(texts)
            counts.update(map_counts)

    tracked = enforce_consistency(keypoints, session.timestamps[positions], config.tracking)
    for row, texts in tracked.reasons.items():
        reasons.setdefault(int(positions[row]), []).extend(texts)
    settings["tracking"] = to_mapping(config.tracking)
    all_counts = {**extra_counts, **tracked.counts(), "missing_by_reason": dict(counts)}
    store = write_keypoints(session.path, tracked.keypoints, positions, backend, settings, reasons, all_counts)

    summary_counts = {**summarize(tracked.keypoints, reasons), **all_counts}
    return DetectSummary(store, backend, len(positions), summary_counts)
