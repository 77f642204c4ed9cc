"""MediaPipe Hands: the embedded CPU detector (no GPU, no network, models inside the wheel).

MediaPipe 0.10.14's wheel ships the palm detector and the hand-landmark model
(``mediapipe/modules/{palm_detection,hand_landmark}/*.tflite``) and registers the graphs that run
them (``PalmDetectionCpu``, ``HandLandmarkCpu``, ``HandLandmarkLandmarksToRoi``, ...). The Tasks
API (``HandLandmarker``) needs a ``hand_landmarker.task`` bundle that the wheel does not contain;
``scripts/bench_detect.py`` zips one from the same two models to compare against.

Tracking, as MediaPipe's own video mode does it, but driven from here so that each step can be
counted and the search for a lost hand can look closer:

1. each hand of the previous frame is looked for with the landmark model alone, on the rotated
   square that MediaPipe derives from its landmarks (``HandLandmarkLandmarksToRoi``: twice the
   palm, turned upright), moved by the hand's last displacement (``predict_motion``). The model
   resamples that square from the full-resolution image to 224x224, so a 60 px hand is enlarged
   about 3.7 times; the palm detector is not run;
2. two tracked hands that are one (keypoint boxes overlapping, ``duplicate_overlap``) keep the
   higher-scoring one;
3. only when a hand is missing is anything searched. First, from the arm (``arm_seed``): the wheel
   also ships MediaPipe's pose models and Holistic's hand re-crop model, so the body-pose graph
   (``PoseLandmarkCpu``, via ``mediapipe.solutions.pose``) gives each arm's wrist, index and pinky
   knuckles, Holistic's own ``HandLandmarksFromPoseToRecropRoi`` and ``HandRecropByRoiCpu`` turn
   them into a hand square, and the landmark model confirms a hand there. The pose's sides are
   the person's own (for an image that is not mirrored), so a hand found from its arm takes that
   side. A search in which this finds no hand (no person in view: the face and shoulders are what
   the pose detector looks for; or no hand at the end of the arm) pauses the arm search for
   ``arm_retry_frames`` frames.
   Then the palm detector runs: first on a square around where a hand
   was just lost (``lost_crop_margin`` times its last square, so the palm detector's 192x192 input
   sees it large), then on the whole image, then on ``search_tiles`` x ``search_tiles``
   overlapping tiles (a 60 px hand in 512x424 is ~22 px in the whole-image input, too small for
   the palm detector; in a 2x2 tile it is ~30 px): all tiles while nothing has been found yet,
   then one tile per search in turn. A hand just lost is searched at once; one that stays missing
   every ``lost_search_every`` frames. Each palm found gets the landmark model on its square.

Handedness. MediaPipe labels hands as if the image were mirrored (a selfie camera); for a camera
that is not mirrored (``camera_mirrored: false``, the Kinect as stored by our recorder) its
"Left" is the person's right hand. Keypoints are stored under the person's real left/right; a
tracked hand keeps its identity from frame to frame, a newly found one takes it from the label.

Coordinates. MediaPipe returns x, y normalised to the image edges (0 = left edge of the first
pixel); the project's pixels have their origin at the centre of the top-left pixel, so
``u = x * width - 0.5``. Confidence: MediaPipe's per-hand handedness score, the same for all 21
points (the landmark model gives no per-point confidence).

Native chatter (glog, TFLite's "Created TensorFlow Lite XNNPACK delegate", absl's pre-init
warning) goes to this module's logger at DEBUG level, not to the terminal.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator, Optional

import numpy as np

from handtraj.kernels.hand_model import HAND_NAMES, LEFT, NUM_KEYPOINTS, RIGHT
from handtraj.tensorpipe.config import require, to_mapping

log = logging.getLogger(__name__)

INSTALL_HINT = (
    "the mediapipe backend needs MediaPipe 0.10.14 (its wheel contains the hand models): "
    "pip install 'handtraj[detect]' (see README, 'Detectors'), or use --backend openpose-json"
)

PALM_INPUT_PX = 192  #: the palm detector's input side (both model complexities)


@dataclass(frozen=True)
class MediaPipeConfig:
    """Settings of the ``mediapipe`` backend (``configs/detect.yaml``, section ``mediapipe``).

    Attributes:
        image: ``auto`` (full colour frame when the session stores one and its calibration is
            known, else the registered frame), ``registered`` or ``color``.
        model_complexity: 0 (lite) or 1 (full) palm and hand-landmark models.
        min_detection_confidence: palm detector score threshold, 0..1.
        min_tracking_confidence: hand-presence score of the landmark model below which a tracked
            hand counts as lost, 0..1 (MediaPipe's default 0.5).
        camera_mirrored: True if the images are mirrored like a selfie camera (MediaPipe's default
            assumption); False for a camera that shows the scene as it is.
        max_num_hands: hands tracked at once (1 or 2).
        predict_motion: move each tracked square by the hand's displacement over the last frame.
        duplicate_overlap: two hands whose keypoint boxes overlap by more than this fraction of the
            smaller box are one hand.
        lost_crop_margin: palm search around a hand just lost: a square this many times its last
            tracked square; 0 = no such search.
        search_tiles: a missing hand not found in the whole image: palm search on tiles of an
            n x n grid of overlapping tiles; 1 = whole image only. With nothing tracked yet (first
            frame, after a reset) all tiles are searched, afterwards one tile per search in turn,
            so that a hand missing for long costs at most three palm-detector calls per search.
        tile_overlap: fraction of a tile shared with its neighbour.
        lost_search_every: a hand that stays missing is searched for every n-th frame (one just
            lost is searched at once).
        arm_seed: a missing hand is first looked for at the end of its arm (MediaPipe's body
            pose and Holistic's hand re-crop model, both in the wheel), before the palm detector.
        arm_retry_frames: after an arm search that found no hand, the next one waits this many
            frames (a try runs the pose detector and the pose landmark model on the whole image).
    """

    image: str = "auto"
    model_complexity: int = 1
    min_detection_confidence: float = 0.5
    min_tracking_confidence: float = 0.5
    camera_mirrored: bool = False
    max_num_hands: int = 2
    predict_motion: bool = True
    duplicate_overlap: float = 0.5
    lost_crop_margin: float = 2.0
    search_tiles: int = 2
    tile_overlap: float = 0.3
    lost_search_every: int = 2
    arm_seed: bool = True
    arm_retry_frames: int = 15

    def __post_init__(self) -> None:
        require(self.image in ("auto", "registered", "color"), f"image must be auto, registered or color, got {self.image!r}")
        require(self.model_complexity in (0, 1), f"model_complexity must be 0 or 1, got {self.model_complexity}")
        require(0 < self.min_detection_confidence <= 1, "min_detection_confidence must be in (0, 1]")
        require(0 < self.min_tracking_confidence <= 1, "min_tracking_confidence must be in (0, 1]")
        require(self.max_num_hands in (1, 2), "max_num_hands must be 1 or 2")
        require(0 < self.duplicate_overlap <= 1, "duplicate_overlap must be in (0, 1]")
        require(self.lost_crop_margin == 0 or self.lost_crop_margin >= 1, "lost_crop_margin must be 0 or >= 1")
        require(self.search_tiles >= 1, "search_tiles must be >= 1")
        require(0 <= self.tile_overlap < 1, "tile_overlap must be in [0, 1)")
        require(self.lost_search_every >= 1, "lost_search_every must be >= 1")
        require(self.arm_retry_frames >= 0, "arm_retry_frames must be >= 0")


def real_hand(mediapipe_label: str, camera_mirrored: bool) -> int:
    """Person's real hand index (LEFT=0, RIGHT=1) for a MediaPipe handedness label.

    MediaPipe assumes a mirrored (selfie) image: there its label is the real hand. In an image that
    is not mirrored, left and right swap.
    """
    label = mediapipe_label.strip().lower()
    if label not in ("left", "right"):
        raise ValueError(f"unknown MediaPipe handedness label {mediapipe_label!r}")
    said = LEFT if label == "left" else RIGHT
    return said if camera_mirrored else 1 - said


# ---------------------------------------------------------------------- native log output
def quiet_native_logs() -> None:
    """Ask glog / TensorFlow not to print INFO and WARNING lines; must run before mediapipe loads."""
    os.environ.setdefault("GLOG_minloglevel", "2")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


@contextmanager
def stderr_to_log(what: str) -> Iterator[None]:
    """Send everything written to file descriptor 2 meanwhile (native libraries print there, not
    through Python) to this module's logger at DEBUG level."""
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            for line in sink.read().decode("utf-8", "replace").splitlines():
                if line.strip():
                    log.debug("%s: %s", what, line)


@contextmanager
def no_protobuf_warning() -> Iterator[None]:
    """Silence protobuf's deprecation warning, which mediapipe raises each time results are read."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"SymbolDatabase\.GetPrototype\(\) is deprecated")
        yield


def import_mediapipe() -> Any:
    """``mediapipe``, imported with its native logging quietened."""
    quiet_native_logs()
    try:
        with stderr_to_log("import mediapipe"):
            import mediapipe as mp  # lazy: optional dependency, heavy import
    except ImportError as exc:
        raise ImportError(f"{INSTALL_HINT} ({exc})") from None
    return mp


# ---------------------------------------------------------------------- squares (regions of interest)
def roi_box(roi: np.ndarray) -> np.ndarray:
    """Axis-aligned ``(x0, y0, x1, y1)`` around the rotated ``roi`` ``(cx, cy, w, h, rotation)``.

    ``roi``: centre and size in image pixels, *edge* coordinates (0 = left edge of the image),
    rotation in radians (MediaPipe's sense).
    """
    cx, cy, w, h, angle = roi
    c, s = abs(np.cos(angle)), abs(np.sin(angle))
    half = np.array([w * c + h * s, w * s + h * c]) / 2
    return np.concatenate([np.array([cx, cy]) - half, np.array([cx, cy]) + half])


def overlap(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection of two ``(x0, y0, x1, y1)`` boxes over the smaller one's area (1: one inside
    the other). Not IoU: a hand found again from a palm cut by a tile border has a smaller box
    inside the whole hand's."""
    inter = float(np.clip(np.minimum(a[2:], b[2:]) - np.maximum(a[:2], b[:2]), 0, None).prod())
    smaller = min(float(np.prod(a[2:] - a[:2])), float(np.prod(b[2:] - b[:2])))
    return inter / smaller if smaller > 0 else 0.0


@dataclass
class Hand:
    """One hand found: ``points`` ``(21, 2)`` image pixels (centre origin), real ``label`` 0/1 from
    the handedness, ``score``, and ``roi`` ``(5,)``: the square to look in on the next frame."""

    points: np.ndarray
    label: int
    score: float
    roi: np.ndarray

    def box(self) -> np.ndarray:
        """``(x0, y0, x1, y1)`` around the keypoints."""
        return np.concatenate([self.points.min(axis=0), self.points.max(axis=0)])

    def holds(self, xy: np.ndarray) -> bool:
        """Whether the point ``xy`` (edge coordinates) lies inside the keypoint box."""
        box = self.box() + 0.5
        return bool((xy >= box[:2]).all() and (xy <= box[2:]).all())


# ---------------------------------------------------------------------- the two MediaPipe graphs
_LANDMARK_GRAPH = """
input_stream: "IMAGE:image"
input_stream: "ROI:roi"
input_side_packet: "MODEL_COMPLEXITY:model_complexity"
output_stream: "LANDMARKS:landmarks"
output_stream: "HANDEDNESS:handedness"
output_stream: "NEXT_ROI:next_roi"
node { calculator: "HandLandmarkCpu" input_stream: "IMAGE:image" input_stream: "ROI:roi"
       input_side_packet: "MODEL_COMPLEXITY:model_complexity"
       output_stream: "LANDMARKS:landmarks" output_stream: "HANDEDNESS:handedness" }
node { calculator: "ImagePropertiesCalculator" input_stream: "IMAGE_CPU:image" output_stream: "SIZE:image_size" }
node { calculator: "HandLandmarkLandmarksToRoi" input_stream: "IMAGE_SIZE:image_size"
       input_stream: "LANDMARKS:landmarks" output_stream: "ROI:next_roi" }
"""

_PALM_GRAPH = """
input_stream: "IMAGE:image"
input_side_packet: "MODEL_COMPLEXITY:model_complexity"
output_stream: "DETECTIONS:detections"
output_stream: "ROIS:rois"
node { calculator: "PalmDetectionCpu" input_stream: "IMAGE:image"
       input_side_packet: "MODEL_COMPLEXITY:model_complexity" output_stream: "DETECTIONS:detections" }
node { calculator: "ImagePropertiesCalculator" input_stream: "IMAGE_CPU:image" output_stream: "SIZE:size" }
node { calculator: "BeginLoopDetectionCalculator" input_stream: "ITERABLE:detections" input_stream: "CLONE:size"
       output_stream: "ITEM:detection" output_stream: "CLONE:item_size" output_stream: "BATCH_END:end" }
node { calculator: "PalmDetectionDetectionToRoi" input_stream: "DETECTION:detection"
       input_stream: "IMAGE_SIZE:item_size" output_stream: "ROI:roi" }
node { calculator: "EndLoopNormalizedRectCalculator" input_stream: "ITEM:roi" input_stream: "BATCH_END:end"
       output_stream: "ITERABLE:rois" }
"""

# Holistic's hand square from the arm: pose landmarks [wrist, pinky, index] -> the re-crop model's square
_ARM_GRAPH = """
input_stream: "IMAGE:image"
input_stream: "ARM:arm"
output_stream: "ROI:roi"
node { calculator: "ImagePropertiesCalculator" input_stream: "IMAGE:image" output_stream: "SIZE:image_size" }
node { calculator: "HandVisibilityFromHandLandmarksFromPose" input_stream: "HAND_LANDMARKS_FROM_POSE:arm"
       output_stream: "VISIBILITY:visible" }
node { calculator: "GateCalculator" input_stream: "arm" input_stream: "ALLOW:visible" output_stream: "visible_arm" }
node { calculator: "HandLandmarksFromPoseToRecropRoi" input_stream: "HAND_LANDMARKS_FROM_POSE:visible_arm"
       input_stream: "IMAGE_SIZE:image_size" output_stream: "ROI:pose_roi" }
node { calculator: "HandRecropByRoiCpu" input_stream: "IMAGE:image" input_stream: "ROI:pose_roi"
       output_stream: "HAND_ROI_FROM_RECROP:roi" }
"""

#: pose landmark indices of [wrist, pinky, index] per side as the pose model names them
_POSE_ARM = {"left": (15, 17, 19), "right": (16, 18, 20)}


def _SRGB() -> Any:
    from mediapipe.python._framework_bindings import image_frame

    return image_frame.ImageFormat.SRGB


class MediaPipeGraphs:
    """The palm detector and the landmark model as two MediaPipe graphs built from the wheel's
    registered subgraphs, each called on a cut-out of the image.

    Raises:
        ImportError: with :data:`INSTALL_HINT` when mediapipe is not installed.
    """

    def __init__(self, model_complexity: int = 1, min_detection_confidence: float = 0.5,
                 min_tracking_confidence: float = 0.5):
        mp = import_mediapipe()
        from google.protobuf import text_format
        from mediapipe.framework import calculator_pb2
        from mediapipe.framework.formats import rect_pb2
        from mediapipe.python.solution_base import SolutionBase

        self.version = getattr(mp, "__version__", "unknown")
        self._rect = rect_pb2.NormalizedRect
        side = {"model_complexity": model_complexity}
        landmark_config = text_format.Parse(_LANDMARK_GRAPH, calculator_pb2.CalculatorGraphConfig())
        # the graphs open their models on worker threads after start: warm them up inside the
        # redirection so that TFLite's and absl's start-up lines land in the log
        with stderr_to_log("mediapipe graph setup"):
            # one landmark graph per hand: the two hands of a frame run at the same time
            self._landmark = [SolutionBase(
                graph_config=landmark_config, side_inputs=side,
                calculator_params={"handlandmarkcpu__ThresholdingCalculator.threshold": min_tracking_confidence})
                for _ in range(2)]
            self._palm = SolutionBase(
                graph_config=text_format.Parse(_PALM_GRAPH, calculator_pb2.CalculatorGraphConfig()),
                side_inputs=side,
                calculator_params={"palmdetectioncpu__TensorsToDetectionsCalculator.min_score_thresh":
                                   min_detection_confidence})
            blank = np.zeros((64, 64, 3), np.uint8)
            self._palm.process({"image": blank})
            whole = self._rect(x_center=0.5, y_center=0.5, width=1.0, height=1.0, rotation=0.0)
            for graph in self._landmark:
                graph.process({"image": blank, "roi": whole})
        self.calls = {"landmark": 0, "palm": 0, "pose": 0}
        #: wall seconds per step, for profiling: cutting and handing over the landmark model's squares,
        #: waiting for the graphs (the model, its resampling and decoding), reading their results into
        #: arrays; the palm search (cut, shrink and graph); the arm search (pose and re-crop graphs)
        self.seconds = dict.fromkeys(("landmark_prepare", "landmark_graph", "landmark_read", "palm", "arm"), 0.0)
        self._arm_graphs: Optional[tuple[Any, Any]] = None  # built on first use: most runs never need them

    def close(self) -> None:
        for graph in self._landmark:
            graph.close()
        self._palm.close()
        if self._arm_graphs is not None:
            for graph in self._arm_graphs:
                graph.close()

    def _arm_models(self) -> tuple[Any, Any]:
        if self._arm_graphs is None:
            mp = import_mediapipe()
            from google.protobuf import text_format
            from mediapipe.framework import calculator_pb2
            from mediapipe.python.solution_base import SolutionBase

            with stderr_to_log("mediapipe pose graph setup"):
                # model_complexity 1: the one pose landmark model the wheel ships (pose_landmark_full)
                pose = mp.solutions.pose.Pose(static_image_mode=True, model_complexity=1)
                arm = SolutionBase(graph_config=text_format.Parse(_ARM_GRAPH, calculator_pb2.CalculatorGraphConfig()))
                blank = np.zeros((64, 64, 3), np.uint8)
                pose.process(blank)
            self._arm_graphs = (pose, arm)
        return self._arm_graphs

    def arms(self, image_bgr: np.ndarray, camera_mirrored: bool) -> dict[int, np.ndarray]:
        """Hand squares predicted from the arms of the person in view: ``{real hand: roi (5,)}``
        (image pixels, edge coordinates); empty when the pose model finds no person, without the
        hands whose wrist it does not see."""
        import cv2
        from mediapipe.framework.formats import landmark_pb2

        pose, arm = self._arm_models()
        start = time.perf_counter()
        rgb = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2RGB)
        height, width = rgb.shape[:2]
        self.calls["pose"] += 1
        found: dict[int, np.ndarray] = {}
        with no_protobuf_warning():
            body = pose.process(rgb).pose_landmarks
            if body is None:
                self.seconds["arm"] += time.perf_counter() - start
                return found
            for side, indices in _POSE_ARM.items():
                # the pose model's sides are the person's own in an image that is not mirrored
                said = LEFT if side == "left" else RIGHT
                hand = said if not camera_mirrored else 1 - said
                points = landmark_pb2.NormalizedLandmarkList(landmark=[body.landmark[i] for i in indices])
                rect = arm.process({"image": rgb, "arm": points}).roi
                if rect is not None and rect.width > 0:
                    found[hand] = np.array([rect.x_center * width, rect.y_center * height, rect.width * width,
                                            rect.height * height, rect.rotation])
        self.seconds["arm"] += time.perf_counter() - start
        return found

    @staticmethod
    def _cut(image_bgr: np.ndarray, box: np.ndarray) -> Optional[tuple[np.ndarray, int, int]]:
        """RGB copy of the pixels inside ``box`` (edge coordinates, clipped to the image) and its
        top-left pixel; None when the box misses the image."""
        import cv2

        height, width = image_bgr.shape[:2]
        x0, y0 = max(0, int(np.floor(box[0]))), max(0, int(np.floor(box[1])))
        x1, y1 = min(width, int(np.ceil(box[2]))), min(height, int(np.ceil(box[3])))
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        return cv2.cvtColor(image_bgr[y0:y1, x0:x1], cv2.COLOR_BGR2RGB), x0, y0

    def landmarks(self, image_bgr: np.ndarray, roi: np.ndarray, camera_mirrored: bool) -> Optional[Hand]:
        """The landmark model on the square ``roi`` (see :func:`roi_box`); None if no hand is there."""
        return self.landmarks_many(image_bgr, [roi], camera_mirrored)[0]

    def landmarks_many(self, image_bgr: np.ndarray, rois: list[np.ndarray], camera_mirrored: bool) -> list[Optional[Hand]]:
        """The landmark model on up to two squares of one image at once (one graph each).

        Only a square's bounding box is handed to MediaPipe, which resamples the rotated square
        from it at full resolution: the same result as on the whole image, without copying it.
        Calls ``SolutionBase``'s graph directly (its ``process`` waits for each call to finish).
        """
        from mediapipe.python import packet_creator, packet_getter

        if len(rois) > len(self._landmark):
            raise ValueError(f"at most {len(self._landmark)} squares at once, got {len(rois)}")
        pending = []
        start = time.perf_counter()
        for graph, roi in zip(self._landmark, rois):
            cut = self._cut(image_bgr, roi_box(roi))
            if cut is None:
                pending.append(None)
                continue
            rgb, x0, y0 = cut
            ch, cw = rgb.shape[:2]
            cx, cy, w, h, angle = (float(v) for v in roi)
            rect = self._rect(x_center=(cx - x0) / cw, y_center=(cy - y0) / ch, width=w / cw, height=h / ch,
                              rotation=angle)
            graph._graph_outputs.clear()
            graph._simulated_timestamp += 33333
            stamp = graph._simulated_timestamp
            graph._graph.add_packet_to_input_stream(
                stream="image", packet=packet_creator.create_image_frame(data=rgb, image_format=_SRGB()).at(stamp))
            graph._graph.add_packet_to_input_stream(stream="roi", packet=packet_creator.create_proto(rect).at(stamp))
            self.calls["landmark"] += 1
            pending.append((graph, x0, y0, cw, ch))
        hands: list[Optional[Hand]] = []
        waited = time.perf_counter()
        self.seconds["landmark_prepare"] += waited - start
        for item in pending:
            if item is not None:
                item[0]._graph.wait_until_idle()
        read = time.perf_counter()
        self.seconds["landmark_graph"] += read - waited
        with no_protobuf_warning():
            for item in pending:
                if item is None:
                    hands.append(None)
                    continue
                graph, x0, y0, cw, ch = item
                outputs = graph._graph_outputs
                if not all(k in outputs and not outputs[k].is_empty() for k in ("landmarks", "handedness", "next_roi")):
                    hands.append(None)
                    continue
                landmarks = packet_getter.get_proto(outputs["landmarks"])
                label = packet_getter.get_proto(outputs["handedness"]).classification[0]
                nxt = packet_getter.get_proto(outputs["next_roi"])
                points = np.array([(p.x * cw + x0 - 0.5, p.y * ch + y0 - 0.5) for p in landmarks.landmark])
                next_roi = np.array([nxt.x_center * cw + x0, nxt.y_center * ch + y0, nxt.width * cw,
                                     nxt.height * ch, nxt.rotation])
                hands.append(Hand(points, real_hand(label.label, camera_mirrored), float(label.score), next_roi))
        self.seconds["landmark_read"] += time.perf_counter() - read
        return hands

    def palms(self, image_bgr: np.ndarray, box: Optional[np.ndarray] = None) -> list[tuple[np.ndarray, float]]:
        """Palm detector on ``box`` (``(x0, y0, x1, y1)`` edge coordinates; None: the whole image).

        Returns:
            ``(roi, score)`` per palm, best first; ``roi`` ``(5,)`` is the square in which the
            landmark model looks for that hand (image pixels, edge coordinates).
        """
        import cv2

        start = time.perf_counter()
        height, width = image_bgr.shape[:2]
        cut = self._cut(image_bgr, np.array([0, 0, width, height]) if box is None else box)
        if cut is None:
            return []
        rgb, x0, y0 = cut
        ch, cw = rgb.shape[:2]
        shrink = 2 * PALM_INPUT_PX / max(ch, cw)
        if shrink < 1:  # area averaging first: the graph's own bilinear resize would alias a big frame
            rgb = cv2.resize(rgb, (max(1, round(cw * shrink)), max(1, round(ch * shrink))), interpolation=cv2.INTER_AREA)
        self.calls["palm"] += 1
        with no_protobuf_warning():
            out = self._palm.process({"image": rgb})
        found = []
        for rect, detection in zip(out.rois or [], out.detections or []):
            roi = np.array([rect.x_center * cw + x0, rect.y_center * ch + y0, rect.width * cw, rect.height * ch,
                            rect.rotation])
            found.append((roi, float(detection.score[0]) if detection.score else 0.0))
        self.seconds["palm"] += time.perf_counter() - start
        return sorted(found, key=lambda item: -item[1])


# ---------------------------------------------------------------------- the tracker
class MediaPipeHandDetector:
    """Frame-by-frame MediaPipe hand tracking; call :meth:`detect` on the frames in order.

    After each :meth:`detect`, :attr:`frame_reasons` says why a hand is missing in that frame, and
    :attr:`counts` adds up what was run (``palm_searches``: palm-detector calls; ``tracked``: hands
    found again by the landmark model alone; ``lost``: tracked hands not found again).

    Raises:
        ImportError: with :data:`INSTALL_HINT` when mediapipe is not installed.
    """

    name = "mediapipe"

    def __init__(self, config: MediaPipeConfig = MediaPipeConfig()):
        self.config = config
        self.graphs = MediaPipeGraphs(config.model_complexity, config.min_detection_confidence,
                                      config.min_tracking_confidence)
        self.version = self.graphs.version
        self.counts = {"tracked": 0, "lost": 0, "duplicates": 0, "palm_searches": 0, "found_by_search": 0,
                       "arm_searches": 0, "found_by_arm": 0}
        self.frame_reasons: list[str] = []
        self.seconds = 0.0  #: wall seconds inside detect(); graphs.seconds splits them by step
        self.reset()

    def close(self) -> None:
        self.graphs.close()

    def reset(self) -> None:
        """Forget the tracked hands (a new sequence, or after an unreadable frame)."""
        self._roi: list[Optional[np.ndarray]] = [None, None]  # square to look in, per real hand
        self._motion: list[np.ndarray] = [np.zeros(2), np.zeros(2)]  # centre displacement per frame
        self._since_search = self.config.lost_search_every  # search on the first frame
        self._fresh = True  # nothing tracked since the reset: search every tile
        self._next_tile = -1
        self._arm_wait = 0  # the arm search runs once this falls below 0 (one less each frame)
        self._arm_tried = False  # whether this frame's search began at the arms

    def _predicted(self, hand: int) -> np.ndarray:
        roi = self._roi[hand].copy()
        if self.config.predict_motion:
            roi[:2] += self._motion[hand]
        return roi

    def _palm_search(self, image_bgr: np.ndarray, box: Optional[np.ndarray]) -> list[tuple[np.ndarray, float]]:
        self.counts["palm_searches"] += 1
        return self.graphs.palms(image_bgr, box)

    def _tiles(self, width: int, height: int) -> list[np.ndarray]:
        n, overlap = self.config.search_tiles, self.config.tile_overlap
        tile_w, tile_h = width / (n - (n - 1) * overlap), height / (n - (n - 1) * overlap)
        return [np.array([c * tile_w * (1 - overlap), r * tile_h * (1 - overlap),
                          c * tile_w * (1 - overlap) + tile_w, r * tile_h * (1 - overlap) + tile_h])
                for r in range(n) for c in range(n)]

    def _arm_search(self, image_bgr: np.ndarray, found: dict[int, Hand]) -> None:
        """The landmark model at the end of each arm whose hand is missing; adds the hands to ``found``
        under the arm's side."""
        self.counts["arm_searches"] += 1
        missing = [hand for hand in (LEFT, RIGHT) if hand not in found]
        squares = self.graphs.arms(image_bgr, self.config.camera_mirrored)
        before = len(found)
        for hand in missing:
            if hand not in squares or len(found) >= self.config.max_num_hands:
                continue
            if any(other.holds(squares[hand][:2]) for other in found.values()):
                continue  # the pose put this wrist on a hand already found
            seeded = self.graphs.landmarks(image_bgr, squares[hand], self.config.camera_mirrored)
            limit = self.config.duplicate_overlap
            if seeded is None or any(overlap(seeded.box(), other.box()) > limit for other in found.values()):
                continue
            found[hand] = seeded  # identity from the arm, not from the landmark model's label
            self.counts["found_by_arm"] += 1
        if len(found) == before:  # no person, or no hand at the end of the arm: rest the pose models
            self._arm_wait = self.config.arm_retry_frames

    def _search(self, image_bgr: np.ndarray, found: dict[int, Hand], lost: list[int]) -> None:
        """From the arms (``arm_seed``), then the palm detector, nearest first (around hands just
        lost, whole image, tiles), until ``max_num_hands`` are found or the search is done; adds the
        hands to ``found``."""
        self._arm_tried = self.config.arm_seed and self._arm_wait < 0
        if self._arm_tried:
            self._arm_search(image_bgr, found)
        height, width = image_bgr.shape[:2]
        stages: list[tuple[Optional[int], Optional[np.ndarray]]] = []
        if self.config.lost_crop_margin > 0:
            for hand in lost:
                roi = self._predicted(hand)
                half = self.config.lost_crop_margin * max(roi[2], roi[3]) / 2
                stages.append((hand, np.array([roi[0] - half, roi[1] - half, roi[0] + half, roi[1] + half])))
        stages.append((None, None))
        if self.config.search_tiles > 1:
            tiles = self._tiles(width, height)
            if self._fresh:
                stages += [(None, tile) for tile in tiles]
            else:
                self._next_tile = (self._next_tile + 1) % len(tiles)
                stages.append((None, tiles[self._next_tile]))
        for slot_hint, box in stages:
            if len(found) >= self.config.max_num_hands:
                return
            if slot_hint is not None and slot_hint in found:
                continue
            for roi, _ in self._palm_search(image_bgr, box):
                if len(found) >= self.config.max_num_hands:
                    return
                if any(other.holds(roi[:2]) for other in found.values()):
                    continue  # the palm of a hand already found
                hand = self.graphs.landmarks(image_bgr, roi, self.config.camera_mirrored)
                limit = self.config.duplicate_overlap
                if hand is None or any(overlap(hand.box(), other.box()) > limit for other in found.values()):
                    continue
                # identity: continuity for a hand found where one was just lost, else the label
                slot = slot_hint if slot_hint is not None else hand.label
                if slot in found:
                    slot = 1 - slot
                found[slot] = hand
                self.counts["found_by_search"] += 1

    # ------------------------------------------------------------------ one frame
    def detect(self, image_bgr: np.ndarray) -> np.ndarray:
        """Hands in one frame.

        Args:
            image_bgr: ``(H, W, 3)`` uint8 BGR.

        Returns:
            ``(2, 21, 3)`` float32 (left, right): x, y pixels of ``image_bgr`` (origin at the top-left
            pixel centre) and confidence; NaN, NaN, 0 for a hand not found.
        """
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8 BGR, got {image_bgr.shape} {image_bgr.dtype}")
        start = time.perf_counter()
        try:
            return self._detect(image_bgr)
        finally:
            self.seconds += time.perf_counter() - start

    def _detect(self, image_bgr: np.ndarray) -> np.ndarray:
        why: dict[int, str] = {}
        found: dict[int, Hand] = {}
        lost: list[int] = []
        tracked_slots = [hand for hand in (LEFT, RIGHT) if self._roi[hand] is not None]
        results = self.graphs.landmarks_many(image_bgr, [self._predicted(h) for h in tracked_slots],
                                             self.config.camera_mirrored)
        for hand, tracked in zip(tracked_slots, results):
            if tracked is None:
                lost.append(hand)
                self.counts["lost"] += 1
                why[hand] = "lost by the tracker (landmark model: no hand in the predicted square)"
            else:
                found[hand] = tracked  # identity from tracking, not from the label
                self.counts["tracked"] += 1
        if len(found) == 2 and overlap(found[LEFT].box(), found[RIGHT].box()) > self.config.duplicate_overlap:
            drop = LEFT if found[LEFT].score < found[RIGHT].score else RIGHT  # both squares on one hand
            del found[drop]
            lost.append(drop)
            self.counts["duplicates"] += 1
            why[drop] = f"its square had moved onto the {HAND_NAMES[1 - drop]} hand"
        self._since_search += 1
        self._arm_wait -= 1
        searched = ""
        if len(found) < self.config.max_num_hands:
            if lost or self._since_search >= self.config.lost_search_every:
                self._since_search = 0
                self._search(image_bgr, found, lost)
                searched = "and the palm detector found none"
                if self._arm_tried:
                    searched = "and neither its arm (pose model) nor the palm detector showed it"
            else:
                searched = f"(palm detector run every {self.config.lost_search_every} frames while a hand is missing)"
        out = np.full((2, NUM_KEYPOINTS, 3), np.nan, dtype=np.float32)
        out[..., 2] = 0.0
        self.frame_reasons = []
        for hand in (LEFT, RIGHT):
            detection = found.get(hand)
            if detection is None:
                if self.config.max_num_hands == 2 or not found:
                    self.frame_reasons.append(f"{HAND_NAMES[hand]}: not detected, "
                                              f"{why.get(hand, 'not tracked')} {searched}".rstrip())
                self._roi[hand] = None
                self._motion[hand] = np.zeros(2)
                continue
            previous = self._roi[hand]
            self._motion[hand] = detection.roi[:2] - previous[:2] if previous is not None else np.zeros(2)
            self._roi[hand] = detection.roi
            self._fresh = False
            out[hand, :, :2] = detection.points
            out[hand, :, 2] = detection.score
        return out

    def settings(self) -> dict[str, Any]:
        return {"mediapipe_version": self.version,
                "api": "MediaPipe's PalmDetectionCpu and HandLandmarkCpu graphs (models in the wheel), tracked here",
                **to_mapping(self.config)}
