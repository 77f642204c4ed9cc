"""Settings of the simulator, validated from ``configs/simulate.yaml`` (one dataclass per part)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

from handtraj.tensorpipe.config import load_settings, require

#: the thesis' inspection movements (leather held between the hands, Figure 56)
GRASP_MOTIONS = ("traction", "periodic", "torsion")
#: fast movements of free hands (no leather): wrist flaps, grabs, claps, shakes (content to 3-5 Hz)
FREE_MOTIONS = ("flap", "grab", "clap", "shake")
MOTIONS = GRASP_MOTIONS + FREE_MOTIONS


@dataclass(frozen=True)
class SceneConfig:
    distance_m: float = 1.4
    lateral_offset_m: float = 0.0
    height_m: float = 0.02
    hand_separation_m: float = 0.36
    body_behind_grasp_m: float = 0.38
    wall_distance_m: float = 3.6
    sway_m: float = 0.012
    sway_period_s: float = 5.0

    def __post_init__(self) -> None:
        require(0.6 <= self.distance_m <= 4.0, f"scene.distance_m must be within 0.6..4.0 m, got {self.distance_m}")
        require(0.1 <= self.hand_separation_m <= 0.8, "scene.hand_separation_m must be within 0.1..0.8 m")
        require(self.body_behind_grasp_m > 0.15, "scene.body_behind_grasp_m must exceed 0.15 m (arms need room)")
        require(self.wall_distance_m > self.distance_m + self.body_behind_grasp_m + 0.3,
                 "scene.wall_distance_m must lie behind the person")
        require(self.sway_m >= 0 and self.sway_period_s > 0, "scene.sway_m >= 0 and sway_period_s > 0")


@dataclass(frozen=True)
class SimHandConfig:
    bone_scale: float = 1.0
    person_scale_sd: float = 0.07
    person_bone_sd: float = 0.12
    bone_ratio_limits: tuple[float, float] = (0.6, 1.5)
    mcp_flexion_deg: tuple[float, float, float, float] = (40.0, 45.0, 48.0, 52.0)
    pip_flexion_deg: tuple[float, float, float, float] = (14.0, 16.0, 18.0, 20.0)
    dip_flexion_deg: tuple[float, float, float, float] = (8.0, 9.0, 10.0, 12.0)
    flexion_variation_deg: float = 6.0
    metacarpal_splay_deg: tuple[float, float, float, float] = (12.0, 0.0, -11.0, -22.0)
    radius_proximal_m: float = 0.0095
    radius_middle_m: float = 0.0085
    radius_distal_m: float = 0.0078
    radius_thumb_m: tuple[float, float, float, float] = (0.016, 0.0105, 0.0095, 0.0085)
    radius_metacarpal_m: float = 0.0125
    radius_carpal_m: float = 0.019
    radius_forearm_m: float = 0.028
    radius_upper_arm_m: float = 0.045
    forearm_length_m: float = 0.26

    def __post_init__(self) -> None:
        require(0.6 <= self.bone_scale <= 1.5, f"hand.bone_scale must be within 0.6..1.5, got {self.bone_scale}")
        require(0 <= self.person_bone_sd <= 0.4, "hand.person_bone_sd must be within 0..0.4 (log-normal sd)")
        require(0 <= self.person_scale_sd <= 0.3, "hand.person_scale_sd must be within 0..0.3 (log-normal sd)")
        require(0.3 <= self.bone_ratio_limits[0] <= 1.0 <= self.bone_ratio_limits[1] <= 2.0,
                 "hand.bone_ratio_limits must be [low, high] with 0.3 <= low <= 1 <= high <= 2")
        require(self.metacarpal_splay_deg[1] == 0.0, "hand.metacarpal_splay_deg: the middle finger defines the hand axis (0)")
        radii = (self.radius_proximal_m, self.radius_middle_m, self.radius_distal_m, self.radius_metacarpal_m,
                 self.radius_carpal_m, self.radius_forearm_m, self.radius_upper_arm_m, *self.radius_thumb_m)
        require(all(0.003 <= r <= 0.08 for r in radii), "hand radii must be within 3..80 mm")


@dataclass(frozen=True)
class LeatherConfig:
    width_m: float = 0.42
    height_m: float = 0.30
    thickness_m: float = 0.002
    top_margin_m: float = 0.10
    side_margin_m: float = 0.04
    marker_rows: int = 2
    marker_columns: int = 5

    def __post_init__(self) -> None:
        require(0.1 <= self.width_m <= 1.0 and 0.05 <= self.height_m <= 1.0, "leather size must be 0.1..1 m x 0.05..1 m")
        require(0 < self.thickness_m < 0.01, "leather.thickness_m must be within 0..10 mm")
        require(self.marker_rows >= 1 and self.marker_columns >= 1, "leather markers need >= 1 row and column")


@dataclass(frozen=True)
class MotionConfig:
    traction_amplitude_m: float = 0.05
    traction_period_s: float = 3.5
    periodic_amplitude_m: float = 0.08
    periodic_depth_amplitude_m: float = 0.04
    periodic_period_s: float = 2.6
    torsion_amplitude_deg: float = 40.0
    torsion_period_s: float = 4.0

    def __post_init__(self) -> None:
        require(min(self.traction_period_s, self.periodic_period_s, self.torsion_period_s) > 0.2,
                 "motion periods must exceed 0.2 s")
        require(0 <= self.torsion_amplitude_deg <= 120, "torsion_amplitude_deg must be within 0..120")


@dataclass(frozen=True)
class CameraSimConfig:
    calibration: Optional[str] = None


@dataclass(frozen=True)
class TimingConfig:
    device_rate_hz: float = 30.0
    jitter_s: float = 0.0015
    store_time_mean_s: float = 0.058
    store_time_sd_s: float = 0.018
    stall_probability: float = 0.01
    stall_s: tuple[float, float] = (0.15, 0.6)

    def __post_init__(self) -> None:
        require(1 <= self.device_rate_hz <= 120, "timing.device_rate_hz must be within 1..120")
        require(self.store_time_mean_s >= 0 and self.store_time_sd_s >= 0, "store times must be >= 0")
        require(0 <= self.stall_probability <= 1, "timing.stall_probability must be within 0..1")
        require(0 <= self.stall_s[0] <= self.stall_s[1], "timing.stall_s must be [low, high]")
        require(0 <= self.jitter_s < 0.5 / self.device_rate_hz, "timing.jitter_s must be below half a frame")


@dataclass(frozen=True)
class DepthSimConfig:
    noise_at_1m_m: float = 0.0012
    grazing_min_cos: float = 0.12
    invalid_fraction: float = 0.004
    flying_pixel_probability: float = 0.7
    edge_invalid_probability: float = 0.15
    edge_threshold_m: float = 0.03
    skin_bias_m: float = 0.002
    min_m: float = 0.5
    max_m: float = 4.5

    def __post_init__(self) -> None:
        require(self.noise_at_1m_m >= 0, "depth.noise_at_1m_m must be >= 0")
        require(0 <= self.grazing_min_cos < 1, "depth.grazing_min_cos must be within 0..1")
        require(0 <= self.invalid_fraction < 1 and 0 <= self.flying_pixel_probability <= 1, "depth probabilities must be within 0..1")
        require(0 <= self.edge_invalid_probability <= 1 - self.flying_pixel_probability,
                 "depth.edge_invalid_probability must be within 0..1 - flying_pixel_probability")
        require(self.flying_pixel_probability + self.edge_invalid_probability <= 1 - self.invalid_fraction,
                 "depth: flying + edge_invalid + invalid_fraction must not exceed 1 (one uniform draw decides them)")
        require(0 < self.min_m < self.max_m, "depth range must satisfy 0 < min_m < max_m")


@dataclass(frozen=True)
class DetectorSimConfig:
    pixel_sigma_px: float = 1.6
    correlated_sigma_px: float = 1.4
    correlation: float = 0.85
    finger_sigma_px: float = 1.8
    finger_correlation: float = 0.93
    finger_across_ratio: float = 0.5
    finger_swap: float = 0.004
    occluded_sigma_factor: float = 2.2
    drop_visible: float = 0.02
    drop_occluded: float = 0.12
    hand_drop: float = 0.03
    swap: float = 0.01
    outlier: float = 0.01
    outlier_px: tuple[float, float] = (8.0, 40.0)

    def __post_init__(self) -> None:
        require(self.pixel_sigma_px >= 0 and self.correlated_sigma_px >= 0, "detector sigmas must be >= 0")
        require(0 <= self.correlation < 1, "detector.correlation must be within 0..1")
        require(self.finger_sigma_px >= 0, "detector.finger_sigma_px must be >= 0")
        require(0 <= self.finger_correlation < 1, "detector.finger_correlation must be within 0..1")
        require(0 <= self.finger_across_ratio <= 1, "detector.finger_across_ratio must be within 0..1")
        for name in ("finger_swap", "drop_visible", "drop_occluded", "hand_drop", "swap", "outlier"):
            require(0 <= getattr(self, name) <= 1, f"detector.{name} must be a probability")
        require(0 <= self.outlier_px[0] <= self.outlier_px[1], "detector.outlier_px must be [low, high]")


@dataclass(frozen=True)
class ViconSimConfig:
    rate_hz: float = 60.0
    clock_offset_s: float = 1.737
    lead_s: float = 0.8
    noise_m: float = 0.0004
    gap_probability: float = 0.002
    marker_radius_m: float = 0.007
    camera_position_m: tuple[float, float, float] = (0.32, 2.75, 1.22)
    camera_look_at_m: tuple[float, float, float] = (0.02, 1.0, 1.08)

    def __post_init__(self) -> None:
        require(1 <= self.rate_hz <= 1000, "vicon.rate_hz must be within 1..1000")
        require(self.lead_s >= 0 and self.noise_m >= 0, "vicon.lead_s and noise_m must be >= 0")
        require(0 <= self.gap_probability < 1, "vicon.gap_probability must be within 0..1")
        require(any(abs(a - b) > 1e-6 for a, b in zip(self.camera_position_m, self.camera_look_at_m)),
                 "vicon.camera_look_at_m must differ from camera_position_m")


@dataclass(frozen=True)
class LeapConfig:
    """Where a Leap Motion recording's hand is placed in front of the simulated Kinect (``--leap``)."""

    distance_m: float = 1.2
    elevation_deg: float = 35.0
    azimuth_deg: float = 0.0
    start_s: float = 0.0
    duration_s: Optional[float] = None
    #: each frame a pose from a pseudo-random time of the recording (its poses as a set of single
    #: annotated poses, with no motion between frames), not the recording's motion
    shuffle: bool = False

    def __post_init__(self) -> None:
        require(self.start_s >= 0, "leap.start_s must be >= 0")
        require(self.duration_s is None or self.duration_s >= 0.2, "leap.duration_s must be null or >= 0.2 s")
        require(0.5 <= self.distance_m <= 4.0, f"leap.distance_m must be within 0.5..4.0 m, got {self.distance_m}")
        require(-80.0 <= self.elevation_deg <= 80.0, "leap.elevation_deg must be within -80..80")
        require(-180.0 <= self.azimuth_deg <= 180.0, "leap.azimuth_deg must be within -180..180")


@dataclass(frozen=True)
class SimulationConfig:
    """Everything ``tensorpipe simulate`` uses; defaults in ``configs/simulate.yaml``."""

    motion: str = "periodic"
    hands: int = 2
    duration_s: float = 15.0
    seed: int = 0
    scene: SceneConfig = field(default_factory=SceneConfig)
    hand: SimHandConfig = field(default_factory=SimHandConfig)
    leather: LeatherConfig = field(default_factory=LeatherConfig)
    motions: MotionConfig = field(default_factory=MotionConfig)
    camera: CameraSimConfig = field(default_factory=CameraSimConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    depth: DepthSimConfig = field(default_factory=DepthSimConfig)
    detector: DetectorSimConfig = field(default_factory=DetectorSimConfig)
    vicon: ViconSimConfig = field(default_factory=ViconSimConfig)
    leap: LeapConfig = field(default_factory=LeapConfig)

    def __post_init__(self) -> None:
        require(self.motion in MOTIONS, f"motion must be one of {MOTIONS}, got {self.motion!r}")
        require(self.hands in (1, 2), f"hands must be 1 or 2, got {self.hands}")
        require(0.2 <= self.duration_s <= 3600, f"duration_s must be within 0.2..3600 s, got {self.duration_s}")
        require(self.seed >= 0, "seed must be >= 0")


#: named noise levels: overrides of ``configs/simulate.yaml`` (``nominal`` = the file itself).
#: ``low`` / ``high`` are the levels of scripts/bench_accuracy.py's table; ``independent`` is
#: the nominal level without the finger-correlated errors (every keypoint's error on its own).
NOISE_LEVELS: dict[str, dict] = {
    "low": {"detector": {"pixel_sigma_px": 0.8, "correlated_sigma_px": 0.6, "finger_sigma_px": 0.8, "outlier": 0.003,
                         "swap": 0.0, "finger_swap": 0.001, "drop_visible": 0.01, "drop_occluded": 0.05, "hand_drop": 0.01},
            "depth": {"noise_at_1m_m": 0.0006, "flying_pixel_probability": 0.5}},
    "nominal": {},
    "high": {"detector": {"pixel_sigma_px": 3.0, "correlated_sigma_px": 2.5, "finger_sigma_px": 3.0, "outlier": 0.03,
                          "swap": 0.03, "finger_swap": 0.01, "drop_visible": 0.05, "drop_occluded": 0.25, "hand_drop": 0.06},
             "depth": {"noise_at_1m_m": 0.0025, "flying_pixel_probability": 0.8, "edge_invalid_probability": 0.15,
                       "invalid_fraction": 0.02}},
    "independent": {"detector": {"finger_sigma_px": 0.0, "finger_swap": 0.0}},
}


def merge_overrides(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict:
    """Nested dict ``base`` with ``extra`` laid over it (``extra`` wins)."""
    out = dict(base)
    for key, value in extra.items():
        out[key] = merge_overrides(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), Mapping) else value
    return out


def load_simulation_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> SimulationConfig:
    """Bundled ``simulate.yaml``, then a user file, then explicit overrides (CLI flags)."""
    return load_settings(SimulationConfig, "simulate.yaml", path, overrides, where="simulate")
