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
    surface_offset_wrist_m: float = 0.02  #: skin to joint centre along the ray (SPEC: ~2 cm wrist)
    surface_offset_finger_m: float = 0.009  #: finger radius (SPEC: 8-10 mm)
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
        from handtraj.kernels.hand_model import FINGER_NAMES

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


@dataclass(frozen=True)
class ItpConfig:
    """Iterative pose estimation (thesis 4.3.1) and its fallbacks."""

    mode: str = "exact"  #: exact | sweep | naive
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
    #: a measured wrist depth further than (bone length + this) from a majority of the measured palm
    #: MCPs is rejected (background / other hand behind the wrist) and the wrist recovered from the
    #: palm; the slack covers the MCPs' own depth error (knuckle skin, palm thickness: 1-2 cm).
    #: null: always trust the wrist (thesis)
    wrist_palm_tolerance_m: Optional[float] = 0.03
    #: ... unless it is within this of the measured wrist depth of the neighbouring frames (then the
    #: MCPs were occluded, not the wrist): hands move <= 0.3 m/s, i.e. < 6 cm over +-0.2 s
    wrist_jump_m: float = 0.06
    #: 2D gaps of a keypoint are filled by linear interpolation in time when the detections around
    #: them are at most this far apart, before depth sampling (detectors drop single joints for a
    #: frame or two: 2 frames at 15 Hz). A chord of a smooth motion of amplitude a and angular rate
    #: w over dt deviates from it by at most a w^2 dt^2 / 8: an inspection swing (a = 8 cm, period
    #: 2.6 s) gives 4 mm at 0.25 s, about a pixel at 1.4 m. 0 = no filling
    gap_fill_max_s: float = 0.25
    #: filled keypoints get this fraction of the lower neighbouring confidence (they stay marked)
    gap_fill_confidence_scale: float = 0.5
    #: exact ITP: when the measured depth agrees with neither root, a second pass prefers the root
    #: nearer the first pass's median depth of the joint over this many frames on either side
    #: (hands move continuously; a wrong root jumps by centimetres). 0 = single pass
    temporal_window_frames: int = 2
    #: exact ITP: a joint whose parent is missing (dropped by the detector, often under occlusion)
    #: is placed from its last placed ancestor when its measured depth is within reach (the summed
    #: bone lengths plus surface_slack_m): source "bridged". false: a missing joint makes its
    #: descendants missing
    bridge_gaps: bool = True
    #: exact ITP: a joint solved in front of its measured surface (impossible: the ToF camera sees
    #: the first surface) is moved back onto it; the chain has drifted there. false: thesis chain
    surface_bound: bool = True
    #: ... when the measurement is within the bone length plus this of the parent (the same reach
    #: for bridge_gaps and miss_measured): the chain's own
    #: error (a parent a few cm off) is allowed for, a measurement further away is the background
    #: past the hand (the body is >= 30 cm behind the hands in an inspection)
    surface_slack_m: float = 0.05
    #: exact ITP: a fused joint (its measured depth agrees with a root) moves this fraction of the
    #: way from the root to the measurement: the inverse-variance weight of the two estimates,
    #: sd(chain root) ~ 1 cm after a link or two vs sd(measured centre) ~ 5 mm (ToF noise
    #: ~1.5 mm at 1.4 m, skin offset and knuckle shape a few mm): 1/(1 + 0.25) = 0.8
    fusion_weight: float = 0.8
    #: exact ITP: 2D keypoint noise (pixels of the registered 512x424 frame; hand detectors are off
    #: by 1-3 px there): a root's depth is uncertain by that noise times |lateral|/|along| of its
    #: bone, and the measured depth may agree with it within that much more (up to 5 cm)
    keypoint_sigma_px: float = 1.5
    #: exact ITP: where the viewing ray misses the sphere of bone length around the placed parent
    #: (the parent or the 2D keypoint is off), the joint's own measured depth, when within the bone
    #: plus surface_slack_m of the parent, is combined with the closest point on the ray like a
    #: fused root (fusion_weight of the way to the measurement; source "miss_measured") and the
    #: rest of the chain goes on from there (off where fusion_weight is 0). false: the closest
    #: point on the ray (source "closest_point")
    miss_measured: bool = True
    #: exact ITP: a joint still on the closest point of its ray after that (its own measured depth
    #: out of reach or missing) whose ray passes further than its bone length plus this from the
    #: parent is supported by neither its chain nor its depth: no point (source "rejected"), and its
    #: children are bridged from the last placed ancestor. A smaller miss is a bone across the ray
    #: seen through pixel noise or a slightly short bone model (its closest point is mm from the
    #: truth). The same tolerance as depth_agreement_m: a wrong point is silent downstream, a
    #: missing one is flagged and bridged (at 0.05 the heavy-noise simulations keep their
    #: outliers, docs/benchmarks.md). null keeps every closest point
    max_miss_m: Optional[float] = 0.015
    #: exact ITP: a valid measured depth that lies between the two roots (inside the bone's
    #: sphere around the parent) and agrees with neither is the joint's own surface with the chain
    #: drifted (parent or bone length off) or an occluder just in front of the joint; one frame
    #: cannot tell them apart, so the constrained root moves this fraction of the way to it
    #: (source "inside"; 0.5: the two weighed equally). Not on the wrist->MCP links (palm-long
    #: bones: the folded fingers in front of the knuckles lie inside their sphere). 0: the root
    #: stands (source "constrained")
    inside_weight: float = 0.5

    def __post_init__(self) -> None:
        require(self.mode in ("exact", "sweep", "naive"), f"itp.mode must be exact, sweep or naive, got {self.mode!r}")
        require(0 < self.sweep_step_m <= 0.05, f"sweep_step_m must be in (0, 0.05] metres, got {self.sweep_step_m}")
        require(0 <= self.angle_margin_deg <= 45, "angle_margin_deg must be within 0..45")
        require(0 <= self.min_confidence <= 1, "min_confidence must be within 0..1")
        require(self.depth_agreement_m > 0, "depth_agreement_m must be positive")
        require(self.bone_length_model in ("scaled_prior", "per_bone"),
                f"bone_length_model must be scaled_prior or per_bone, got {self.bone_length_model!r}")
        require(self.wrist_palm_tolerance_m is None or self.wrist_palm_tolerance_m >= 0,
                "wrist_palm_tolerance_m must be >= 0 metres or null")
        require(0 <= self.keypoint_sigma_px <= 20, "keypoint_sigma_px must be within 0..20 pixels")
        require(self.surface_slack_m >= 0, "surface_slack_m must be >= 0 metres")
        require(self.max_miss_m is None or self.max_miss_m >= 0, "max_miss_m must be >= 0 metres or null")
        require(0 <= self.fusion_weight <= 1, "fusion_weight must be within 0..1")
        require(0 <= self.inside_weight <= 1, "inside_weight must be within 0..1")
        require(self.wrist_jump_m > 0, "wrist_jump_m must be positive metres")
        require(0 <= self.gap_fill_max_s <= 2, "gap_fill_max_s must be within 0..2 seconds")
        require(0 < self.gap_fill_confidence_scale <= 1, "gap_fill_confidence_scale must be in (0, 1]")
        require(0 <= self.temporal_window_frames <= 30, "temporal_window_frames must be within 0..30")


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

    def __post_init__(self) -> None:
        require(0 <= self.position_keypoint < 21, f"position_keypoint must be 0..20, got {self.position_keypoint}")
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


@dataclass(frozen=True)
class FilterConfig:
    """Butterworth low-pass (thesis: order 6, 1 Hz at 15 Hz)."""

    order: int = 6
    cutoff_hz: float = 1.0
    zero_phase: bool = True  #: forward-backward (offline); false = causal like the thesis' lfilter
    enabled: bool = True

    def __post_init__(self) -> None:
        require(1 <= self.order <= 12, f"filter.order must be 1..12, got {self.order}")
        require(self.cutoff_hz > 0, f"filter.cutoff_hz must be positive, got {self.cutoff_hz}")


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
class ProcessingConfig:
    """Everything ``tensorpipe process`` uses; defaults in ``configs/default.yaml``."""

    depth: DepthConfig = field(default_factory=DepthConfig)
    hand: HandConfig = field(default_factory=lambda: from_mapping(HandConfig, bundled_config("default.yaml")["hand"], "hand"))
    itp: ItpConfig = field(default_factory=ItpConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    resample: ResampleConfig = field(default_factory=ResampleConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    upsample: UpsampleConfig = field(default_factory=UpsampleConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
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
