"""MediaPipe backend on drawn hands (no annotated real hand photo ships with a registry package we
could find: see docs/benchmarks.md, MediaPipe detector).

The drawing (tests/keypoints/drawn_hand.py) shows the back of the hand (nails visible) with the
thumb towards the image's left: the person's right hand for a camera that is not mirrored.
"""

from __future__ import annotations

import numpy as np
import pytest

from handtraj.kernels.hand_model import LEFT, RIGHT
from handtraj.tensorpipe.keypoints.mediapipe_backend import MediaPipeConfig, real_hand
from .drawn_hand import render_hand


def test_convention_handedness_mapping():
    # MediaPipe labels as if the image were a mirrored selfie view
    assert real_hand("Left", camera_mirrored=True) == LEFT
    assert real_hand("Right", camera_mirrored=True) == RIGHT
    assert real_hand("Left", camera_mirrored=False) == RIGHT
    assert real_hand("Right", camera_mirrored=False) == LEFT
    with pytest.raises(ValueError):
        real_hand("both", camera_mirrored=False)


def test_config_validation():
    from handtraj.tensorpipe.config import ConfigError, from_mapping

    with pytest.raises(ConfigError, match="model_complexity"):
        from_mapping(MediaPipeConfig, {"model_complexity": 3})


@pytest.fixture(scope="module")
def detector():
    pytest.importorskip("mediapipe", reason="mediapipe not installed (pip install 'handtraj[detect]')")
    from handtraj.tensorpipe.keypoints.mediapipe_backend import MediaPipeHandDetector

    det = MediaPipeHandDetector(MediaPipeConfig(min_detection_confidence=0.4))
    yield det
    det.close()


def box_of(points: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    return points.min(axis=0) - margin, points.max(axis=0) + margin


def test_mediapipe_finds_21_keypoints_inside_the_hand_box(detector):
    image, (truth,) = render_hand(hands=[{"centre": (256, 225), "size": 170}], seed=4)
    detector.reset()
    hands = detector.detect(image)
    right = hands[RIGHT]
    assert np.isfinite(right[:, :2]).all() and (right[:, 2] > 0.4).all()
    low, high = box_of(truth, 0.08 * 170)
    assert ((right[:, :2] >= low) & (right[:, :2] <= high)).all()
    assert np.median(np.linalg.norm(right[:, :2] - truth, axis=1)) < 0.06 * 170
    assert np.isnan(hands[LEFT, :, 0]).all()


def test_mirrored_drawing_is_the_left_hand(detector):
    image, (truth,) = render_hand(hands=[{"centre": (256, 225), "size": 170, "flip": True}], seed=5)
    detector.reset()
    hands = detector.detect(image)
    assert np.isfinite(hands[LEFT, :, 0]).all() and np.isnan(hands[RIGHT, :, 0]).all()
    assert np.median(np.linalg.norm(hands[LEFT, :, :2] - truth, axis=1)) < 0.06 * 170


def two_hands(frame: int, size: float = 90.0, left: bool = True, right: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A frame of two drawn hands moving towards each other (left hand drawn mirrored)."""
    hands = []
    if left:
        hands.append({"centre": (150 + 4 * frame, 220), "size": size, "flip": True})
    if right:
        hands.append({"centre": (360 - 4 * frame, 230), "size": size})
    image, truth = render_hand(hands=hands, seed=frame)
    return image, truth


def test_tracking_runs_the_palm_detector_only_when_a_hand_is_missing(detector):
    detector.reset()
    calls = dict(detector.graphs.calls)
    for frame in range(5):
        image, truth = two_hands(frame)
        hands = detector.detect(image)
        assert np.isfinite(hands[..., 0]).all(), f"frame {frame}: {detector.frame_reasons}"
        for h, t in zip((LEFT, RIGHT), truth):
            assert np.median(np.linalg.norm(hands[h, :, :2] - t, axis=1)) < 0.06 * 90
        assert detector.frame_reasons == []
    assert detector.graphs.calls["palm"] - calls["palm"] == 1  # the first frame only
    assert detector.graphs.calls["landmark"] - calls["landmark"] == 2 + 2 * 4  # palms found, then tracking
    # the right hand leaves: lost at once -> palm search (near it, whole image, one tile of 4)
    palm = detector.graphs.calls["palm"]
    image, _ = two_hands(5, right=False)
    hands = detector.detect(image)
    assert np.isfinite(hands[LEFT, :, 0]).all() and np.isnan(hands[RIGHT, :, 0]).all()
    assert detector.graphs.calls["palm"] - palm == 1 + 1 + 1
    assert detector.frame_reasons == ["right: not detected, lost by the tracker (landmark model: no hand in "
                                      "the predicted square) and the palm detector found none"]
    # still missing: searched every lost_search_every (2) frames, the left hand stays tracked
    palm = detector.graphs.calls["palm"]
    image, _ = two_hands(6, right=False)
    detector.detect(image)
    assert detector.graphs.calls["palm"] == palm and "every 2 frames" in detector.frame_reasons[0]
    image, _ = two_hands(7)
    hands = detector.detect(image)
    assert np.isfinite(hands[..., 0]).all()  # back, found by the search, in its own slot
    assert detector.graphs.calls["palm"] > palm


def test_crop_tracking_follows_a_small_hand(detector):
    # a 70 px hand (about 1 m away in the 512x424 frame) moving across the image
    # (at this size MediaPipe's handedness is a guess; what matters here is that the tracker
    # keeps finding the hand and keeps its identity)
    detector.reset()
    tracked_before, palm_before = detector.counts["tracked"], detector.graphs.calls["palm"]
    errors, slots = [], []
    for i in range(4):
        image, (truth,) = render_hand(hands=[{"centre": (180 + 25 * i, 240), "size": 70}], seed=10 + i)
        hands = detector.detect(image)
        found = [h for h in (LEFT, RIGHT) if np.isfinite(hands[h, :, 0]).all()]
        assert len(found) == 1, f"frame {i}: hands found in slots {found}"
        slots.append(found[0])
        errors.append(np.median(np.linalg.norm(hands[found[0], :, :2] - truth, axis=1)))
    assert max(errors) < 0.1 * 70
    assert len(set(slots)) == 1
    assert detector.counts["tracked"] - tracked_before == 3  # frames after the first: the landmark model alone
    # the other hand is missing all along: searched for on the first frame and every 2nd after
    assert detector.graphs.calls["palm"] - palm_before <= 3 * 6


def test_native_chatter_goes_to_the_log_not_the_terminal():
    """TFLite, absl and glog print to file descriptor 2 from C++; none of it may reach the user's
    terminal. A fresh interpreter, so that the import-time lines are seen too."""
    pytest.importorskip("mediapipe")
    import subprocess
    import sys

    code = ("import logging, numpy as np\n"
            "logging.basicConfig(level=logging.DEBUG, format='LOG %(name)s %(message)s', "
            "stream=__import__('sys').stdout)\n"
            "from handtraj.tensorpipe.keypoints.mediapipe_backend import MediaPipeHandDetector\n"
            "d = MediaPipeHandDetector()\n"
            "d.detect(np.full((424, 512, 3), 90, np.uint8))\n"
            "d.close()\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stderr == ""
    assert "XNNPACK" in run.stdout  # it was said, to the log


def test_no_hand_gives_nan_and_a_reason_per_hand(detector):
    detector.reset()
    hands = detector.detect(np.full((424, 512, 3), 100, np.uint8))
    assert np.isnan(hands[..., :2]).all() and (hands[..., 2] == 0).all()
    assert [r.split(":")[0] for r in detector.frame_reasons] == ["left", "right"]
    assert all("neither its arm (pose model) nor the palm detector" in r for r in detector.frame_reasons)


@pytest.mark.parametrize("seed, size", [(1, 42), (6, 36)])
def test_thesis_whole_frame_mediapipe_misses_small_hands(seed, size):
    """The thesis found MediaPipe missing hands at working distance: its palm detector sees the
    frame shrunk to 192x192. A 36-42 px hand in 512x424 (about 1.6-1.9 m away) is not found by plain
    whole-frame MediaPipe; the backend's tiled search (and then tracking) finds it."""
    pytest.importorskip("mediapipe")
    from handtraj.tensorpipe.keypoints.mediapipe_backend import MediaPipeHandDetector

    image, (truth,) = render_hand(hands=[{"centre": (150 + 30 * seed, 250), "size": size}], seed=seed)
    plain = MediaPipeHandDetector(MediaPipeConfig(search_tiles=1))
    ours = MediaPipeHandDetector(MediaPipeConfig())
    try:
        assert np.isnan(plain.detect(image)[..., 0]).all()
        hands = ours.detect(image)
    finally:
        plain.close()
        ours.close()
    found = [h for h in (LEFT, RIGHT) if np.isfinite(hands[h, :, 0]).all()]
    assert len(found) == 1  # one hand, not a second copy from an overlapping tile
    assert np.median(np.linalg.norm(hands[found[0], :, :2] - truth, axis=1)) < 0.1 * size


REAL_HANDS = __import__("pathlib").Path(__file__).parent / "data" / "real_hands"


@pytest.mark.parametrize("name", ["Histogram_Comparison_Source_0.jpg", "handDst.jpg"])
def test_real_photo_at_working_distance_and_mirrored(detector, name):
    """A real hand photo (tests/keypoints/data/real_hands, no annotations): the keypoints found on
    the full-size photo, shrunk with it until the hand is 70 px wide in a 512x424 frame, are found
    again there; the mirrored photo is the other hand."""
    import cv2

    photo = cv2.imread(str(REAL_HANDS / name))
    detector.reset()
    big = detector.detect(photo)
    slots = [h for h in (LEFT, RIGHT) if np.isfinite(big[h, :, 0]).all()]
    assert len(slots) == 1
    reference = big[slots[0], :, :2].astype(np.float64)
    scale = 70.0 / float((reference.max(0) - reference.min(0)).max())
    matrix = np.array([[scale, 0.0, 256.0], [0.0, scale, 212.0]])
    matrix[:, 2] -= scale * (reference.min(0) + reference.max(0)) / 2
    small = cv2.warpAffine(cv2.GaussianBlur(photo, (5, 5), 0), matrix, (512, 424), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    truth = reference @ matrix[:, :2].T + matrix[:, 2]
    detector.reset()
    for look in range(2):  # palm search, then tracked on the square from the first landmarks
        hands = detector.detect(small)
        assert np.isfinite(hands[slots[0], :, 0]).all(), detector.frame_reasons
        error = np.linalg.norm(hands[slots[0], :, :2] - truth, axis=1).mean()
        assert error < 3.0, f"look {look}: mean error {error:.2f} px"
    detector.reset()
    mirrored = detector.detect(np.ascontiguousarray(photo[:, ::-1]))
    assert np.isfinite(mirrored[1 - slots[0], :, 0]).all() and np.isnan(mirrored[slots[0], :, 0]).all()


def test_a_missing_hand_is_seeded_from_its_arm():
    """basketball1.png (real, two people): the left person's hands hold a ball, about 30 px, which
    the palm detector does not find; the pose model's wrist and knuckles put the landmark model on
    one of them. Without the arm seed the same frame has only the other person's open hand."""
    pytest.importorskip("mediapipe")
    import cv2

    from handtraj.tensorpipe.keypoints.mediapipe_backend import MediaPipeHandDetector

    photo = cv2.imread(str(REAL_HANDS / "basketball1.png"))
    found = {}
    for seed in (True, False):
        det = MediaPipeHandDetector(MediaPipeConfig(arm_seed=seed))
        try:
            hands = det.detect(photo)
            found[seed] = [hands[h, :, :2] for h in (LEFT, RIGHT) if np.isfinite(hands[h, :, 0]).all()]
            assert det.counts["found_by_arm"] == (1 if seed else 0) and det.graphs.calls["pose"] == int(seed)
            if seed:
                # the arm search never repeats on the tracked frame after
                det.detect(photo)
                assert det.graphs.calls["pose"] == 1 and det.counts["tracked"] == 2
        finally:
            det.close()
    assert len(found[True]) == 2 and len(found[False]) == 1
    by_arm = [h for h in found[True] if h[:, 0].max() < 320]  # the left person's hand
    assert len(by_arm) == 1 and (np.ptp(by_arm[0], axis=0) > 15).all()
    assert not any(h[:, 0].max() < 320 for h in found[False])


def test_no_person_pauses_the_arm_search(detector):
    """On a photo of a hand alone the pose model finds no arm: the arm search waits
    arm_retry_frames frames before it runs again, while the palm search goes on."""
    import cv2

    blank = np.full((424, 512, 3), 100, np.uint8)
    detector.reset()
    detector.detect(cv2.imread(str(REAL_HANDS / "Histogram_Comparison_Source_0.jpg")))
    pose = detector.graphs.calls["pose"]
    for _ in range(detector.config.arm_retry_frames):
        detector.detect(blank)
    assert detector.graphs.calls["pose"] == pose
    detector.detect(blank)
    detector.detect(blank)
    assert detector.graphs.calls["pose"] == pose + 1


def test_arm_sides_follow_camera_mirrored(detector):
    """The pose model names the person's own sides in an image that is not mirrored: the mirrored
    photo, read with camera_mirrored=True, puts each arm's hand square in the same real-hand slot,
    at the mirrored place."""
    import cv2

    photo = cv2.imread(str(REAL_HANDS / "basketball1.png"))
    width = photo.shape[1]
    plain = detector.graphs.arms(photo, camera_mirrored=False)
    mirrored = detector.graphs.arms(np.ascontiguousarray(photo[:, ::-1]), camera_mirrored=True)
    assert sorted(plain) == sorted(mirrored) == [LEFT, RIGHT]
    for hand in (LEFT, RIGHT):
        assert abs(width - mirrored[hand][0] - plain[hand][0]) < 6 and abs(mirrored[hand][1] - plain[hand][1]) < 6
