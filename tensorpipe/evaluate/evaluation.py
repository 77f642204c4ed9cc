"""`evaluate_output`: compare a processing output folder with motion-capture ground truth.

Steps (each documented where it is implemented):

1. read ``OUT/trajectory_<hand>.csv`` (:mod:`.trajectory`) and the ground truth (:mod:`.truth`);
2. clock: time offset by a rigid registration at every candidate offset, the truth's position
   marker modelled as a point on the hand a constant lever from ours where the truth has an
   orientation, refined below the candidate spacing on the same cost
   (:func:`.align.estimate_time_offset_by_registration`; ``clock.method: speed``: from the speed
   profiles, :func:`.align.estimate_time_offset`, then polished by minimising the registered RMSE)
   or given;
3. ground truth resampled onto our timestamps shifted by the offset (gaps stay gaps);
4. frame: one similarity camera -> Vicon for all hands (one camera), Umeyama on the paired
   samples, or a known transform;
5. metrics per hand (:mod:`.metrics`): thesis Table 7 figures, RMSE/p95, orientation error,
   coverage, DTW; leather-surface orientation (:mod:`.leather`) when its markers exist;
6. ``OUT/evaluation/metrics.json``, ``table.md``, the leather trajectory CSVs and the plots.
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from handtraj.tensorpipe.config import to_mapping
from handtraj.tensorpipe.output_guard import OutputFolder
from handtraj.tensorpipe.process.outputs import (
    METADATA_NAME, Trajectory, frame_name, read_metadata, read_trajectories, write_rotation_trajectory_csv,
)

from . import metrics
from .align import (SimilarityTransform, estimate_time_offset, estimate_time_offset_by_registration, load_transform,
                    refine_time_offset, resample_positions, resample_rotations, robust_umeyama, umeyama)
from .config import EvaluateConfig, load_evaluate_config
from .leather import surface_frames
from .plots import write_plots
from .truth import TruthTrack, load_truth
from .tum import export_tum, rotation_to_quaternion_wxyz

HANDS = ("left", "right")

FORMAT_VERSION = 1


@dataclass
class HandSeries:
    """Aligned samples of one hand on our clock (for metrics and plots).

    Attributes:
        times: ``(N,)`` our seconds; ours: ``(N, 3)`` our positions mapped into the truth frame (m);
        truth: ``(N, 3)`` ground truth at ``times + offset`` (m); valid: ``(N,)`` both defined;
        angle_error_deg: ``(N,)`` orientation error (NaN where undefined) or None;
        leather_disagreement_deg: ``(N,)`` or None.
    """

    times: np.ndarray
    ours: np.ndarray
    truth: np.ndarray
    valid: np.ndarray
    angle_error_deg: np.ndarray | None = None
    leather_disagreement_deg: np.ndarray | None = None


def _truth_on_our_clock(ours: Trajectory, truth: TruthTrack, offset_s: float) -> tuple[np.ndarray, np.ndarray]:
    positions, ok = resample_positions(truth.times, truth.positions, ours.t + offset_s)
    return positions, ok & ours.valid


def _register(our: dict[str, Trajectory], tracks: dict[str, TruthTrack], offset_s: float, with_scale: bool,
              known: SimilarityTransform | None, config: EvaluateConfig) -> tuple[SimilarityTransform, int, float, float]:
    """Transform camera -> truth from all hands' paired samples (one camera).

    Returns the transform, the number of pairs, the RMSE of the inliers (m; all pairs when not
    robust or given) and the inlier fraction.
    """
    source, target = [], []
    for hand, track in tracks.items():
        truth_xyz, ok = _truth_on_our_clock(our[hand], track, offset_s)
        source.append(our[hand].position[ok])
        target.append(truth_xyz[ok])
    source, target = np.concatenate(source), np.concatenate(target)
    if len(source) < 3:
        raise ValueError(f"only {len(source)} samples overlap with the ground truth at offset {offset_s:.3f} s; "
                         "check --time-offset or the truth file")
    inliers = np.ones(len(source), dtype=bool)
    if known is not None:
        transform = known
    elif config.registration.robust:
        transform, inliers = robust_umeyama(source, target, with_scale, config.registration.inlier_factor,
                                            config.registration.min_threshold_m)
    else:
        transform = umeyama(source, target, with_scale)
    residual = np.linalg.norm(transform.apply(source[inliers]) - target[inliers], axis=1)
    return transform, len(source), float(np.sqrt(np.mean(residual ** 2))), float(inliers.mean())


def _dtw_summary(series: HandSeries, config: EvaluateConfig) -> dict:
    """DTW between our aligned positions and the truth on our clock, over the instants where both
    exist (a gap in either is then not counted as a difference in shape; the timing within the
    sequences is free to warp within the band)."""
    a, b = series.ours[series.valid], series.truth[series.valid]
    if len(a) < 2:
        return {"mean_mm": None, "cost_m": None, "path_length": 0}
    step = max(1, math.ceil(len(a) / config.dtw.max_samples))
    a, b = a[::step], b[::step]
    times = series.times[series.valid][::step]
    duration = max(times[-1] - times[0], 1e-9)
    window = max(int(math.ceil(config.dtw.window_s / duration * len(a))), 2)
    cost, length = metrics.dtw(a, b, window=window)
    return {"mean_mm": cost / length * 1000.0, "cost_m": cost, "path_length": length, "samples": len(a),
            "window_samples": window}


def _thesis_metrics(times: np.ndarray, ours_xyz: np.ndarray, track: TruthTrack, offset_s: float,
                    rate_hz: float | None) -> dict:
    """Thesis Table 7 figures on a uniform grid at ``rate_hz`` (None: on our samples)."""
    defined = np.isfinite(ours_xyz).all(axis=1)
    if rate_hz is None or defined.sum() < 2:
        truth_xyz, ok = resample_positions(track.times, track.positions, times + offset_s)
        result = metrics.thesis_gradient_metrics(truth_xyz, ours_xyz, ok & defined)
        step = float(np.median(np.diff(times))) if len(times) > 1 else math.nan
        result["rate_hz"] = 1.0 / step if step > 0 else None
    else:
        t_valid = times[defined]
        grid = np.arange(t_valid[0], t_valid[-1] + 0.5 / rate_hz, 1.0 / rate_hz)
        ours_grid, ok_ours = resample_positions(times, ours_xyz, grid)
        truth_grid, ok_truth = resample_positions(track.times, track.positions, grid + offset_s)
        result = metrics.thesis_gradient_metrics(truth_grid, ours_grid, ok_ours & ok_truth)
        result["rate_hz"] = rate_hz
    rate = result["rate_hz"]
    # the same in per-second units, comparable across rates
    result["mse_m2_per_s2"] = result["mse"] * rate ** 2 if result["mse"] is not None and rate else None
    result["max_gradient_m_per_s"] = result["max_gradient"] * rate if result["max_gradient"] is not None and rate else None
    return result


def _orientation(series_R_ours: np.ndarray, truth_R: np.ndarray, remove_offset: bool) -> tuple[dict, np.ndarray]:
    raw = metrics.geodesic_angles_deg(truth_R, series_R_ours)
    result: dict[str, Any] = {"raw": metrics.angle_statistics_deg(raw)}
    shown = raw
    if remove_offset:
        offset = metrics.constant_offset_rotation(truth_R, series_R_ours)
        removed = metrics.geodesic_angles_deg(truth_R, series_R_ours @ offset)
        result["offset_removed"] = metrics.angle_statistics_deg(removed)
        result["offset_rotation_deg"] = float(metrics.geodesic_angles_deg(np.eye(3)[None], offset[None])[0])
        shown = removed
    return result, shown


def _estimate_clock(pairs: list, config: EvaluateConfig, warnings: list[str], with_scale: bool = False) -> tuple[float, dict]:
    """Clock offset (for ``speed``: before the RMSE polish) and its report; ambiguity goes to
    ``warnings``. ``pairs``: ``(t_ours, p_ours, t_truth, p_truth, R_truth or None)`` per hand."""
    clock_cfg = config.clock
    if clock_cfg.method == "registration":
        found = estimate_time_offset_by_registration(pairs, clock_cfg.rate_hz, clock_cfg.max_offset_s,
                                                     keep=clock_cfg.keep_fraction, max_samples=clock_cfg.max_samples,
                                                     lever=clock_cfg.lever, lever_prior_m=clock_cfg.lever_prior_m,
                                                     refine_step_s=clock_cfg.refine_step_s, with_scale=with_scale)
        candidates = found.candidates(3, clock_cfg.candidate_separation_s)
        margin = found.margin(clock_cfg.candidate_separation_s)
        lever = clock_cfg.lever and any(len(pair) > 4 and pair[4] is not None for pair in pairs)
        clock = {"method": "rigid registration over candidate offsets" + (", marker lever on the hand" if lever else ""),
                 "coarse_offset_s": found.offset_s, "refine_step_s": clock_cfg.refine_step_s,
                 "unexplained_fraction": found.score, "peaks_s": [c[0] for c in candidates],
                 "peak_unexplained_fractions": [c[1] for c in candidates], "margin": margin}
        low, high = found.interval(clock_cfg.interval_tolerance)
        clock["offset_interval_s"] = [low, high]
        clock.update(clock_confidence(found.lags_s, found.scores, candidates))
        problems = []
        if high - low > clock_cfg.max_interval_s:
            problems.append(f"offsets from {low:.3f} to {high:.3f} s fit within {clock_cfg.interval_tolerance:.0%} of the best")
        if len(candidates) > 1 and margin < clock_cfg.registration_margin:
            problems.append(f"{candidates[0][1]:.1%} of the movement unexplained at {candidates[0][0]:.3f} s vs "
                            f"{candidates[1][1]:.1%} at {candidates[1][0]:.3f} s (margin {margin:.0%})")
        median = clock["cost_curve"]["median_unexplained_fraction"]
        if median and found.score > clock_cfg.max_best_to_median * median:
            problems.append(f"flat cost curve: the best offset leaves {found.score:.1%} of the movement unexplained, "
                            f"the median offset {median:.1%}")
        clock["confidence"] = "ambiguous" if problems else "clear"
        if problems:  # one line: the user has to act on it, not read an essay
            warnings.append(f"clock offset {found.offset_s:.3f} s ambiguous: " + "; ".join(problems)
                            + "; check the plots or pass --time-offset")
        return found.offset_s, clock
    estimate = estimate_time_offset([pair[:4] for pair in pairs], clock_cfg.rate_hz, clock_cfg.max_offset_s, clock_cfg.min_overlap,
                                    clock_cfg.smoothing_s, clock_cfg.ranks)
    peaks = estimate.candidates(3)
    peak_scores = [float(np.interp(p, estimate.lags_s, np.nan_to_num(estimate.scores, nan=-1.0))) for p in peaks]
    clock = {"method": "speed cross-correlation" + (" (ranks)" if clock_cfg.ranks else ""),
             "correlation": estimate.correlation, "coarse_offset_s": estimate.offset_s,
             "peaks_s": peaks, "peak_scores": peak_scores}
    if len(peaks) > 1 and peak_scores[0] - peak_scores[1] < clock_cfg.ambiguity_margin:
        warnings.append(f"clock offset ambiguous: speed correlation {peak_scores[0]:.2f} at {peaks[0]:.3f} s and "
                        f"{peak_scores[1]:.2f} at {peaks[1]:.3f} s; check the plots or pass --time-offset")
    if estimate.correlation < clock_cfg.min_correlation:
        warnings.append(f"weak speed correlation ({estimate.correlation:.2f}): the estimated clock offset "
                        f"{estimate.offset_s:.3f} s may be wrong; pass --time-offset if it is known")
    return estimate.offset_s, clock


def clock_confidence(offsets_s: np.ndarray, scores: np.ndarray, candidates: list[tuple[float, float]],
                     points: int = 61) -> dict:
    """How sure the offset is: the second-best candidate and a summary of the cost curve.

    Args:
        offsets_s: ``(L,)`` offsets tried (s); scores: ``(L,)`` unexplained fraction of the
            movement at each (lower is better, NaN where too few samples overlap);
        candidates: ``(offset_s, score)`` of the separated minima, best first.

    Returns:
        ``second_best_offset_s`` / ``second_best_unexplained_fraction`` (None with one minimum),
        ``second_to_best_ratio``, and ``cost_curve``: the range and step of the offsets, the
        curve's best / median / worst score and up to ``points`` evenly spaced samples of it.
    """
    offsets_s, scores = np.asarray(offsets_s, dtype=float), np.asarray(scores, dtype=float)
    finite = np.isfinite(scores)
    second = candidates[1] if len(candidates) > 1 else (None, None)
    pick = np.unique(np.linspace(0, len(offsets_s) - 1, min(points, len(offsets_s))).round().astype(int))
    curve = {
        "offsets_from_s": float(offsets_s[0]) if len(offsets_s) else None,
        "offsets_to_s": float(offsets_s[-1]) if len(offsets_s) else None,
        "offset_step_s": float(np.median(np.diff(offsets_s))) if len(offsets_s) > 1 else None,
        "best_unexplained_fraction": float(np.min(scores[finite])) if finite.any() else None,
        "median_unexplained_fraction": float(np.median(scores[finite])) if finite.any() else None,
        "worst_unexplained_fraction": float(np.max(scores[finite])) if finite.any() else None,
        "sampled_offsets_s": [round(float(v), 4) for v in offsets_s[pick]],
        "sampled_unexplained_fraction": [None if not np.isfinite(v) else round(float(v), 5) for v in scores[pick]],
    }
    ratio = (second[1] / candidates[0][1]) if second[1] is not None and candidates[0][1] > 0 else None
    return {"second_best_offset_s": second[0], "second_best_unexplained_fraction": second[1],
            "second_to_best_ratio": ratio, "cost_curve": curve}


def evaluate_output(out_dir: str | Path, truth_path: str | Path, *, hands: list[str] | None = None,
                    marker: str | None = None, time_offset_s: float | None = None,
                    transform_path: str | Path | None = None, estimate_scale: bool | None = None,
                    plots_dir: str | Path | None | bool = None, config: EvaluateConfig | None = None,
                    config_path: str | Path | None = None, write: bool = True, strict: bool = True,
                    say=None, force: bool = False) -> dict:
    """Compare ``OUT/trajectory_<hand>.csv`` with ground truth and write ``OUT/evaluation/``.

    Args:
        out_dir: processing output folder (docs/architecture.md "Processing outputs").
        truth_path: Vicon Nexus CSV export or ``t x y z qx qy qz qw`` file.
        hands: hands to evaluate (default: those with a trajectory and a ground-truth marker).
        marker: position marker overriding the config (needs exactly one hand).
        time_offset_s: fixed ``t_truth = t_ours + offset`` instead of estimating it.
        transform_path: known camera-to-truth 4x4 transform instead of Umeyama.
        estimate_scale: estimate a scale (None: config).
        plots_dir: PNG folder; None = ``OUT/evaluation/plots`` when ``config.plots``; False = none.
        config / config_path: settings (default ``configs/evaluate.yaml``).
        write: write metrics.json, table.md, leather CSVs and plots.
        strict: malformed Nexus rows raise (False: read as missing, listed under ``problems``).
        say: called with a one-line description as each stage starts (progress; None: silent).
        force: replace the files a previous ``evaluate`` wrote (in ``OUT/evaluation`` and the
            plots folder); a file evaluate did not write is never replaced (``output_guard``).

    Returns:
        The metrics as written to ``metrics.json`` (JSON-serialisable).

    Raises:
        ValueError: unusable inputs; numpy's "SVD did not converge" and other linear-algebra
            failures come out as ValueError naming the output folder and the truth file.
    """
    try:
        return _evaluate_output(out_dir, truth_path, hands=hands, marker=marker, time_offset_s=time_offset_s,
                                transform_path=transform_path, estimate_scale=estimate_scale, plots_dir=plots_dir,
                                config=config, config_path=config_path, write=write, strict=strict, force=force,
                                say=say)
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"{out_dir} against {truth_path}: {exc} (the paired samples are degenerate or not finite)") from None


def _evaluate_output(out_dir, truth_path, *, hands, marker, time_offset_s, transform_path, estimate_scale,
                     plots_dir, config, config_path, write, strict, force, say=None) -> dict:
    out_dir = Path(out_dir)
    say = say or (lambda text: None)
    config = config or load_evaluate_config(config_path)
    with_scale = config.estimate_scale if estimate_scale is None else estimate_scale
    our = read_trajectories(out_dir)
    metadata = read_metadata(out_dir) if (out_dir / METADATA_NAME).is_file() else {}
    frame = frame_name(metadata, out_dir / METADATA_NAME)
    if hands is None:
        hands = [h for h in HANDS if h in our]
    else:
        unknown = [h for h in hands if h not in HANDS]
        if unknown:
            raise ValueError(f"hands must be left/right, got {unknown}")
        missing = [h for h in hands if h not in our]
        if missing:
            raise ValueError(f"{out_dir}: no trajectory_{missing[0]}.csv")
    if marker is not None and len(hands) != 1:
        raise ValueError("--marker names one hand's marker; give --hand too")
    say(f"reading the ground truth {truth_path} ...")
    tracks, capture = load_truth(truth_path, config, hands, marker, strict=strict)
    skipped = [h for h in hands if h not in tracks]

    warnings: list[str] = []
    # clock
    if time_offset_s is None:
        # the truth's orientation (when it has one) lets the registration model the marker's lever
        pairs = [(our[h].t, our[h].position, tracks[h].times, tracks[h].positions, tracks[h].rotations)
                 for h in tracks]
        say(f"estimating the clock offset (registration at every offset within +-{config.clock.max_offset_s:g} s) ...")
        offset, clock = _estimate_clock(pairs, config, warnings, with_scale and transform_path is None)
    else:
        offset, clock = float(time_offset_s), {"method": "given"}
    known = load_transform(transform_path) if transform_path is not None else None
    # the registration estimate is already refined on its own cost; this polish (the frame fit's
    # RMSE, which has no lever) serves the speed estimate, which is only a coarse peak
    if time_offset_s is None and config.clock.refine and config.clock.method == "speed":
        def rmse_at(candidate: float) -> float:
            try:
                return _register(our, tracks, candidate, with_scale, known, config)[2]
            except ValueError:
                return math.inf
        offset = refine_time_offset(offset, config.clock.refine_window_s, rmse_at)
        clock["refined"] = True
    clock["offset_s"] = offset
    say(f"registering the frames and computing the metrics at offset {offset:.3f} s ...")
    transform, pair_count, pooled_rmse, inlier_fraction = _register(our, tracks, offset, with_scale, known, config)
    method = "given" if known is not None else ("umeyama (with scale)" if with_scale else "kabsch (rigid)")
    if known is None and config.registration.robust:
        method += ", refitted on inliers"
    frame = {"method": method, "source": str(transform_path) if transform_path else None, "pairs": pair_count,
             "inlier_fraction": inlier_fraction, "inlier_rmse_mm": pooled_rmse * 1000.0, **transform.as_dict()}
    if inlier_fraction < 0.8:
        warnings.append(f"only {inlier_fraction:.0%} of the paired samples fit the registration; our trajectory "
                        "has gross errors (see position p95/max) or the clock offset is wrong")

    results: dict[str, Any] = {}
    series: dict[str, HandSeries] = {}
    evaluation_dir = out_dir / "evaluation"
    leather_results: dict[str, Any] = {}
    leather_files: dict[str, tuple] = {}  # written with the rest, as a whole, at the end
    for hand, track in tracks.items():
        mine = our[hand]
        truth_xyz, ok = _truth_on_our_clock(mine, track, offset)
        ours_xyz = np.where(mine.valid[:, None], transform.apply(np.nan_to_num(mine.position)), np.nan)
        hand_series = HandSeries(mine.t, ours_xyz, truth_xyz, ok)
        step = float(np.median(np.diff(mine.t))) if len(mine.t) > 1 else math.nan
        truth_valid = np.isfinite(track.positions).all(axis=1)
        entry: dict[str, Any] = {
            "truth_source": track.source, "orientation_source": track.orientation_source,
            "samples": int(ok.sum()), "our_samples": int(mine.valid.sum()), "sample_interval_s": step,
            "coverage": metrics.coverage(track.times, truth_valid, mine.t, mine.valid, offset),
            "coverage_within_our_span": metrics.coverage(track.times, truth_valid, mine.t, mine.valid, offset,
                                                         within_our_span=True),
            "thesis": _thesis_metrics(mine.t, ours_xyz, track, offset, config.thesis_rate_hz),
            "position": metrics.position_errors_mm(truth_xyz, ours_xyz, ok),
            "dtw": _dtw_summary(hand_series, config),
            "orientation": None,
        }
        R_ours_world = transform.apply_rotation(mine.rotation_matrices())
        if track.rotations is not None:
            truth_R, _ = resample_rotations(track.times, track.rotations, mine.t + offset)
            entry["orientation"], hand_series.angle_error_deg = _orientation(R_ours_world, truth_R,
                                                                             config.remove_orientation_offset)
        layout = config.leather.hands.get(hand)
        if capture is not None and layout is not None and all(capture.has_marker(m) for m in layout.markers):
            markers = {m: capture.marker_m(m) for m in layout.markers}
            R_leather, origin, leather_ok = surface_frames(markers, layout, config.leather.order, config.leather.min_markers)
            R_on_ours, _ = resample_rotations(capture.times - offset, R_leather, mine.t)
            p_on_ours, _ = resample_positions(capture.times - offset, origin, mine.t)
            inverse = transform.inverse()
            R_cam = inverse.apply_rotation(R_on_ours)
            p_cam = inverse.apply(p_on_ours) if config.leather.position == "marker" else mine.position
            valid_cam = np.isfinite(R_cam).all(axis=(1, 2)) & np.isfinite(p_cam).all(axis=1)
            disagreement, shown = _orientation(R_ours_world, R_on_ours, True)
            hand_series.leather_disagreement_deg = shown
            leather_entry = {"valid_fraction_truth": float(leather_ok.mean()) if len(leather_ok) else 0.0,
                             "valid_fraction_ours": float(valid_cam.mean()) if len(valid_cam) else 0.0,
                             "frame": f"{frame} (our trajectories' frame, through the inverse registration)",
                             "position": config.leather.position,
                             "disagreement_with_hand": disagreement}
            if write:
                name = f"trajectory_leather_{hand}.csv"
                leather_files[name] = (mine.t, p_cam, R_cam, valid_cam)
                leather_entry["csv"] = str(evaluation_dir / name)
            leather_results[hand] = leather_entry
        results[hand] = entry
        series[hand] = hand_series

    report: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "output": str(out_dir.resolve()),
        "truth": str(Path(truth_path).resolve()),
        "marker": marker,
        "truth_format": "vicon nexus csv" if capture is not None else "tum",
        "frame_of_ours": frame,
        "truth_rate_hz": capture.rate_hz if capture is not None else None,
        "clock": clock,
        "frame": frame,
        "hands": results,
        "leather": leather_results,
        "skipped_hands": skipped,
        "warnings": warnings,
        "problems": capture.problems if capture is not None else [],
        "settings": to_mapping(config),
    }
    report = _json_safe(report)
    if write:
        plots_folder = None
        if plots_dir is not False and (plots_dir is not None or config.plots):
            plots_folder = Path(plots_dir) if plots_dir not in (None, True) else evaluation_dir / "plots"
        _write_evaluation(evaluation_dir, plots_folder, report, leather_files,
                          lambda folder: _plots(folder, series, {h: tracks[h] for h in series}, offset),
                          force, out_dir, lambda folder: _write_tum_files(folder, our, tracks, offset))
    return report


def _write_tum_files(folder: Path, our: dict[str, Trajectory], tracks: dict[str, TruthTrack],
                     offset_s: float) -> list[Path]:
    """``ours_<hand>.tum`` (our trajectory, our frame and clock) and ``truth_<hand>.tum`` (the
    ground truth as evaluated: the marker or segment position, its frame, **our** clock:
    ``t_truth - offset``), so ``evo_ape tum truth_right.tum ours_right.tum -a`` pairs them by time."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for hand, track in tracks.items():
        mine = our[hand]
        written.append(export_tum(folder / f"ours_{hand}.tum", mine.t, mine.position, mine.quaternion,
                                  "our trajectory (trajectory_%s.csv): our frame and clock" % hand))
        quaternions = None if track.rotations is None else rotation_to_quaternion_wxyz(track.rotations)
        note = (f"ground truth {track.source}, orientation {track.orientation_source or 'none (identity written)'}; "
                f"ground-truth frame, times on our clock (t_truth - {offset_s:.6f} s)")
        written.append(export_tum(folder / f"truth_{hand}.tum", track.times - offset_s, track.positions, quaternions, note))
    return written


def _plots(folder: Path, series: dict, tracks: dict, offset: float) -> list[Path]:
    return write_plots(folder, series, tracks, offset)


def _write_evaluation(evaluation_dir: Path, plots_folder: Path | None, report: dict, leather_files: dict,
                      plot, force: bool, source: Path, tum=None) -> None:
    """metrics.json, table.md, the leather CSVs and the plots, each folder written as a whole.

    Through :class:`~handtraj.tensorpipe.output_guard.OutputFolder`: a file evaluate did not
    write (a user's ``positions_left.png`` in ``--plots D``) is never replaced, its own files only
    with ``force``, and a failure (disk full) leaves the folders as they were.
    """
    inside = plots_folder is not None and plots_folder.resolve().is_relative_to(evaluation_dir.resolve())
    guard = OutputFolder(evaluation_dir, "evaluate", force=force, source=source)
    plots_guard = OutputFolder(plots_folder, "evaluate", force=force, source=source) \
        if plots_folder is not None and not inside else None
    with guard.staged() as stage, (plots_guard.staged() if plots_guard else contextlib.nullcontext()) as plots_stage:
        for name, arrays in leather_files.items():
            write_rotation_trajectory_csv(stage / name, *arrays)
        if plots_folder is not None:
            target = stage / plots_folder.resolve().relative_to(evaluation_dir.resolve()) if inside else plots_stage
            report["plots"] = [str(plots_folder / p.relative_to(target)) for p in plot(target)]
        if tum is not None:  # TUM files for evo_ape, in evaluation/tum/
            report["tum"] = [str(evaluation_dir / "tum" / p.name) for p in tum(stage / "tum")]
        (stage / "metrics.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
        (stage / "table.md").write_text(format_table(report), encoding="utf-8")


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _rate(report: dict) -> str:
    rates = {e["thesis"].get("rate_hz") for e in report["hands"].values()}
    return ", ".join(f"{r:g} Hz" for r in rates if r) or "–"


def _cell(value: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "–" if value is None else f"{value / scale:.{digits}f}"


def format_table(report: dict) -> str:
    """Markdown table: thesis Table 7 rows first (same units and powers of ten), then the rest."""
    hands = list(report["hands"])
    h = report["hands"]
    lines = [f"# Evaluation of {report['output']} against {report['truth']}", "",
             f"Clock offset (truth = ours + offset): {report['clock']['offset_s']:.4f} s ({report['clock']['method']}); "
             f"frame: {report['frame']['method']}, scale {report['frame']['scale']:.4f}, "
             f"rotation {report['frame']['rotation_angle_deg']:.1f} deg.",
             f"Thesis Table 7 rows (eq. 5.1-5.3): numpy.gradient per sample on a {_rate(report)} grid (δt = one sample).", "",
             "| | " + " | ".join(f"{hand} hand" for hand in hands) + " |",
             "|---|" + "---:|" * len(hands)]

    def row(label: str, getter) -> None:
        lines.append(f"| {label} | " + " | ".join(getter(h[hand]) for hand in hands) + " |")

    for axis in "xyz":
        row(f"MSE {axis} (m/δt)² (×10⁻⁶), eq. 5.1", lambda e, a=axis: _cell(e["thesis"][f"mse_{a}"], 1e-6))
    row("**MSE** (m/δt) (×10⁻⁶), eq. 5.2", lambda e: _cell(e["thesis"]["mse"], 1e-6))
    row("**Maximum gradient** (m/δt) (×10⁻³)", lambda e: _cell(e["thesis"]["max_gradient"], 1e-3))
    row("**Normalised MSE** (×10⁻³), eq. 5.3", lambda e: _cell(e["thesis"]["normalised_mse"], 1e-3))
    row("Position RMSE after alignment (mm)", lambda e: _cell(e["position"]["rmse_mm"], digits=1))
    row("Position error p95 (mm)", lambda e: _cell(e["position"]["p95_mm"], digits=1))
    row("Orientation error mean, raw (deg)",
        lambda e: _cell(e["orientation"]["raw"]["mean_deg"], digits=1) if e["orientation"] else "–")
    row("Orientation error mean, constant offset removed (deg)",
        lambda e: _cell(e["orientation"].get("offset_removed", {}).get("mean_deg"), digits=1) if e["orientation"] else "–")
    row("DTW mean matched distance (mm)", lambda e: _cell(e["dtw"]["mean_mm"], digits=1))
    row("Coverage of ground-truth time (%)", lambda e: _cell(e["coverage"], 0.01, 1))
    row("Coverage within our recording (%)", lambda e: _cell(e["coverage_within_our_span"], 0.01, 1))
    row("Paired samples", lambda e: str(e["samples"]))
    for hand, entry in report.get("leather", {}).items():
        d = entry["disagreement_with_hand"]
        lines += ["", f"Leather-surface orientation ({hand} grasp): disagreement with the hand orientation "
                      f"mean {_cell(d['raw']['mean_deg'], digits=1)} deg raw, "
                      f"{_cell(d['offset_removed']['mean_deg'], digits=1)} deg after removing the constant offset."]
    for warning in report.get("warnings", []):
        lines += ["", f"**Warning:** {warning}"]
    if report.get("skipped_hands"):
        lines += ["", f"No ground truth for: {', '.join(report['skipped_hands'])}."]
    return "\n".join(lines) + "\n"


def format_thesis_table(reports: dict[str, dict]) -> str:
    """Several evaluations side by side in thesis Table 7's layout: one column per movement and
    hand (``{"Traction 1H": report, "PM 2H": report, ...}``), rows MSE (×10⁻⁶), maximum gradient
    (×10⁻³) and normalised MSE (×10⁻³), then the absolute errors the thesis could not report."""
    columns = [(name, hand, report["hands"][hand]) for name, report in reports.items() for hand in report["hands"]]
    lines = ["| Trajectory | " + " | ".join(f"{name} {hand[0]}hand" for name, hand, _ in columns) + " |",
             "|---|" + "---:|" * len(columns)]
    rows = [("**MSE** (m/δt) (×10⁻⁶)", lambda e: _cell(e["thesis"]["mse"], 1e-6)),
            ("**Maximum gradient** (m/δt) (×10⁻³)", lambda e: _cell(e["thesis"]["max_gradient"], 1e-3)),
            ("**Normalised MSE** (×10⁻³)", lambda e: _cell(e["thesis"]["normalised_mse"], 1e-3)),
            ("Position RMSE (mm)", lambda e: _cell(e["position"]["rmse_mm"], digits=1)),
            ("Position p95 (mm)", lambda e: _cell(e["position"]["p95_mm"], digits=1)),
            ("Coverage (%)", lambda e: _cell(e["coverage"], 0.01, 1))]
    for label, getter in rows:
        lines.append(f"| {label} | " + " | ".join(getter(entry) for _, _, entry in columns) + " |")
    return "\n".join(lines) + "\n"
