"""Typed settings of ``tensorpipe live`` (defaults in ``configs/live.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from handtraj.tensorpipe.config import FIT_SOLVERS, ConfigError, load_settings


@dataclass(frozen=True)
class PipelineSettings:
    queue_size: int = 1
    when_full: str = "drop"
    print_every_s: float = 1.0
    torch_threads: int = 1
    switch_interval_s: float = 0.001
    lift_process: bool = True

    def __post_init__(self) -> None:
        if not self.switch_interval_s > 0:
            raise ConfigError(f"pipeline.switch_interval_s must be > 0, got {self.switch_interval_s}")
        if self.queue_size < 1:
            raise ConfigError(f"pipeline.queue_size must be >= 1, got {self.queue_size}")
        if self.when_full not in ("drop", "wait"):
            raise ConfigError(f"pipeline.when_full must be drop or wait, got {self.when_full!r}")
        if self.print_every_s < 0 or self.torch_threads < 1:
            raise ConfigError("pipeline.print_every_s must be >= 0 and pipeline.torch_threads >= 1")


@dataclass(frozen=True)
class FitSettings:
    iterations: int = 15
    window: int = 6
    calibration_frames: int = 150
    compile: bool = False
    lag: int = 0
    wrist_check_frames: int = 30
    background: str = "auto"
    background_nice: int = 19
    solver: str = "batched"

    def __post_init__(self) -> None:
        if self.solver not in FIT_SOLVERS:
            raise ConfigError(f"fit.solver must be one of {', '.join(FIT_SOLVERS)}, got {self.solver!r}")
        if not 0 <= self.background_nice <= 19:
            raise ConfigError(f"fit.background_nice must be in 0..19, got {self.background_nice}")
        if self.background not in ("auto", "process", "thread", "inline"):
            raise ConfigError(f"fit.background must be auto, process, thread or inline, got {self.background!r}")
        if self.iterations < 1 or self.window < 3 or self.calibration_frames < 1 or self.wrist_check_frames < 0:
            raise ConfigError("fit needs iterations >= 1, window >= 3, calibration_frames >= 1, "
                              f"wrist_check_frames >= 0, got {self}")
        if not 0 <= self.lag < self.window:
            raise ConfigError(f"fit.lag must be in [0, window), got {self.lag} for a window of {self.window}")

    def calibration_mode(self, lossless: bool) -> str | bool:
        """``OnlineHandFit``'s ``background`` for ``background``: "auto" is a worker process where
        frames may be dropped (no step waits for the fit) and the step itself where the queues wait
        (``lossless``: every result the same on any machine); "inline" is the step itself (False)."""
        if self.background == "auto":
            return False if lossless else "process"
        return False if self.background == "inline" else self.background


@dataclass(frozen=True)
class PalmSettings:
    calibration_frames: int = 150
    min_frames: int = 5

    def __post_init__(self) -> None:
        if not 1 <= self.min_frames <= self.calibration_frames:
            raise ConfigError(f"palm needs 1 <= min_frames <= calibration_frames, got {self}")


@dataclass(frozen=True)
class UdpSettings:
    host: str = "127.0.0.1"
    port: int = 5005

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"udp.port must be 0..65535, got {self.port}")


@dataclass(frozen=True)
class RosSettings:
    node_name: str = "handtraj_live"
    topic_prefix: str = "handtraj"
    frame_id: str = "camera"
    child_prefix: str = "handtraj_"


@dataclass(frozen=True)
class SourceSettings:
    read_timeout_s: float = 0.25
    device_timeout_s: float = 3.0

    def __post_init__(self) -> None:
        if self.read_timeout_s <= 0 or self.device_timeout_s < self.read_timeout_s:
            raise ConfigError("source.read_timeout_s must be positive and device_timeout_s at least read_timeout_s")


@dataclass(frozen=True)
class LiveSettings:
    pipeline: PipelineSettings = field(default_factory=PipelineSettings)
    fit: FitSettings = field(default_factory=FitSettings)
    palm: PalmSettings = field(default_factory=PalmSettings)
    udp: UdpSettings = field(default_factory=UdpSettings)
    ros: RosSettings = field(default_factory=RosSettings)
    source: SourceSettings = field(default_factory=SourceSettings)


def load_live_settings(path: str | Path | None = None, overrides: dict | None = None) -> LiveSettings:
    """``configs/live.yaml``, then the file at ``path`` laid over it, then ``overrides``."""
    return load_settings(LiveSettings, "live.yaml", path, overrides, where="configs/live.yaml")
