"""Left/right consistency: swaps, duplicated hands and a wrong start are corrected and counted."""

from __future__ import annotations

import numpy as np
import pytest

from .drawn_hand import hand_keypoints
from handtraj.tensorpipe.keypoints.store import empty_keypoints
from handtraj.tensorpipe.keypoints.tracking import TrackingConfig, enforce_consistency, hand_centres_and_sizes


def two_hands(frames: int = 40) -> np.ndarray:
    """Truth: the left hand moves right from x=120, the right hand left from x=400, 60 px hands."""
    k = empty_keypoints(frames)
    for f in range(frames):
        k[f, 0, :, :2] = hand_keypoints((120 + 2 * f, 220), 60, flip=True)
        k[f, 1, :, :2] = hand_keypoints((400 - 2 * f, 230), 60)
    k[..., 2] = 0.9
    return k


def same(a: np.ndarray, b: np.ndarray) -> bool:
    return np.array_equal(np.isnan(a), np.isnan(b)) and np.allclose(np.nan_to_num(a), np.nan_to_num(b))


def test_clean_sequence_is_untouched():
    truth = two_hands()
    result = enforce_consistency(truth)
    assert result.frames_corrected == 0
    assert same(result.keypoints, truth)


def test_swaps_and_a_relabelled_single_hand_are_fixed():
    truth = two_hands()
    detected = truth.copy()
    for f in (5, 6, 20):
        detected[f] = detected[f, ::-1]
    detected[30, 1] = detected[30, 0]  # only the left hand seen, reported as "right"
    detected[30, 0] = (np.nan, np.nan, 0)
    expected = truth.copy()
    expected[30, 1] = (np.nan, np.nan, 0)
    result = enforce_consistency(detected)
    assert same(result.keypoints, expected)
    assert result.swapped.nonzero()[0].tolist() == [5, 6, 20, 30]
    assert result.counts()["tracking_frames_corrected"] == 4
    assert "exchanged" in result.reasons[5][0]


def test_double_right_keeps_one_copy():
    truth = two_hands()
    detected = truth.copy()
    detected[12, 0] = detected[12, 1] + np.array([2.0, 1.0, 0.0], dtype=np.float32)  # both boxes on the right hand
    result = enforce_consistency(detected)
    assert result.duplicates_removed.nonzero()[0].tolist() == [12]
    assert np.isnan(result.keypoints[12, 0, :, 0]).all()
    assert same(result.keypoints[12, 1], truth[12, 1])
    assert "second copy" in result.reasons[12][0]


def test_wrong_labels_at_the_start_are_flipped_by_the_majority():
    truth = two_hands()
    detected = truth.copy()
    detected[:2] = detected[:2, ::-1]  # the detector starts swapped, then is right
    result = enforce_consistency(detected)
    assert same(result.keypoints, truth)
    assert result.swapped.nonzero()[0].tolist() == [0, 1]


def test_a_long_gap_starts_a_new_segment_without_memory():
    truth = two_hands()
    detected = truth.copy()
    detected[10:25] = empty_keypoints(15)  # 1 s gap at 15 Hz (> max_gap_s)
    detected[25:] = detected[25:, ::-1]  # after the gap the detector is consistently "swapped"
    times = np.arange(40) / 15.0
    result = enforce_consistency(detected, times, TrackingConfig(max_gap_s=0.5))
    # no position memory across the gap and no majority against the labels: nothing to correct
    assert result.frames_corrected == 0


def test_disabled_pass_returns_the_input():
    detected = two_hands()
    detected[3] = detected[3, ::-1]
    result = enforce_consistency(detected, config=TrackingConfig(enabled=False))
    assert result.frames_corrected == 0 and same(result.keypoints, detected)


def test_centres_and_sizes_against_a_loop():
    k = two_hands(3)
    k[1, 0, :10] = (np.nan, np.nan, 0)
    k[2, 1] = (np.nan, np.nan, 0)
    centres, sizes = hand_centres_and_sizes(k)
    for f in range(3):
        for h in range(2):
            points = [p[:2] for p in k[f, h] if p[2] > 0]
            if not points:
                assert np.isnan(sizes[f, h]) and np.isnan(centres[f, h]).all()
                continue
            points = np.array(points)
            np.testing.assert_allclose(centres[f, h], points.mean(axis=0), rtol=1e-5)
            np.testing.assert_allclose(sizes[f, h], np.linalg.norm(points.max(0) - points.min(0)), rtol=1e-5)


def test_bad_shape():
    with pytest.raises(ValueError, match="shape"):
        enforce_consistency(np.zeros((3, 21, 3)))


def test_two_hands_close_together_are_not_taken_for_one():
    # a clap, one hand over the other: the centres meet but the keypoints lie a finger apart
    truth = two_hands()
    detected = truth.copy()
    detected[12, 0, :, :2] = detected[12, 1, :, :2] + np.array([10.0, -8.0], dtype=np.float32)
    result = enforce_consistency(detected)
    assert result.duplicates_removed.sum() == 0
    assert np.isfinite(result.keypoints[12, :, :, 0]).all()


def test_a_right_hand_read_by_the_left_model_is_a_duplicate():
    # OpenPose's left box on the right hand: the same points with the fingers' order mirrored
    from handtraj.tensorpipe.keypoints.tracking import _MIRROR

    truth = two_hands()
    detected = truth.copy()
    detected[12, 0] = detected[12, 1][_MIRROR] + np.array([1.5, -1.0, 0.0], dtype=np.float32)
    result = enforce_consistency(detected)
    assert result.duplicates_removed.nonzero()[0].tolist() == [12]


def test_in_place_correction_uses_the_callers_array():
    truth = two_hands()
    detected = truth.copy()
    detected[5] = detected[5, ::-1]
    result = enforce_consistency(detected, inplace=True)
    assert result.keypoints is detected
    assert same(detected, truth)


class CopyingRows:
    """Rows that hand out copies and take writes, like a file of rows (process's work spool)."""

    def __init__(self, array):
        self.array, self.shape, self.writes = array.copy(), array.shape, 0

    def __getitem__(self, rows):
        return self.array[rows].copy()

    def __setitem__(self, rows, values):
        self.array[rows] = values
        self.writes += 1


def test_rows_on_disk_are_corrected_a_block_at_a_time_like_an_array(monkeypatch):
    import handtraj.tensorpipe.keypoints.tracking as tracking

    monkeypatch.setattr(tracking, "BLOCK_FRAMES", 7)
    truth = two_hands()
    detected = truth.copy()
    for f in (5, 6, 20):
        detected[f] = detected[f, ::-1]
    detected[:2] = detected[:2, ::-1]  # a wrong start: the majority pass flips it back
    detected[12, 0] = detected[12, 1] + np.array([2.0, 1.0, 0.0], dtype=np.float32)
    expected = enforce_consistency(detected)
    rows = CopyingRows(detected)
    result = enforce_consistency(rows, inplace=True)
    assert result.keypoints is rows and rows.writes > 0
    assert same(rows.array, expected.keypoints)
    assert np.array_equal(result.swapped, expected.swapped)
    assert np.array_equal(result.duplicates_removed, expected.duplicates_removed)
