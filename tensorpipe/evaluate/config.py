"""Settings of `tensorpipe evaluate` (defaults in ``configs/evaluate.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from handtraj.tensorpipe.config import load_settings, require

from .leather import LeatherLayout


@dataclass(frozen=True)
class ClockConfig:
    """Time-offset estimation (rigid registration of positions, or speed cross-correlation)."""

    method: str = "registration"  #: "registration" (score every offset by a rigid fit) or "speed"
    rate_hz: float = 60.0  #: candidate spacing 1 / rate_hz; speeds compared on this grid (Vicon rate)
    max_offset_s: float = 10.0  #: search range around lining up the two recordings' starts
    min_overlap: float = 0.5  #: fraction of the shorter profile (ours, registration) a lag must overlap
    keep_fraction: float = 0.8  #: registration: trimmed fit on this fraction of the pairs
    max_samples: int = 400  #: registration: our samples per hand scored at every candidate
    registration_margin: float = 0.05  #: warn when another offset's residual is within this fraction
    candidate_separation_s: float = 0.5  #: registration minima closer than this are one candidate
    interval_tolerance: float = 0.02  #: registration: report the offsets scoring within this of the best
    max_interval_s: float = 0.5  #: ... and warn when that interval is wider (the offset is poorly pinned)
    max_best_to_median: float = 0.5  #: registration: warn when the best offset's residual is not below this fraction of the median offset's
    lever: bool = True  #: registration: model the marker as a point on the hand a constant lever from ours
    lever_prior_m: float = 0.03  #: registration: prior SD of each lever component (marker on the skin)
    refine_step_s: float | None = 0.002  #: registration: sub-sample refinement spacing (null: parabola only)
    smoothing_s: float = 0.1  #: moving average over the speeds (marker jitter, differentiated)
    refine: bool = True  #: speed: refine the lag by minimising the registered RMSE
    refine_window_s: float = 0.1
    ranks: bool = True  #: correlate speed ranks (Spearman): outlier jumps in ours cannot dominate
    ambiguity_margin: float = 0.1  #: warn when another peak scores within this of the best
    min_correlation: float = 0.8  #: warn when the best speed correlation is below this

    def __post_init__(self) -> None:
        require(self.method in ("registration", "speed"), f"clock.method must be 'registration' or 'speed', got {self.method!r}")
        require(0.5 <= self.keep_fraction <= 1, "clock.keep_fraction must be within [0.5, 1]")
        require(self.max_samples >= 10, "clock.max_samples must be >= 10")
        require(self.candidate_separation_s > 0, "clock.candidate_separation_s must be positive")
        require(self.interval_tolerance >= 0 and self.max_interval_s > 0,
                "clock.interval_tolerance must be >= 0 and clock.max_interval_s positive")
        require(self.rate_hz > 0 and self.max_offset_s > 0, "clock.rate_hz and clock.max_offset_s must be positive")
        require(0 < self.min_overlap <= 1, "clock.min_overlap must be within (0, 1]")
        require(self.refine_window_s > 0, "clock.refine_window_s must be positive")
        require(self.lever_prior_m > 0, "clock.lever_prior_m must be positive")
        require(self.refine_step_s is None or 0 < self.refine_step_s < 1 / self.rate_hz,
                "clock.refine_step_s must be null or positive and below the candidate spacing 1 / rate_hz")
        require(self.smoothing_s >= 0, "clock.smoothing_s must be >= 0")


@dataclass(frozen=True)
class RegistrationConfig:
    """Camera -> ground-truth registration (Umeyama refitted on inliers)."""

    robust: bool = True  #: refit on inliers so gross errors of ours cannot tilt the frame
    inlier_factor: float = 3.0  #: inlier: residual <= factor x median residual ...
    min_threshold_m: float = 0.01  #: ... but never below this

    def __post_init__(self) -> None:
        require(self.inlier_factor >= 1, "registration.inlier_factor must be >= 1")
        require(self.min_threshold_m > 0, "registration.min_threshold_m must be positive")


@dataclass(frozen=True)
class DtwConfig:
    """Timing-free shape similarity."""

    max_samples: int = 1500  #: longer sequences are decimated to this many samples
    window_s: float = 3.0  #: Sakoe-Chiba band (seconds of warping allowed)

    def __post_init__(self) -> None:
        require(self.max_samples >= 10, "dtw.max_samples must be >= 10")
        require(self.window_s > 0, "dtw.window_s must be positive")


@dataclass(frozen=True)
class EvaluateConfig:
    """Ground-truth comparison.

    Attributes:
        markers: hand -> Vicon marker for its position (thesis 5.2: LFIN / RFIN).
        segments: hand -> Nexus segment names tried in order for ground-truth orientation.
        hand_frame_markers: hand -> ``[origin, z target, plane point]`` markers on the back of the
            hand (Plug-in Gait: wrist bar B, finger, wrist bar A), the frame built like the
            keypoint frames (kernels.orientation.frames_from_keypoints), used when no segment exists.
        remove_orientation_offset: also report orientation errors after removing the constant
            rotation between our hand frame and the ground truth's (different definitions).
        estimate_scale: Umeyama scale (a finding about depth calibration) instead of rigid.
        plots: write PNG plots by default.
        thesis_rate_hz: the per-sample gradients of eq. 5.1 ("m/δt") depend on the sample rate; they
            are taken on a uniform grid at this rate (60 Hz: the Vicon rate, at which the thesis'
            Table 7 maximum gradients of 1.8-6 mm per sample match hand speeds of 0.1-0.36 m/s).
            None: on our own output samples.
    """

    markers: dict[str, str] = field(default_factory=lambda: {"left": "LFIN", "right": "RFIN"})
    segments: dict[str, list[str]] = field(default_factory=lambda: {"left": ["LHand", "LHND"], "right": ["RHand", "RHND"]})
    hand_frame_markers: dict[str, list[str]] = field(
        default_factory=lambda: {"left": ["LWRB", "LFIN", "LWRA"], "right": ["RWRB", "RFIN", "RWRA"]})
    remove_orientation_offset: bool = True
    estimate_scale: bool = False
    plots: bool = True
    thesis_rate_hz: float | None = 60.0
    clock: ClockConfig = field(default_factory=ClockConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    dtw: DtwConfig = field(default_factory=DtwConfig)
    leather: LeatherLayout = field(default_factory=LeatherLayout)

    def __post_init__(self) -> None:
        for name in ("markers", "segments", "hand_frame_markers"):
            unknown = set(getattr(self, name)) - {"left", "right"}
            require(not unknown, f"{name}: keys must be 'left'/'right', got {sorted(unknown)}")
        require(self.thesis_rate_hz is None or self.thesis_rate_hz > 0, "thesis_rate_hz must be positive or null")
        for hand, triple in self.hand_frame_markers.items():
            require(len(triple) == 3 and len(set(triple)) == 3, f"hand_frame_markers.{hand}: need 3 different markers, got {triple}")


def load_evaluate_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> EvaluateConfig:
    """Bundled ``evaluate.yaml``, then ``path`` (YAML), then ``overrides`` laid over it."""
    return load_settings(EvaluateConfig, "evaluate.yaml", path, overrides)
