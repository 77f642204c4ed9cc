"""RGB-D devices behind one interface: the deterministic fake device and (in :mod:`.kinect`) the Kinect v2.

A device delivers :class:`DeviceFrame` objects from :meth:`Device.read`; the recorder's capture
thread does nothing else with it. ``read`` returns ``None`` when no frame came within its timeout
and raises :class:`DeviceError` when the device is gone (unplugged, stream stopped).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from handtraj.kernels.intrinsics import PinholeCamera


class DeviceError(RuntimeError):
    """The device cannot deliver frames (missing driver, not found, unplugged mid-recording)."""


@dataclass
class DeviceFrame:
    """One synchronised frame set.

    Attributes:
        rgb: ``(H, W, 3)`` uint8 BGR colour registered onto the depth grid.
        depth: ``(H, W)`` uint16 millimetres (or float32 metres, as the device's ``depth_unit``), 0 invalid.
        timestamp_s: device clock in seconds when the device has one, else host clock.
        sequence: the device's frame number (gaps = frames the device itself lost).
        streams: optional extra arrays: ``color`` ``(1080, 1920, 3)`` uint8 BGR, ``bigdepth``
            ``(1080, 1920)`` float32 metres (depth mapped onto the colour frame, 0 invalid).
    """

    rgb: np.ndarray
    depth: np.ndarray
    timestamp_s: float
    sequence: int
    streams: dict[str, np.ndarray] = field(default_factory=dict)


class Device(Protocol):
    camera: PinholeCamera  #: intrinsics of the registered frame
    nominal_rate_hz: float
    depth_unit: str  #: "uint16_mm" | "float32_m"
    streams: tuple[str, ...]  #: extra streams each frame carries ("color", "bigdepth")

    @property
    def info(self) -> dict: ...  # manifest "device": model, serial and the device's own parameters

    @property
    def started(self) -> bool: ...

    def start(self) -> None: ...

    def read(self, timeout_s: float) -> DeviceFrame | None: ...

    def stop(self) -> None: ...


@dataclass(frozen=True)
class FakeDeviceConfig:
    """Settings of the fake device (``configs/record.yaml``, section ``fake``)."""

    width: int = 512
    height: int = 424
    rate_hz: float = 30.0
    jitter_ms: float = 0.0  #: standard deviation of the delivery time around the nominal schedule
    stall_every_s: float = 0.0  #: every this many seconds of device time the device stalls (0: never)
    stall_s: float = 0.0  #: for this long: frames due in a stall are never produced (a sequence gap)
    seed: int = 0
    realtime: bool = True  #: pace frames on the host clock (False: as fast as they are read)
    fail_after_frames: int = 0  #: > 0: raise DeviceError after this many frames (an unplugged cable)
    keep_color: bool = False  #: also deliver 1920x1080 colour + bigdepth streams

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise ValueError(f"fake device size must be at least 16x16, got {self.width}x{self.height}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"fake device rate_hz must be positive, got {self.rate_hz}")
        if self.jitter_ms < 0 or self.stall_every_s < 0 or self.stall_s < 0:
            raise ValueError("jitter_ms, stall_every_s and stall_s must be >= 0")
        if self.stall_every_s and self.stall_s >= self.stall_every_s:
            raise ValueError("stall_s must be shorter than stall_every_s")


COLOR_SIZE = (1920, 1080)


class FakeDevice:
    """A device that renders deterministic frames on a schedule, so the whole record path runs in CI.

    Frame ``k`` is due at ``k / rate_hz`` seconds of device time plus Gaussian jitter (kept
    monotonic). Content depends only on ``k`` (see :meth:`render`): colour stripes scrolling
    4 px per frame with a bright square moving along a Lissajous path, and depth a ramp from
    0.5 m (top row) to 4.5 m (bottom row), the square at 0.8 m, and the 8 leftmost columns
    invalid (0), as the Kinect's edge is.
    """

    depth_unit = "uint16_mm"

    def __init__(self, config: FakeDeviceConfig = FakeDeviceConfig()):
        self.config = config
        self.nominal_rate_hz = float(config.rate_hz)
        self.camera = PinholeCamera.thesis_kinect_v2().scaled(config.width / 512, config.height / 424)
        if (self.camera.width, self.camera.height) != (config.width, config.height):
            self.camera = PinholeCamera(self.camera.fx, self.camera.fy, self.camera.cx, self.camera.cy,
                                        config.width, config.height)
        self.streams = ("color", "bigdepth") if config.keep_color else ()
        self._rng = np.random.default_rng(config.seed)
        self._stripes = _stripe_pattern(config.width, config.height)
        rows = np.linspace(500.0, 4500.0, config.height, dtype=np.float64)
        self._ramp = np.repeat(np.rint(rows)[:, None], config.width, axis=1).astype(np.uint16)
        self._ramp[:, :8] = 0
        self._sequence = 0
        self._delivered = 0
        self._t0: float | None = None
        self._last_due = -math.inf
        self._pending_due: float | None = None

    @property
    def info(self) -> dict:
        c = self.config
        return {"model": "fake", "serial": f"fake-{c.seed}", "rate_hz": c.rate_hz, "jitter_ms": c.jitter_ms,
                "stall_every_s": c.stall_every_s, "stall_s": c.stall_s, "seed": c.seed}

    @property
    def started(self) -> bool:
        return self._t0 is not None

    def start(self) -> None:
        self._t0 = time.monotonic()

    def stop(self) -> None:
        self._t0 = None

    # ------------------------------------------------------------------ content
    def render(self, sequence: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``(H, W, 3)`` uint8 BGR image and ``(H, W)`` uint16 mm depth of frame ``sequence``."""
        width, height = self.config.width, self.config.height
        shift = (4 * sequence) % width
        rgb = np.ascontiguousarray(self._stripes[:, shift:shift + width])
        depth = self._ramp.copy()
        side = max(4, height // 8)
        phase = 2 * math.pi * sequence / 90.0
        u0 = int((width - side) * (0.5 + 0.4 * math.sin(phase)))
        v0 = int((height - side) * (0.5 + 0.4 * math.sin(2 * phase)))
        rgb[v0:v0 + side, u0:u0 + side] = (255, 255, 255)
        depth[v0:v0 + side, u0:u0 + side] = 800
        return rgb, depth

    def _render_color(self, rgb: np.ndarray, depth: np.ndarray) -> dict[str, np.ndarray]:
        import cv2

        color = cv2.resize(rgb, COLOR_SIZE, interpolation=cv2.INTER_LINEAR)
        bigdepth = cv2.resize(depth, COLOR_SIZE, interpolation=cv2.INTER_NEAREST).astype(np.float32) * np.float32(0.001)
        return {"color": color, "bigdepth": bigdepth}

    # ------------------------------------------------------------------ schedule
    def _stalled(self, device_time: float) -> bool:
        c = self.config
        return bool(c.stall_every_s) and device_time >= c.stall_every_s and (device_time % c.stall_every_s) < c.stall_s

    def read(self, timeout_s: float) -> DeviceFrame | None:
        if self._t0 is None:
            raise DeviceError("fake device: read() before start()")
        c = self.config
        if c.fail_after_frames and self._delivered >= c.fail_after_frames:
            raise DeviceError(f"fake device: unplugged after {self._delivered} frames (fail_after_frames)")
        if self._pending_due is None:
            while self._stalled(self._sequence / c.rate_hz):
                self._sequence += 1  # the device never produces frames due during a stall
            nominal = self._sequence / c.rate_hz
            jitter = float(self._rng.normal(0.0, c.jitter_ms * 1e-3)) if c.jitter_ms else 0.0
            self._pending_due = max(nominal + jitter, self._last_due + 1e-4)
        due = self._pending_due
        if c.realtime:
            wait = self._t0 + due - time.monotonic()
            if wait > timeout_s:
                time.sleep(max(timeout_s, 0.0))
                return None
            if wait > 0:
                time.sleep(wait)
        self._pending_due = None
        self._last_due = due
        rgb, depth = self.render(self._sequence)
        frame = DeviceFrame(rgb=rgb, depth=depth, timestamp_s=due, sequence=self._sequence,
                            streams=self._render_color(rgb, depth) if c.keep_color else {})
        self._sequence += 1
        self._delivered += 1
        return frame


def _stripe_pattern(width: int, height: int) -> np.ndarray:
    """``(H, 2W, 3)`` uint8 BGR diagonal colour stripes, periodic in ``W`` so any W-wide slice scrolls."""
    cols = np.arange(2 * width)[None, :]
    rows = np.arange(height)[:, None]
    phase = 2 * math.pi * (cols / width * 8 + rows / height * 2)
    blue = 127.5 + 127.5 * np.sin(phase)
    green = 127.5 + 127.5 * np.sin(phase + 2.0)
    red = 127.5 + 127.5 * np.sin(phase + 4.0)
    return np.stack([blue, green, red], axis=-1).astype(np.uint8)
