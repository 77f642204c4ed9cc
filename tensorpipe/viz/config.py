"""Settings of the visual outputs (``tensorpipe view``, ``render``, ``report``); defaults in ``configs/viz.yaml``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

from handtraj.tensorpipe.config import load_settings, require


def _check_color(name: str, color: list[int]) -> None:
    require(len(color) == 3 and all(0 <= c <= 255 for c in color), f"{name} must be [B, G, R] with values 0..255, got {color}")


@dataclass(frozen=True)
class HandColors:
    """Drawing colour per hand, ``[B, G, R]`` 0..255."""

    left: list[int] = field(default_factory=lambda: [255, 160, 40])
    right: list[int] = field(default_factory=lambda: [40, 120, 255])

    def __post_init__(self) -> None:
        _check_color("hand_colors.left", self.left)
        _check_color("hand_colors.right", self.right)

    def bgr(self, hand: int) -> tuple[int, int, int]:
        return tuple(int(c) for c in (self.left if hand == 0 else self.right))  # type: ignore[return-value]

    def rgb(self, hand: int) -> tuple[int, int, int]:
        b, g, r = self.bgr(hand)
        return (r, g, b)


@dataclass(frozen=True)
class RenderConfig:
    """The MP4 / PNG overlay."""

    scale: int = 2
    fps: Optional[float] = None
    codec: str = "libx264"
    fourcc: str = "mp4v"
    joint_radius_px: int = 3
    bone_thickness_px: int = 2
    min_confidence: float = 0.1
    inset_fraction: float = 0.34
    inset_view_deg: tuple[float, float] = (-25.0, 35.0)
    stills: int = 4

    def __post_init__(self) -> None:
        require(1 <= self.scale <= 8, f"render.scale must be 1..8, got {self.scale}")
        require(self.fps is None or self.fps > 0, f"render.fps must be positive, got {self.fps}")
        require(bool(self.codec), "render.codec must name an FFmpeg encoder (libx264)")
        require(len(self.fourcc) == 4, f"render.fourcc must be 4 characters, got {self.fourcc!r}")
        require(self.joint_radius_px >= 1 and self.bone_thickness_px >= 1, "render joint radius and bone thickness must be >= 1 px")
        require(0 <= self.min_confidence <= 1, "render.min_confidence must be within 0..1")
        require(0 <= self.inset_fraction <= 0.6, f"render.inset_fraction must be within 0..0.6, got {self.inset_fraction}")
        require(self.stills >= 0, "render.stills must be >= 0")


@dataclass(frozen=True)
class RerunConfig:
    """The ``.rrd`` recording."""

    jpeg_quality: int = 90
    depth_every: int = 1

    def __post_init__(self) -> None:
        require(1 <= self.jpeg_quality <= 100, f"rerun.jpeg_quality must be 1..100, got {self.jpeg_quality}")
        require(self.depth_every >= 1, f"rerun.depth_every must be >= 1, got {self.depth_every}")


@dataclass(frozen=True)
class ReportConfig:
    """The HTML report."""

    dpi: int = 100
    stills: int = 3
    max_json_rows: int = 200
    max_plots: int = 12
    max_video_mb: float = 40.0

    def __post_init__(self) -> None:
        require(30 <= self.dpi <= 300, f"report.dpi must be 30..300, got {self.dpi}")
        require(self.stills >= 0 and self.max_json_rows >= 1, "report.stills must be >= 0 and max_json_rows >= 1")


@dataclass(frozen=True)
class VizConfig:
    hand_colors: HandColors = field(default_factory=HandColors)
    axis_length_m: float = 0.05
    render: RenderConfig = field(default_factory=RenderConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    report: ReportConfig = field(default_factory=ReportConfig)

    def __post_init__(self) -> None:
        require(0 < self.axis_length_m <= 1, f"axis_length_m must be in (0, 1] metres, got {self.axis_length_m}")


def load_viz_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> VizConfig:
    """Bundled ``configs/viz.yaml``, then a user YAML file, then explicit overrides."""
    return load_settings(VizConfig, "viz.yaml", path, overrides)
