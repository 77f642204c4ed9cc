"""MediaPipe backend against raw MediaPipe, in one run: frames/s and keypoint error on real photos.

Images: the four real hand photos in ``tests/keypoints/data/real_hands`` (from Debian's opencv-doc;
see the README there). They have no annotations, so the reference keypoints are plain MediaPipe's
(``mediapipe.solutions.hands``, static images) on each full-size photo, carried through every
transform below with the same affine map. Errors are in pixels of the image the detector saw.

- ``large``: each photo turned (+-40 deg), mirrored half of the time (the other hand), into a
  256x256 picture where the hand spans 150-200 px;
- ``shrunk``: the same, the hand 55-90 px wide in a 512x424 frame (working distance in the
  registered Kinect frame); ``large err. at that scale`` is the large-size error times the shrink;
- ``sessions``: two hands (two photos, one mirrored) drifting and turning over 512x424 frames, and
  the same scene 3.75 times larger, its middle 1080 rows: a 1920x1080 colour frame.

Detectors, each on the same frames:

- ``raw static``: ``mediapipe.solutions.hands.Hands(static_image_mode=True, max_num_hands=2)``, called
  plainly per image (the reference);
- ``raw video``: the same with ``static_image_mode=False`` (MediaPipe's own tracking);
- ``raw tasks``: ``HandLandmarker`` in VIDEO mode, its ``.task`` bundle zipped here from the
  wheel's two models (the wheel ships no bundle);
- ``ours``: ``tensorpipe detect``'s backend (configs/detect.yaml defaults; in the sessions also
  with the lite models, ``model_complexity 0``). On single photos:
  ``ours, 1st look`` (palm search, nothing tracked) and ``ours, tracked`` (the same photo again: the
  landmark model on the square from the first look's landmarks, what a still hand gets in a video).

Session files: the same two-hand frames written with ``SessionWriter`` (registered PNG, colour
JPEG) and read back, frames/s of ``run_detector`` (``tensorpipe detect``'s loop: the next frame is
read and decoded on a second thread) against a plain read-then-detect loop on the same files.

Profile (``ours`` on the sessions): wall ms per frame in each step of the tracker, from the
detector's own clocks (``MediaPipeGraphs.seconds``): handing the squares to the landmark graphs,
waiting for them (resampling, the model, decoding), reading their results, palm searches, arm
searches (pose), and the rest of the tracker. Next to it, when ``ai_edge_litert`` is installed
(``pip install ai-edge-litert``; not a dependency of the project), the same landmark ``.tflite``
run alone through that TFLite interpreter on 224x224 inputs, one thread, once per tracked hand: the
cost of the model itself, so that the difference is what the graphs add.

``CPU ms/frame`` is the processor time of all the process's threads per frame: less sensitive than
frames/s to other programs on a shared machine (though spin-waiting worker threads count too).

A hand counts as found when a detector returns one whose keypoint box overlaps the reference's by
more than half of the smaller box; errors are over found hands (mean of the 21 points).

Usage: ``python scripts/bench_detect.py [--per-photo 20] [--frames 60] [--write-docs]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PHOTOS = REPO / "tests" / "keypoints" / "data" / "real_hands"
DOCS = REPO / "docs" / "benchmarks.md"
BEGIN, END = "<!-- detect:begin -->", "<!-- detect:end -->"


# ---------------------------------------------------------------------- raw MediaPipe
class RawSolutions:
    """``mediapipe.solutions.hands`` called plainly: BGR in, ``(2, 21, 2)`` pixels out (slot = order)."""

    def __init__(self, static: bool):
        import mediapipe as mp

        self.name = "raw static" if static else "raw video"
        self._hands = mp.solutions.hands.Hands(static_image_mode=static, max_num_hands=2)

    def reset(self) -> None:
        pass

    def detect(self, image_bgr: np.ndarray) -> np.ndarray:
        import cv2

        height, width = image_bgr.shape[:2]
        result = self._hands.process(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2RGB))
        out = np.full((2, 21, 2), np.nan)
        for slot, hand in enumerate((result.multi_hand_landmarks or [])[:2]):
            out[slot] = [(p.x * width - 0.5, p.y * height - 0.5) for p in hand.landmark]
        return out


class RawTasks:
    """``HandLandmarker`` (Tasks API, VIDEO mode) with a bundle zipped from the wheel's models."""

    name = "raw tasks"

    def __init__(self, folder: Path):
        import mediapipe as mp
        from mediapipe.tasks.python import BaseOptions, vision

        modules = Path(mp.__file__).parent / "modules"
        bundle = folder / "hand_landmarker.task"
        with zipfile.ZipFile(bundle, "w") as archive:
            archive.write(modules / "palm_detection" / "palm_detection_full.tflite", "hand_detector.tflite")
            archive.write(modules / "hand_landmark" / "hand_landmark_full.tflite", "hand_landmarks_detector.tflite")
        options = vision.HandLandmarkerOptions(base_options=BaseOptions(model_asset_path=str(bundle)),
                                               running_mode=vision.RunningMode.VIDEO, num_hands=2)
        self._mp = mp
        self._task = vision.HandLandmarker.create_from_options(options)
        self._time_ms = 0

    def reset(self) -> None:
        pass

    def detect(self, image_bgr: np.ndarray) -> np.ndarray:
        import cv2

        height, width = image_bgr.shape[:2]
        rgb = np.ascontiguousarray(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2RGB))
        self._time_ms += 33
        result = self._task.detect_for_video(self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=rgb),
                                             self._time_ms)
        out = np.full((2, 21, 2), np.nan)
        for slot, hand in enumerate(result.hand_landmarks[:2]):
            out[slot] = [(p.x * width - 0.5, p.y * height - 0.5) for p in hand]
        return out


class Ours:
    def __init__(self, **overrides):
        from handtraj.tensorpipe.keypoints.detect import load_detect_config
        from handtraj.tensorpipe.keypoints.mediapipe_backend import MediaPipeHandDetector

        self.name = "ours" + "".join(f", {k} {v}" for k, v in overrides.items())
        self.detector = MediaPipeHandDetector(load_detect_config(overrides={"mediapipe": overrides}).mediapipe)

    def reset(self) -> None:
        self.detector.reset()

    def detect(self, image_bgr: np.ndarray) -> np.ndarray:
        return self.detector.detect(image_bgr)[..., :2].astype(np.float64)


# ---------------------------------------------------------------------- real photos, transformed
def load_photos(raw: RawSolutions) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(name, image, reference (21, 2))`` for every photo plain MediaPipe finds a hand in."""
    import cv2

    photos = []
    for path in sorted(PHOTOS.glob("*.jpg")):
        image = cv2.imread(str(path))
        found = raw.detect(image)
        if np.isfinite(found[0]).all():
            photos.append((path.name, image, found[0]))
        else:
            print(f"  {path.name}: plain MediaPipe finds no hand, left out")
    return photos


def place(image: np.ndarray, reference: np.ndarray, rng: np.random.Generator, out_w: int, out_h: int,
          hand_px: tuple[float, float], mirror: bool, centre=None, angle=None) -> tuple[np.ndarray, np.ndarray, float]:
    """The photo turned, maybe mirrored and scaled so that the hand's larger keypoint-box side is
    ``hand_px`` (uniform), on an ``out_w`` x ``out_h`` frame. Returns image, keypoints, scale."""
    import cv2

    size = float((reference.max(0) - reference.min(0)).max())
    scale = rng.uniform(*hand_px) / size
    angle = rng.uniform(-40, 40) if angle is None else angle
    middle = (reference.min(0) + reference.max(0)) / 2
    if centre is None:
        margin = 0.6 * scale * size
        centre = (rng.uniform(margin, out_w - margin), rng.uniform(margin, out_h - margin))
    matrix = cv2.getRotationMatrix2D((float(middle[0]), float(middle[1])), angle, scale)
    if mirror:  # flip about the hand's middle first: the other hand
        flip = np.array([[-1.0, 0, 2 * middle[0]], [0, 1.0, 0], [0, 0, 1.0]])
        matrix = matrix @ flip
    matrix[:, 2] += np.asarray(centre) - middle
    # pixel centres map as points; INTER_AREA-like smoothing before a strong shrink
    source = image
    if scale < 0.5:
        k = int(round(0.5 / scale)) | 1
        source = cv2.GaussianBlur(image, (k, k), 0.35 * k)
    out = cv2.warpAffine(source, matrix, (out_w, out_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    points = reference @ matrix[:, :2].T + matrix[:, 2]
    return out, points, scale


def match(found: np.ndarray, truth: np.ndarray) -> float | None:
    """Mean keypoint error of the found hand that overlaps ``truth`` best; None if none does."""
    from handtraj.tensorpipe.keypoints.mediapipe_backend import overlap

    box = np.concatenate([truth.min(0), truth.max(0)])
    best = None
    for hand in found:
        if not np.isfinite(hand).all():
            continue
        if overlap(np.concatenate([hand.min(0), hand.max(0)]), box) > 0.5:
            error = float(np.linalg.norm(hand - truth, axis=1).mean())
            best = error if best is None else min(best, error)
    return best


def summary(errors: list[float | None]) -> tuple[float, float, float]:
    hits = [e for e in errors if e is not None]
    found = 100.0 * len(hits) / max(len(errors), 1)
    return found, float(np.mean(hits)) if hits else float("nan"), float(np.median(hits)) if hits else float("nan")


# ---------------------------------------------------------------------- sessions of two moving hands
def session_frames(photos, rng, frames: int, scale_up: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Two real hands (two photos, the second mirrored) drifting and turning; ``(image, truth (2, 21, 2))``."""
    import cv2

    (_, image_a, ref_a), (_, image_b, ref_b) = photos[0], photos[-1]
    width, height = int(512 * scale_up), int(424 * scale_up)
    # the colour frame is 1920x1080, not 3.75 x 424 = 1590 rows: its middle rows (the hands stay there)
    keep = min(height, 1080) if scale_up > 1 else height
    top = (height - keep) // 2
    out = []
    size_a, size_b = (rng.uniform(60, 85) * scale_up for _ in range(2))
    for f in range(frames):
        t = f / max(frames - 1, 1)
        centre_a = np.array([150 + 60 * t, 210 + 20 * np.sin(6 * t)]) * scale_up
        centre_b = np.array([370 - 60 * t, 220 - 20 * np.sin(5 * t)]) * scale_up
        left, truth_a, _ = place(image_a, ref_a, rng, width, height, (size_a, size_a), False, centre_a, 15 * np.sin(4 * t))
        right, truth_b, _ = place(image_b, ref_b, rng, width, height, (size_b, size_b), True, centre_b, -15 * t)
        # each hand on its half of the frame, split halfway between them
        split = int(round((centre_a[0] + centre_b[0]) / 2))
        frame = np.concatenate([left[:, :split], right[:, split:]], axis=1)
        frame = cv2.GaussianBlur(frame, (3, 3), 0) if scale_up == 1 else frame
        out.append((np.ascontiguousarray(frame[top:top + keep]), np.stack([truth_a, truth_b]) - [0, top]))
    return out


def run_session(detector, frames, profile: dict | None = None) -> tuple[float, float, float, float, float]:
    """frames/s (after one warm-up frame), CPU ms per frame (all threads of this process), found %,
    mean and median error over both hands. For ``ours``, ``profile`` gets wall ms per frame by step."""
    detector.reset()
    detector.detect(frames[0][0])
    detector.reset()
    ours = getattr(detector, "detector", None)
    if ours is not None:
        before = dict(ours.graphs.seconds), ours.seconds, dict(ours.graphs.calls)
    errors = []
    start, cpu = time.perf_counter(), time.process_time()
    results = [detector.detect(image) for image, _ in frames]
    rate = len(frames) / (time.perf_counter() - start)
    cpu_ms = 1000 * (time.process_time() - cpu) / len(frames)
    for found, (_, truth) in zip(results, frames):
        errors += [match(found, truth[h]) for h in (0, 1)]
    if ours is not None and profile is not None:
        steps = {k: 1000 * (v - before[0][k]) / len(frames) for k, v in ours.graphs.seconds.items()}
        steps["rest of the tracker"] = 1000 * (ours.seconds - before[1]) / len(frames) - sum(steps.values())
        steps["total"] = 1000 * (ours.seconds - before[1]) / len(frames)
        profile.update(steps)
        profile["_landmark_calls"] = (ours.graphs.calls["landmark"] - before[2]["landmark"]) / len(frames)
    return (rate, cpu_ms, *summary(errors))


def detect_loop_rates(frames_registered, frames_color, folder: Path) -> dict[str, tuple[float, float]]:
    """frames/s of ``run_detector`` (what ``tensorpipe detect`` runs: reading and decoding the next
    frame on a second thread) and of a plain loop (read, then detect) over the same session files,
    per stream: ``{stream: (run_detector, plain loop)}``."""
    from handtraj.kernels.camera import PinholeCamera
    from handtraj.tensorpipe.keypoints.detect import load_detect_config, run_detector
    from handtraj.tensorpipe.keypoints.mediapipe_backend import MediaPipeHandDetector
    from handtraj.tensorpipe.session import Session, SessionWriter

    path = folder / "session"
    with SessionWriter(path, PinholeCamera.thesis_kinect_v2(), nominal_rate_hz=30.0, streams=("color",)) as writer:
        for i, ((registered, _), (color, _)) in enumerate(zip(frames_registered, frames_color)):
            writer.write_frame(registered, np.full((424, 512), 1000, np.uint16), i / 30.0, streams={"color": color})
    session = Session.open(path)
    positions = np.arange(len(session))
    detector = MediaPipeHandDetector(load_detect_config().mediapipe)
    rates = {}
    try:
        for stream, read in (("registered", session.rgb), ("color", session.color)):
            detector.reset()
            detector.detect(read(0))  # warm-up
            detector.reset()
            start = time.perf_counter()
            run_detector(session, detector, positions, stream)
            threaded = len(positions) / (time.perf_counter() - start)
            detector.reset()
            start = time.perf_counter()
            for position in positions:
                detector.detect(read(int(position)))
            plain = len(positions) / (time.perf_counter() - start)
            rates[stream] = (threaded, plain)
    finally:
        detector.close()
    return rates


def graph_against_direct(detector, frames, repeats: int = 5, calls: int = 10) -> dict[str, tuple[float, float]] | None:
    """Median wall and CPU ms per two-hand frame of the landmark graphs (``landmarks_many``) and of
    the same model run directly on the same two squares (``cv2.warpAffine`` to 224x224, RGB float,
    ``ai_edge_litert``'s interpreter with one thread), interleaved; None without ``ai_edge_litert``."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError:
        return None
    import cv2
    import mediapipe as mp

    detector.reset()
    detector.detect(frames[0][0])
    detector.detect(frames[1][0])
    rois = [detector._predicted(h) for h in (0, 1) if detector._roi[h] is not None]
    image = frames[2][0]
    model = Path(mp.__file__).parent / "modules" / "hand_landmark" / "hand_landmark_full.tflite"
    interpreter = Interpreter(str(model), num_threads=1)
    interpreter.allocate_tensors()
    index = interpreter.get_input_details()[0]["index"]

    def direct() -> None:
        for cx, cy, w, h, angle in rois:
            c, s = np.cos(angle), np.sin(angle)
            to_image = np.array([[c * w / 224, -s * h / 224, 0.0], [s * w / 224, c * h / 224, 0.0]])
            to_image[:, 2] = np.array([cx, cy]) - to_image[:, :2] @ [112.0, 112.0]
            crop = cv2.warpAffine(image, to_image, (224, 224), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REPLICATE)
            interpreter.set_tensor(index, (cv2.cvtColor(crop, cv2.COLOR_BGR2RGB)[None] / np.float32(255)))
            interpreter.invoke()
            [interpreter.get_tensor(o["index"]) for o in interpreter.get_output_details()]

    def graph() -> None:
        detector.graphs.landmarks_many(image, rois, detector.config.camera_mirrored)

    timings: dict[str, list[tuple[float, float]]] = {"graphs": [], "direct": []}
    for _ in range(repeats):
        for name, run in (("graphs", graph), ("direct", direct)):
            run()
            start, cpu = time.perf_counter(), time.process_time()
            for _ in range(calls):
                run()
            timings[name].append((1000 * (time.perf_counter() - start) / calls, 1000 * (time.process_time() - cpu) / calls))
    return {name: tuple(float(np.median([t[k] for t in runs])) for k in (0, 1)) for name, runs in timings.items()}


def model_alone_ms(model_complexity: int, repeats: int = 30) -> tuple[float, float] | None:
    """Wall and CPU ms of one run of the wheel's landmark model through ``ai_edge_litert``'s TFLite
    interpreter (one thread, XNNPACK) on a 224x224 input; None when that package is not installed."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError:
        return None
    import mediapipe as mp

    name = "hand_landmark_full.tflite" if model_complexity == 1 else "hand_landmark_lite.tflite"
    interpreter = Interpreter(str(Path(mp.__file__).parent / "modules" / "hand_landmark" / name), num_threads=1)
    interpreter.allocate_tensors()
    index = interpreter.get_input_details()[0]["index"]
    data = np.random.default_rng(0).random((1, 224, 224, 3), dtype=np.float32)
    interpreter.set_tensor(index, data)
    interpreter.invoke()
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        interpreter.set_tensor(index, data)
        interpreter.invoke()
    return 1000 * (time.perf_counter() - start) / repeats, 1000 * (time.process_time() - cpu) / repeats


# ---------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-photo", type=int, default=20, help="transformed copies of each photo per size")
    parser.add_argument("--frames", type=int, default=60, help="frames per two-hand session")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-docs", action="store_true", help="put the tables into docs/benchmarks.md")
    args = parser.parse_args()

    from handtraj.tensorpipe.keypoints.mediapipe_backend import import_mediapipe
    from handtraj.tensorpipe.machine import describe_machine

    mp = import_mediapipe()
    rng = np.random.default_rng(args.seed)
    lines = [f"`.venv/bin/python scripts/bench_detect.py --per-photo {args.per_photo} --frames {args.frames}`",
             "", f"Machine: {describe_machine()}; load average before the run "
             f"{' / '.join(f'{v:.1f}' for v in os.getloadavg())} (1/5/15 min); mediapipe {mp.__version__}."]
    raw = RawSolutions(static=True)
    photos = load_photos(raw)
    print(f"{len(photos)} real photos: {', '.join(p[0] for p in photos)}")
    ours = Ours()

    # single photos, large and shrunk
    rows = {}
    for kind, out_w, out_h, hand_px in (("large", 256, 256, (150, 200)), ("shrunk", 512, 424, (55, 90))):
        errors = {"raw static": [], "ours, 1st look": [], "ours, tracked": []}
        scales = []
        timing = {name: 0.0 for name in errors}
        for _, image, reference in photos:
            for copy in range(args.per_photo):
                frame, truth, scale = place(image, reference, rng, out_w, out_h, hand_px, mirror=bool(copy % 2))
                scales.append(scale)
                start = time.perf_counter()
                errors["raw static"].append(match(raw.detect(frame), truth))
                timing["raw static"] += time.perf_counter() - start
                ours.reset()
                start = time.perf_counter()
                errors["ours, 1st look"].append(match(ours.detect(frame), truth))
                timing["ours, 1st look"] += time.perf_counter() - start
                start = time.perf_counter()
                errors["ours, tracked"].append(match(ours.detect(frame), truth))
                timing["ours, tracked"] += time.perf_counter() - start
        count = len(scales)
        rows[kind] = {name: (*summary(e), count / timing[name]) for name, e in errors.items()}
        rows[kind]["_count"] = count
        rows[kind]["_scale"] = float(np.mean(scales))
    lines += ["", "Real photos (4 photos x {} turned/mirrored copies per size; reference: plain MediaPipe on the "
              "full-size photo):".format(args.per_photo), "",
              "| size | detector | found | mean err. px | median err. px | images/s |", "|---|---|---|---|---|---|"]
    for kind, label in (("large", "large (hand 150-200 px, 256x256)"), ("shrunk", "shrunk (hand 55-90 px, 512x424)")):
        for name in ("raw static", "ours, 1st look", "ours, tracked"):
            found, mean, median, rate = rows[kind][name]
            lines.append(f"| {label} | {name} | {found:.1f}% | {mean:.2f} | {median:.2f} | {rate:.1f} |")
    large_at_scale = {name: rows["large"][name][1] * rows["shrunk"]["_scale"] / rows["large"]["_scale"]
                      for name in ("raw static", "ours, tracked")}
    lines += ["", "Large-size error at the shrunk scale (x{:.3f}): raw static {:.2f} px, ours tracked {:.2f} px.".format(
        rows["shrunk"]["_scale"] / rows["large"]["_scale"], large_at_scale["raw static"], large_at_scale["ours, tracked"])]

    # two-hand sessions: registered frame and colour stream
    with tempfile.TemporaryDirectory() as folder:
        detectors = [raw, RawSolutions(static=False), RawTasks(Path(folder)), ours, Ours(model_complexity=0)]
        lines += ["", "Two real hands moving (60-85 px in 512x424; x3.75 on the 1920x1080 colour frame, its middle rows), "
                  f"{args.frames} frames each:", "",
                  "| stream | detector | frames/s | vs raw static | CPU ms/frame | found | mean err. px | median err. px |",
                  "|---|---|---|---|---|---|---|---|"]
        profiles, streams = {}, {}
        for stream, scale_up in (("512x424", 1.0), ("1920x1080", 3.75)):
            frames = session_frames(photos, np.random.default_rng(args.seed + 1), args.frames, scale_up)
            streams[stream] = frames
            results = {}
            for d in detectors:
                profiles[(stream, d.name)] = {}
                results[d.name] = run_session(d, frames, profiles[(stream, d.name)])
            base = results["raw static"][0]
            for name, (rate, cpu_ms, found, mean, median) in results.items():
                lines.append(f"| {stream} | {name} | {rate:.1f} | {rate / base:.2f} | {cpu_ms:.0f} | {found:.1f}% "
                             f"| {mean:.2f} | {median:.2f} |")
        loop = detect_loop_rates(streams["512x424"], streams["1920x1080"], Path(folder))
    lines += ["", "The same frames written as a session (registered PNG, colour JPEG) and read back: frames/s of "
              "`run_detector` (what `tensorpipe detect` runs; it decodes the next frame on a second thread) and of a "
              "plain read-then-detect loop, ours with the defaults:", "",
              "| stream | run_detector | read, then detect | ratio |", "|---|---|---|---|"]
    for stream, (threaded, plain) in loop.items():
        lines.append(f"| {stream} | {threaded:.1f} | {plain:.1f} | {threaded / plain:.2f} |")
    alone = {c: model_alone_ms(c) for c in (1, 0)}
    versus = graph_against_direct(ours.detector, streams["512x424"])
    steps = ["landmark_prepare", "landmark_graph", "landmark_read", "palm", "arm", "rest of the tracker", "total"]
    lines += ["", "Where ours spends a session frame (wall ms per frame, same runs as above; landmark calls per frame "
              "in brackets), and the landmark model alone (ai_edge_litert, 1 thread, x calls per frame):", "",
              "| stream | detector | " + " | ".join(s.replace("_", " ") for s in steps) + " | model alone, wall / CPU |",
              "|---|---|" + "---|" * (len(steps) + 1)]
    for (stream, name), profile in profiles.items():
        if not profile:
            continue
        complexity = 0 if "model_complexity 0" in name else 1
        calls = profile["_landmark_calls"]
        model = ("not installed" if alone[complexity] is None else
                 f"{alone[complexity][0] * calls:.1f} / {alone[complexity][1] * calls:.1f}")
        lines.append(f"| {stream} | {name} ({calls:.1f}) | " + " | ".join(f"{profile[s]:.1f}" for s in steps)
                     + f" | {model} |")
    if versus is not None:
        lines += ["", "The landmark step for two tracked hands (512x424), the graphs against the same model run directly "
                  "(cv2.warpAffine crop, ai_edge_litert interpreter, 1 thread), interleaved: graphs "
                  f"{versus['graphs'][0]:.1f} ms wall / {versus['graphs'][1]:.1f} ms CPU, direct "
                  f"{versus['direct'][0]:.1f} / {versus['direct'][1]:.1f} (CPU ratio "
                  f"{versus['graphs'][1] / versus['direct'][1]:.2f})."]
    counts = ours.detector.counts
    lines += ["", f"Ours over the whole run: {counts['tracked']} hands tracked by the landmark model alone, "
              f"{counts['lost']} lost, {counts['palm_searches']} palm-detector calls, "
              f"{counts['found_by_search']} hands found by a palm search, {counts['arm_searches']} arm searches "
              f"(pose model), {counts['found_by_arm']} hands found from an arm.",
              f"Load average after the run: {' / '.join(f'{v:.1f}' for v in os.getloadavg())}."]
    text = "\n".join(lines)
    print(text)
    if args.write_docs:
        docs = DOCS.read_text()
        if BEGIN not in docs or END not in docs:
            raise SystemExit(f"{DOCS}: markers {BEGIN} / {END} not found")
        head, rest = docs.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        DOCS.write_text(f"{head}{BEGIN}\n{text}\n{END}{tail}")
        print(f"tables written to {DOCS}")


if __name__ == "__main__":
    main()
