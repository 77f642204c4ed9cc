"""Where live frames come from: a device (the Kinect v2 or the fake device of ``record``) or a
recorded session replayed at its real timestamps.

Every source yields :class:`CapturedFrame` records; ``captured`` is the host's monotonic clock when
the frame arrived (a replayed frame "arrives" when its recorded timestamp comes due, so a replay
that falls behind shows it as latency, as a camera would), ``wall_time`` the same moment on the
host's wall clock (the message stamp a robot can compare with its own clock), ``timestamp_s`` the
device's (or session's) own clock.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Iterator

import numpy as np

log = logging.getLogger(__name__)


class SourceError(RuntimeError):
    """The source cannot deliver frames (device gone, session unreadable); the message says which."""


@dataclass
class CapturedFrame:
    """One frame as it enters the live pipeline.

    Attributes:
        sequence: running number in this live run (0, 1, ...).
        timestamp_s: capture time on the device's / session's clock, seconds.
        captured: host ``time.monotonic()`` when the frame arrived, seconds.
        wall_time: host ``time.time()`` at that moment (Unix seconds).
        depth_m: ``(H, W)`` float32 metres, 0 where invalid (registered frame).
        rgb: ``(H, W, 3)`` uint8 BGR registered colour, or None when nobody needs it (replayed keypoints).
        raw_depth: the depth as the source stores it (uint16 mm or float32 m), for recording.
        depth_unit: ``"uint16_mm"`` or ``"float32_m"`` of ``raw_depth``.
        position: the session position of a replayed frame (None for a device).
    """

    sequence: int
    timestamp_s: float
    captured: float
    wall_time: float
    depth_m: np.ndarray
    rgb: np.ndarray | None
    raw_depth: np.ndarray
    depth_unit: str
    position: int | None = None


class ReplaySource:
    """A recorded session played at its recorded timestamps (or as fast as it is read, ``paced=False``).

    Args:
        session: an open :class:`~handtraj.tensorpipe.session.Session`.
        paced: wait for each frame's timestamp (relative to the first) on the host clock.
        need_rgb: decode the colour frames (the detector, a recording or the Rerun view need them).
        speed: playback speed factor (2 = twice real time).
        limit: stop after this many frames.
    """

    def __init__(self, session, paced: bool = True, need_rgb: bool = True, speed: float = 1.0,
                 limit: int | None = None) -> None:
        if speed <= 0:
            raise ValueError(f"replay speed must be positive, got {speed}")
        self.session, self.paced, self.need_rgb, self.speed, self.limit = session, paced, need_rgb, speed, limit
        self.camera = session.camera
        self.nominal_rate_hz = float(session.nominal_rate_hz)
        self.unreadable = 0
        self.info = {"model": "replay", "session": str(session.path), **(session.manifest.get("device") or {})}

    def frames(self, stop: threading.Event) -> Iterator[CapturedFrame]:
        timestamps = np.asarray(self.session.timestamps, dtype=np.float64)
        order = np.argsort(timestamps, kind="stable")
        if self.limit is not None:
            order = order[: self.limit]
        start_host = time.monotonic()
        start_wall = time.time() - start_host  # wall = monotonic + this
        first = float(timestamps[order[0]]) if order.size else 0.0
        for sequence, position in enumerate(order):
            if stop.is_set():
                return
            due = start_host + (float(timestamps[position]) - first) / self.speed
            if self.paced:
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            captured = due if self.paced else time.monotonic()
            try:
                depth_m = self.session.depth(int(position))
                rgb = self.session.rgb(int(position)) if self.need_rgb else None
            except Exception as exc:  # FrameError: a damaged frame is skipped, the replay goes on
                self.unreadable += 1
                log.warning("replay: frame at position %d skipped: %s", position, exc)
                continue
            yield CapturedFrame(sequence, float(timestamps[position]), captured, captured + start_wall,
                                depth_m, rgb, depth_m, "float32_m", int(position))


class DeviceSource:
    """Frames of a live :class:`~handtraj.tensorpipe.record.devices.Device` (Kinect v2, fake).

    Args:
        device: started here; stopped when :meth:`frames` ends.
        read_timeout_s: one read waits at most this long (the stop flag is checked in between).
        device_timeout_s: no frame for this long raises :class:`SourceError`.
        limit: stop after this many frames; duration_s: after this long.
    """

    def __init__(self, device, read_timeout_s: float = 0.25, device_timeout_s: float = 3.0,
                 limit: int | None = None, duration_s: float | None = None) -> None:
        self.device, self.read_timeout_s, self.device_timeout_s = device, read_timeout_s, device_timeout_s
        self.limit, self.duration_s = limit, duration_s
        self.unreadable = 0
        if not device.started:
            device.start()  # the Kinect's intrinsics are known after start()
        self.camera = device.camera
        self.nominal_rate_hz = float(device.nominal_rate_hz)
        self.info = dict(device.info)

    def frames(self, stop: threading.Event) -> Iterator[CapturedFrame]:
        from handtraj.tensorpipe.record.devices import DeviceError
        from handtraj.tensorpipe.session import depth_to_metres

        started = last = time.monotonic()
        sequence = 0
        try:
            while not stop.is_set():
                if self.limit is not None and sequence >= self.limit:
                    return
                if self.duration_s is not None and time.monotonic() - started >= self.duration_s:
                    return
                try:
                    frame = self.device.read(self.read_timeout_s)
                except DeviceError as exc:
                    raise SourceError(str(exc)) from None
                now = time.monotonic()
                if frame is None:
                    if now - last >= self.device_timeout_s:
                        raise SourceError(f"no frame from the device for {now - last:.1f} s (unplugged?)")
                    continue
                last = now
                raw = frame.depth
                depth_m = depth_to_metres(raw, self.device.depth_unit)
                yield CapturedFrame(sequence, float(frame.timestamp_s), now, time.time(), depth_m, frame.rgb, raw,
                                    self.device.depth_unit, None)
                sequence += 1
        finally:
            try:
                self.device.stop()
            except Exception as exc:  # noqa: BLE001 - stopping a device that is gone
                log.warning("stopping the device: %s", exc)
