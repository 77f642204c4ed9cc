"""Typed configuration: YAML files validated into frozen dataclasses.

One mechanism for every stage: a stage declares its settings as a dataclass (validation in
``__post_init__``), its defaults live in a YAML file under ``configs/``, and :func:`from_mapping`
turns a parsed mapping into the dataclass, refusing unknown keys and wrong types with the dotted
path of the offending key. The processing settings (:class:`ProcessingConfig`) are the main ones;
other stages (simulator, evaluation, robot) declare theirs next to their code with the same loader.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import yaml

from handtraj.kernels.hand_model import FINGER_NAMES


class ConfigError(ValueError):
    """A configuration file or value that cannot be used; the message names the key and the file."""


# ---------------------------------------------------------------------------- generic loader
def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: unexpected value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping of settings, got {value!r}")
        return from_mapping(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        converted = [_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(converted) if origin is tuple else converted
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        key_tp, val_tp = args if args else (Any, Any)
        return {_convert(k, key_tp, where): _convert(v, val_tp, f"{where}.{k}") for k, v in value.items()}
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: must be one of {list(args)}, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            number = float(value)
        except OverflowError:  # a 400-digit integer
            number = math.inf
        if not math.isfinite(number):  # .inf / .nan pass every "> 0" check after them
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return number
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected text, got {value!r}")
        return value
    raise ConfigError(f"{where}: cannot read a value of type {_type_name(tp)}")


def from_mapping(cls: type, data: Mapping[str, Any], where: str = "config") -> Any:
    """Build dataclass ``cls`` from ``data``; keys not given keep the dataclass defaults.

    Raises:
        ConfigError: unknown key, wrong type or a value the dataclass' validation refuses; the
            message starts with the dotted path of the key (``config.filter.cutoff_hz: ...``).
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(map(repr, set(data) - names)) if any(not isinstance(k, str) for k in data) else sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known keys are {sorted(names)}")
    kwargs = {key: _convert(value, hints[key], f"{where}.{key}") for key, value in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def to_mapping(obj: Any) -> Any:
    """A dataclass tree as plain dicts/lists (for metadata.json and YAML dumps)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_mapping(v) for k, v in obj.items()}
    return obj


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """``override`` laid over ``base``; nested mappings merge, everything else replaces."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Parse a YAML mapping, with errors that name the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid YAML: nested too deeply") from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of settings at the top level")
    return dict(data)


def bundled_config(name: str) -> dict[str, Any]:
    """A YAML file shipped in ``configs/`` (e.g. ``"default.yaml"``, ``"presets/thesis_grasp.yaml"``)."""
    ref = resources.files("handtraj.configs").joinpath(name)
    with resources.as_file(ref) as path:
        return read_yaml(path)


def bundled_preset_names() -> list[str]:
    folder = resources.files("handtraj.configs").joinpath("presets")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_settings(
    cls: type,
    bundled_name: str,
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    *,
    layers: list[Mapping[str, Any]] | tuple = (),
    where: str | None = None,
) -> Any:
    """A stage's settings: the bundled ``configs/<bundled_name>``, then ``layers`` (e.g. a preset),
    then the user file at ``path``, then ``overrides`` (CLI flags), validated into ``cls``.

    Error messages start with the user file's path when one was given, else with ``where``
    (default: the bundled file's name).
    """
    data = bundled_config(bundled_name)
    for layer in layers:
        data = deep_merge(data, layer)
    if path is not None:
        data = deep_merge(data, read_yaml(path))
    if overrides:
        data = deep_merge(data, overrides)
    return from_mapping(cls, data, str(path) if path is not None else (where or bundled_name))


# ---------------------------------------------------------------------------- processing settings
def require(condition: bool, message: str) -> None:
    """Validation inside a settings dataclass' ``__post_init__``.

    Raises a plain ``ValueError``; :func:`from_mapping` prefixes it with the dotted path of the
    section, so every stage's settings report errors the same way.
    """
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True)
class DepthConfig:
    """Depth sampling at keypoints (kernels.depth)."""

    min_m: float = 0.5  #: Kinect v2 operating range (thesis Table 5)
    max_m: float = 4.5
    window_px: int = 7  #: square window around each keypoint, odd
    surface_tolerance_m: float = 0.02  #: depths within this of the nearest cluster count as one surface
    min_surface_pixels: int = 3  #: a surface cluster needs this many pixels to be trusted
    surface_offset_wrist_m: float = 0.02  #: skin to joint centre along the ray (~2 cm at a wrist)
    surface_offset_finger_m: float = 0.009  #: finger radius (adult fingers: 8-10 mm)
    #: MCP knuckles 5/9/13/17 lie mid-way through the palm: half the hand thickness at the
    #: metacarpal heads (about 27-30 mm in adult anthropometric surveys, e.g. ANSUR "hand
    #: thickness at metacarpale III"), whichever side faces the camera
    surface_offset_mcp_m: float = 0.014
    #: the keypoint's own surface is sampled in this centre window first (odd, <= window_px); the
    #: full window only where it has no surface (the pixel missed the hand). 0 = full window only
    core_window_px: int = 3
    #: ... unless its surface lies more than this behind the full window's nearest one: then the
    #: pixel missed the hand and sees the background (a hand is 3-5 cm thick, the body or what it
    #: holds lies further behind; another finger or the palm under a knuckle lies within it)
    core_max_behind_m: float = 0.05

    def __post_init__(self) -> None:
        require(0 < self.min_m < self.max_m, f"depth range must satisfy 0 < min_m < max_m, got {self.min_m}..{self.max_m}")
        require(self.window_px >= 1 and self.window_px % 2 == 1, f"window_px must be odd and >= 1, got {self.window_px}")
        require(self.surface_tolerance_m > 0, "surface_tolerance_m must be positive")
        require(self.min_surface_pixels >= 1, "min_surface_pixels must be >= 1")
        require(self.surface_offset_wrist_m >= 0 and self.surface_offset_finger_m >= 0 and self.surface_offset_mcp_m >= 0,
                "surface offsets must be >= 0")
        require(self.core_max_behind_m > 0, "core_max_behind_m must be positive metres")
        require(self.core_window_px == 0 or (self.core_window_px % 2 == 1 and self.core_window_px <= self.window_px),
                f"core_window_px must be 0 or odd and <= window_px, got {self.core_window_px}")


@dataclass(frozen=True)
class HandConfig:
    """Hand model: bone lengths (metres) per finger, from the wrist outwards, and joint ranges.

    ``bone_lengths_m[finger]`` lists the 4 bones of the finger chain: wrist->first joint,
    then the three segments to the tip. ``joint_limits_deg`` gives, for the angle at the
    2nd, 3rd and 4th joint of the chain (thesis eq. 4.7, the unsigned angle between consecutive
    links), the allowed ``[low, high]`` range in degrees, per finger.
    """

    source: str = ""
    bone_lengths_m: dict[str, list[float]] = field(default_factory=dict)
    joint_limits_deg: dict[str, list[list[float]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for finger in self.bone_lengths_m:
            require(finger in FINGER_NAMES, f"bone_lengths_m: unknown finger {finger!r}; fingers are {FINGER_NAMES}")
        for finger in FINGER_NAMES:
            lengths = self.bone_lengths_m.get(finger)
            require(lengths is not None and len(lengths) == 4, f"bone_lengths_m.{finger} needs 4 lengths in metres, got {lengths!r}")
            require(all(math.isfinite(l) and 0.002 < l < 0.25 for l in lengths),
                     f"bone_lengths_m.{finger}: lengths must be between 2 mm and 250 mm (metres!), got {lengths}")
        for finger, limits in self.joint_limits_deg.items():
            require(finger in FINGER_NAMES, f"joint_limits_deg: unknown finger {finger!r}")
            require(len(limits) == 3 and all(len(p) == 2 and p[0] <= p[1] for p in limits),
                     f"joint_limits_deg.{finger} needs 3 [low, high] pairs, got {limits!r}")
        for finger in FINGER_NAMES:
            require(finger in self.joint_limits_deg, f"joint_limits_deg.{finger} is missing")


#: ``lifting.method`` names (also ``tensorpipe process --lifting``) -> the ``kernels.itp`` mode they use
LIFTING_METHODS = {"fit": None, "itp": "exact", "itp-sweep": "sweep", "naive": "naive"}


@dataclass(frozen=True)
class LiftingConfig:
    """Which estimator lifts the 2D keypoints to 3D."""

    #: fit: the hand model fitted to all frames (kernels/handfit.py); itp: the thesis' ITP with the
    #: exact constraint solve; itp-sweep: the thesis' 5 mm sweep; naive: the depth under every keypoint
    method: str = "fit"

    def __post_init__(self) -> None:
        require(self.method in LIFTING_METHODS,
                f"lifting.method must be one of {', '.join(LIFTING_METHODS)}, got {self.method!r}")


#: the fit's solvers at fixed lengths (``kernels.handfit.SOLVERS``; named here so that loading a
#: configuration does not import torch)
FIT_SOLVERS = ("lbfgs", "batched")


@dataclass(frozen=True)
class FitConfig:
    """Noise scales and solver of the hand-model fit (``kernels.handfit``), physical units."""

    #: 2D keypoint noise, pixels of the image the keypoints refer to (hand detectors: 1-3 px at 512x424)
    pixel_sigma_px: float = 2.0
    #: depth noise of a surface that is the joint's own: ToF noise (1-2 mm at 1 m) plus the skin to
    #: centre offset's spread over joints and people (finger radius 7-11 mm, knuckles more)
    depth_sigma_m: float = 0.01
    #: a joint centre's systematic depth error for one person, which no number of frames averages
    #: out: the skin-to-centre offsets are a model (finger radius 7-11 mm, knuckles more) and a
    #: detector places joints off their centres in its own way; it limits how far the bone lengths
    #: follow the data (short bones most)
    offset_sigma_m: float = 0.01
    #: a measured surface this many depth sigmas in front of the joint is an occluder (it only says
    #: the joint lies behind it)
    occluder_sigmas: float = 2.0
    #: ... this many behind the joint is the background past a thin finger (a missed pixel)
    background_sigmas: float = 5.0
    #: joint centres are not exactly where detectors put them: slack of a bone's length, metres
    bone_sigma_m: float = 0.004
    #: per-bone freedom around the table times one scale, log units (real hands: 0.69-1.38 x the table)
    length_log_sigma: float = 0.15
    #: freedom of a person's overall hand size, log units (adult hand lengths 0.16-0.22 m)
    scale_log_sigma: float = 0.15
    #: softness of the joint-angle limits (hand.joint_limits_deg), degrees
    angle_sigma_deg: float = 5.0
    #: fingers flex towards the palm; bends the other way beyond this are penalised (MCP joints
    #: hyperextend 20-30 deg passively, PIP a few, DIP 10-20 when pressing)
    hyperextension_deg: float = 20.0
    #: floor of the joints' Cauchy acceleration prior's scale; per hand the scale is the motion's
    #: RMS acceleration read off the detections (a 5 Hz flap of 3 cm reaches (2 pi 5)^2 0.03 = 30 m/s^2)
    acceleration_sigma_m_s2: float = 5.0
    #: spread of the middle and ring knuckles about the plane of the wrist and the outer knuckles
    #: (the transverse metacarpal arch: a few mm; 0 = no palm flatness prior)
    palm_flatness_m: float = 0.006
    #: a hand is fitted in a frame with at least this many 2D keypoints ...
    min_keypoints: int = 5
    #: ... and this many measured depths among them (the hand's distance)
    min_depths: int = 2
    #: L-BFGS iterations of the final solve; the calibration solve (lengths free) runs half as many.
    #: The motion prior couples the frames, and those slow temporal modes need about this many
    iterations: int = 80
    #: the solver of the solves at fixed lengths: lbfgs (torch.optim.LBFGS, one strong-Wolfe line
    #: search over every hand) | batched (kernels.lbfgs: each hand its own history and step, one
    #: evaluation per iteration)
    solver: str = "lbfgs"
    #: calibrate each hand a second time from its wrist behind the knuckles (a hand pointing at the
    #: camera hides its wrist behind its fingers, whose surface the wrist would otherwise start and
    #: stay on) and keep, per hand, the start whose fit has the lower energy
    far_wrist_start: bool = True
    #: rounds of the lengths' refinement (a fit at frozen lengths, then the moments of the joints it
    #: places on their own surfaces; 0 = the first fit's moments), stopping once no edge changes
    #: by more than length_tolerance_log
    length_iterations: int = 1
    length_tolerance_log: float = 0.01
    #: frames solved at once (memory); longer sessions in chunks overlapping by chunk_overlap
    chunk_frames: int = 1024
    chunk_overlap: int = 16

    def __post_init__(self) -> None:
        for name in ("pixel_sigma_px", "depth_sigma_m", "offset_sigma_m", "bone_sigma_m", "length_log_sigma", "scale_log_sigma",
                     "angle_sigma_deg", "hyperextension_deg", "acceleration_sigma_m_s2", "occluder_sigmas",
                     "background_sigmas"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, f"fit.{name} must be a positive number, got {value!r}")
        require(math.isfinite(self.palm_flatness_m) and self.palm_flatness_m >= 0,
                f"fit.palm_flatness_m must be 0 (off) or a positive number, got {self.palm_flatness_m!r}")
        require(1 <= self.min_keypoints <= 21, "fit.min_keypoints must be within 1..21")
        require(1 <= self.min_depths <= 21, "fit.min_depths must be within 1..21")
        require(0 <= self.iterations <= 10000, "fit.iterations must be within 0..10000")
        require(self.solver in FIT_SOLVERS, f"fit.solver must be lbfgs or batched, got {self.solver!r}")
        require(0 <= self.length_iterations <= 100, "fit.length_iterations must be within 0..100")
        require(math.isfinite(self.length_tolerance_log) and self.length_tolerance_log >= 0,
                f"fit.length_tolerance_log must be 0 or a positive number, got {self.length_tolerance_log!r}")
        require(16 <= self.chunk_frames <= 1_000_000, "fit.chunk_frames must be within 16..1000000")
        require(0 <= self.chunk_overlap < self.chunk_frames // 2, "fit.chunk_overlap must be below chunk_frames / 2")


@dataclass(frozen=True)
class ItpConfig:
    """Iterative pose estimation (thesis 4.3.1) and its fallbacks."""

    sweep_step_m: float = 0.005  #: thesis: 5 mm candidate spacing
    angle_margin_deg: float = 5.0  #: tolerance added to both ends of every joint range
    min_confidence: float = 0.1  #: keypoints below this detector confidence are treated as missing
    depth_agreement_m: float = 0.015  #: measured depth this close to a constrained root is evidence for it
    estimate_bone_lengths: bool = True  #: measure the person's bones from trustworthy frames
    #: scaled_prior: the configured bones times one per-person factor (the median ratio of the
    #: measured long bones, >= 40 mm, to the model: robust to the bone-by-bone bias of surface
    #: depths and to the noise bias of short bones);
    #: per_bone: every bone's own robust median (trust the depths bone by bone)
    bone_length_model: str = "scaled_prior"
    #: 2D gaps of a keypoint are filled by linear interpolation in time when the detections around
    #: them are at most this far apart, before depth sampling (detectors drop single joints for a
    #: frame or two: 2 frames at 15 Hz). A chord of a smooth motion of amplitude a and angular rate
    #: w over dt deviates from it by at most a w^2 dt^2 / 8: an inspection swing (a = 8 cm, period
    #: 2.6 s) gives 4 mm at 0.25 s, about a pixel at 1.4 m. 0 = no filling
    gap_fill_max_s: float = 0.25
    #: filled keypoints get this fraction of the lower neighbouring confidence (they stay marked)
    gap_fill_confidence_scale: float = 0.5

    def __post_init__(self) -> None:
        require(0 < self.sweep_step_m <= 0.05, f"sweep_step_m must be in (0, 0.05] metres, got {self.sweep_step_m}")
        require(0 <= self.angle_margin_deg <= 45, "angle_margin_deg must be within 0..45")
        require(0 <= self.min_confidence <= 1, "min_confidence must be within 0..1")
        require(self.depth_agreement_m > 0, "depth_agreement_m must be positive")
        require(self.bone_length_model in ("scaled_prior", "per_bone"),
                f"bone_length_model must be scaled_prior or per_bone, got {self.bone_length_model!r}")
        require(0 <= self.gap_fill_max_s <= 2, "gap_fill_max_s must be within 0..2 seconds")
        require(0 < self.gap_fill_confidence_scale <= 1, "gap_fill_confidence_scale must be in (0, 1]")


@dataclass(frozen=True)
class TrajectoryConfig:
    """Which keypoints give each hand's position and orientation (thesis 4.3)."""

    position_keypoint: int = 5
    #: (origin, z-axis target, plane point): z = v(o, b), x = v(o, c) x v(o, b), y = z x x
    orientation_keypoints: tuple[int, int, int] = (0, 9, 12)
    #: a frame whose orientation disagrees with most of its neighbours within this window (seconds)
    #: is dropped before resampling: a flipped frame (a wrong keypoint makes the frame turn by
    #: 150-180 deg for one frame) would otherwise be filtered into a fast swing. 0 = off
    orientation_outlier_window_s: float = 0.3
    #: ... two frames dt apart disagree when they differ by more than
    #: orientation_noise_deg + max_turn_rate_deg_s * dt: the fastest plausible hand turn (a brisk
    #: wrist rotation, generous for an inspection) ...
    max_turn_rate_deg_s: float = 360.0
    #: ... and the largest difference of two good per-frame estimates of one orientation (their
    #: errors are ~15-25 deg each, docs/benchmarks.md)
    orientation_noise_deg: float = 60.0
    #: palm = weighted Kabsch fit of the person's palm template (kernels/palm.py) | triple = the
    #: frame of orientation_keypoints (thesis eq. 4.1-4.5)
    orientation_method: str = "palm"
    #: keypoint = position_keypoint | palm_centre = centre of the fitted palm (wrist and finger MCPs)
    position: str = "keypoint"

    def __post_init__(self) -> None:
        require(0 <= self.position_keypoint < 21, f"position_keypoint must be 0..20, got {self.position_keypoint}")
        require(self.orientation_method in ("palm", "triple"),
                f"trajectory.orientation_method must be palm or triple, got {self.orientation_method!r}")
        require(self.position in ("keypoint", "palm_centre"),
                f"trajectory.position must be keypoint or palm_centre, got {self.position!r}")
        require(len(set(self.orientation_keypoints)) == 3 and all(0 <= k < 21 for k in self.orientation_keypoints),
                 f"orientation_keypoints must be 3 different keypoints 0..20, got {self.orientation_keypoints}")
        require(0 <= self.orientation_outlier_window_s <= 5, "orientation_outlier_window_s must be within 0..5 seconds")
        require(self.max_turn_rate_deg_s > 0, "max_turn_rate_deg_s must be positive")
        require(0 < self.orientation_noise_deg < 180, "orientation_noise_deg must be within (0, 180) degrees")


@dataclass(frozen=True)
class ResampleConfig:
    """Uniform clock built from the real frame timestamps, before filtering."""

    rate_hz: Optional[float] = None  #: None: the session's nominal rate
    max_gap_s: float = 0.3  #: longer gaps stay invalid and split the trajectory into segments

    def __post_init__(self) -> None:
        require(self.rate_hz is None or self.rate_hz > 0, f"resample.rate_hz must be positive, got {self.rate_hz}")
        require(self.max_gap_s >= 0, "resample.max_gap_s must be >= 0")


#: filter.method choices
FILTER_METHODS = ("rts", "one-euro", "butterworth", "none")
#: lifting sources (kernels.itp SOURCE_NAMES) that need a measurement sigma
#: (configs/default.yaml explains the values)
DEFAULT_SOURCE_SIGMA_M = {
    "measured": 0.006, "fused": 0.006, "constrained": 0.010, "wrist_from_palm": 0.015,
    "closest_point": 0.02, "no_angle_candidate": 0.02,
}
_SIGMA_SOURCES = tuple(DEFAULT_SOURCE_SIGMA_M)


@dataclass(frozen=True)
class FilterConfig:
    """Trajectory filter: Kalman / RTS smoother (default) or the thesis' Butterworth (order 6, 1 Hz)."""

    order: int = 6
    cutoff_hz: float = 1.0
    zero_phase: bool = True  #: offline (RTS smoother / forward-backward); false = causal (forward filter / lfilter)
    enabled: bool = True
    method: str = "rts"  #: rts | one-euro | butterworth | none
    model: str = "cv"  #: rts motion model: cv (constant velocity) | ca (constant acceleration)
    acceleration_psd: float = 4.0  #: m^2/s^3, cv position and aperture
    jerk_psd: float = 600.0  #: m^2/s^5, ca position and aperture
    angular_acceleration_psd: float = 150.0  #: rad^2/s^3, cv orientation
    angular_jerk_psd: float = 15000.0  #: rad^2/s^5, ca orientation
    #: per-joint position sigma (m) by lifting source, where the lifting gives no joint_sigma_m
    source_sigma_m: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_SOURCE_SIGMA_M))
    #: rts: a position (aperture) measurement whose normalised innovation squared (chi-square, 3 dof;
    #: 1 for the aperture) exceeds this is down-weighted by (NIS / gate)^2; None = off
    outlier_gate: Optional[float] = 16.3
    #: rts offline: the process-noise PSDs above are the middle of a log grid from PSD / psd_search
    #: to PSD x psd_search (9 values); per hand and session the most likely one is used; 1 = fixed
    psd_search: float = 30.0
    #: rts offline: the position (and aperture) sigma is searched too, from the lifting's own (the
    #: upper end) down to sigma / noise_search (5 values, log grid), one per hand and session,
    #: jointly with the PSDs (most likely pair; the lifting's kept unless a likelihood-ratio test
    #: rejects it at p = 0.001); orientations keep the palm fit's sigma; 1 = the lifting's as given
    noise_search: float = 10.0
    #: rts offline: false-alarm probability of the test that a hand's position (aperture, orientation)
    #: smoother residuals hold no line above the noise it assumed (kernels.kalman.residual_line_false_alarm);
    #: where they do, its axes step towards following their input (orientation: its PSD up); 0 = off
    line_test_p: float = 1e-3
    #: one-euro (causal, Casiez et al. 2012): cut-off at rest, its rise per unit of speed, the speed's cut-off
    one_euro_min_cutoff_hz: float = 1.0
    one_euro_beta: float = 15.0  #: Hz per m/s (positions, aperture)
    one_euro_angular_beta: float = 2.0  #: Hz per rad/s (orientation)
    one_euro_derivative_cutoff_hz: float = 1.0

    def __post_init__(self) -> None:
        require(1 <= self.order <= 12, f"filter.order must be 1..12, got {self.order}")
        require(self.cutoff_hz > 0, f"filter.cutoff_hz must be positive, got {self.cutoff_hz}")
        require(self.method in FILTER_METHODS, f"filter.method must be one of {list(FILTER_METHODS)}, got {self.method!r}")
        require(self.model in ("cv", "ca"), f"filter.model must be cv or ca, got {self.model!r}")
        for name in ("acceleration_psd", "jerk_psd", "angular_acceleration_psd", "angular_jerk_psd"):
            require(getattr(self, name) > 0, f"filter.{name} must be positive, got {getattr(self, name)}")
        require(self.outlier_gate is None or self.outlier_gate > 0, f"filter.outlier_gate must be positive or null, got {self.outlier_gate}")
        require(self.psd_search >= 1, f"filter.psd_search must be >= 1 (1 = the fixed PSDs), got {self.psd_search}")
        require(self.noise_search >= 1, f"filter.noise_search must be >= 1 (1 = the lifting's sigma), got {self.noise_search}")
        require(0 <= self.line_test_p < 1, f"filter.line_test_p must be in [0, 1) (0 = off), got {self.line_test_p}")
        for name in ("one_euro_min_cutoff_hz", "one_euro_derivative_cutoff_hz"):
            require(getattr(self, name) > 0, f"filter.{name} must be positive, got {getattr(self, name)}")
        for name in ("one_euro_beta", "one_euro_angular_beta"):
            require(getattr(self, name) >= 0, f"filter.{name} must be >= 0, got {getattr(self, name)}")
        unknown = sorted(set(self.source_sigma_m) - set(_SIGMA_SOURCES))
        require(not unknown, f"filter.source_sigma_m: unknown sources {unknown}; known: {list(_SIGMA_SOURCES)}")
        require(all(v > 0 for v in self.source_sigma_m.values()), "filter.source_sigma_m values must be positive metres")

    @property
    def active(self) -> str:
        """The method in effect (``none`` when ``enabled`` is false)."""
        return self.method if self.enabled else "none"


@dataclass(frozen=True)
class GripperConfig:
    """Thumb-index aperture and grasp state (kernels/gripper.py)."""

    close_m: float = 0.035  #: aperture below this: grasp
    open_m: float = 0.05  #: aperture above this: open again (hysteresis band in between)

    def __post_init__(self) -> None:
        require(0 < self.close_m < self.open_m, f"gripper needs 0 < close_m < open_m, got {self.close_m}, {self.open_m}")


@dataclass(frozen=True)
class UpsampleConfig:
    """Output clock for the robot."""

    rate_hz: float = 100.0
    position_method: str = "linear"  #: linear (thesis) | cubic

    def __post_init__(self) -> None:
        require(self.rate_hz > 0, f"upsample.rate_hz must be positive, got {self.rate_hz}")
        require(self.position_method in ("linear", "cubic"), f"upsample.position_method must be linear or cubic, got {self.position_method!r}")


@dataclass(frozen=True)
class OutputConfig:
    """Frame of the output trajectories."""

    #: 4x4 row-major homogeneous transform, camera frame -> target frame (e.g. robot base); None = camera
    camera_to_target: Optional[list[list[float]]] = None
    frame_name: str = "camera"

    def __post_init__(self) -> None:
        if self.camera_to_target is not None:
            matrix = self.camera_to_target
            require(len(matrix) == 4 and all(len(r) == 4 for r in matrix), "output.camera_to_target must be a 4x4 matrix")
            require(all(math.isfinite(v) for r in matrix for v in r), "output.camera_to_target must be finite")
            require([float(v) for v in matrix[3]] == [0.0, 0.0, 0.0, 1.0],
                     f"output.camera_to_target's last row must be [0, 0, 0, 1], got {matrix[3]}")
            rotation = [[float(v) for v in row[:3]] for row in matrix[:3]]
            gram_error = max(
                abs(sum(rotation[k][i] * rotation[k][j] for k in range(3)) - (1.0 if i == j else 0.0))
                for i in range(3) for j in range(3)
            )
            det = (rotation[0][0] * (rotation[1][1] * rotation[2][2] - rotation[1][2] * rotation[2][1])
                   - rotation[0][1] * (rotation[1][0] * rotation[2][2] - rotation[1][2] * rotation[2][0])
                   + rotation[0][2] * (rotation[1][0] * rotation[2][1] - rotation[1][1] * rotation[2][0]))
            require(gram_error < 1e-4 and det > 0,
                     "output.camera_to_target's upper-left 3x3 must be a rotation (orthonormal, determinant +1; "
                     f"off by {gram_error:.2g}, determinant {det:.4g}); translation in metres in the last column")
            require(self.frame_name != "camera",
                     "output.frame_name must name the target frame (e.g. robot_base) when camera_to_target is set")


@dataclass(frozen=True)
class TrackingConfig:
    """Left/right consistency of the 2D hands (``tensorpipe.keypoints.tracking``): the ``tracking``
    section of ``configs/detect.yaml`` (the embedded detector) and of ``configs/default.yaml``
    (``process``, on keypoints from any source: OpenPose swaps hands too)."""

    enabled: bool = True
    max_gap_s: float = 0.5  #: an identity unseen for longer has no position to compare with
    switch_margin: float = 0.5  #: swap only when cheaper by this many hand sizes
    unknown_cost: float = 1.0  #: cost (hand sizes) of giving a hand an identity without a position
    duplicate_fraction: float = 0.35  #: centres closer than this many hand sizes may be one hand ...
    #: ... when their keypoints (in order, or mirrored) lie within this many hand sizes (median)
    duplicate_keypoint_fraction: float = 0.15

    def __post_init__(self) -> None:
        require(self.max_gap_s > 0, "tracking.max_gap_s must be positive")
        require(self.switch_margin >= 0 and self.unknown_cost > 0, "tracking costs must be positive")
        require(0 < self.duplicate_fraction < 1, "tracking.duplicate_fraction must be in (0, 1)")
        require(0 < self.duplicate_keypoint_fraction < 1, "tracking.duplicate_keypoint_fraction must be in (0, 1)")


@dataclass(frozen=True)
class ProcessingConfig:
    """Everything ``tensorpipe process`` uses; defaults in ``configs/default.yaml``."""

    depth: DepthConfig = field(default_factory=DepthConfig)
    hand: HandConfig = field(default_factory=lambda: from_mapping(HandConfig, bundled_config("default.yaml")["hand"], "hand"))
    lifting: LiftingConfig = field(default_factory=LiftingConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    itp: ItpConfig = field(default_factory=ItpConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    resample: ResampleConfig = field(default_factory=ResampleConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    upsample: UpsampleConfig = field(default_factory=UpsampleConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    batch_frames: int = 2048  #: frames loaded and lifted at a time (bounded memory)

    def __post_init__(self) -> None:
        require(self.batch_frames >= 1, "batch_frames must be >= 1")


def load_processing_config(
    path: str | Path | None = None,
    preset: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> ProcessingConfig:
    """Defaults, then a bundled preset, then a user file, then explicit overrides (e.g. CLI flags).

    Args:
        path: a user YAML file with any subset of the settings.
        preset: name of a file in ``configs/presets/`` (e.g. ``"thesis_grasp"``).
        overrides: nested mapping laid over everything else.
    """
    layers = []
    if preset is not None:
        names = bundled_preset_names()
        if preset not in names:
            raise ConfigError(f"unknown preset {preset!r}; bundled presets are {names}")
        layers.append(bundled_config(f"presets/{preset}.yaml"))
    return load_settings(ProcessingConfig, "default.yaml", path, overrides, layers=layers, where="config")
