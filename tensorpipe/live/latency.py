"""Latency of every stage from the frame's capture time, printed live and summarised at the end.

Every frame carries ``captured``, the host's ``time.monotonic()`` when the camera delivered it
(for a replay: when its recorded timestamp came due). A stage notes ``now - captured`` when it is
done with the frame, so each figure is the latency *up to the end of that stage* (queueing
included), and ``published`` is camera to pose on the wire.
"""

from __future__ import annotations

import threading
import time

import numpy as np

#: the order stages are reported in
STAGES = ("capture", "detect", "lift", "smooth", "published")


class LatencyLog:
    """Thread-safe per-stage latency samples (seconds) and frame counters."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._samples: dict[str, list[float]] = {}
        self._durations: dict[str, list[float]] = {}

    def note(self, stage: str, captured: float, now: float | None = None) -> None:
        """The frame captured at ``captured`` (monotonic s) has finished ``stage``."""
        latency = (time.monotonic() if now is None else now) - captured
        with self._lock:
            self._samples.setdefault(stage, []).append(latency)

    def duration(self, stage: str, seconds: float) -> None:
        """The time a stage itself worked on one item (no queueing)."""
        with self._lock:
            self._durations.setdefault(stage, []).append(seconds)

    @staticmethod
    def _stats(values: list[float]) -> dict[str, float | int | None]:
        if not values:
            return {"count": 0, "p50_ms": None, "p95_ms": None, "max_ms": None, "mean_ms": None}
        a = np.asarray(values) * 1e3
        return {"count": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)),
                "max_ms": float(a.max()), "mean_ms": float(a.mean())}

    def summary(self) -> dict:
        """``{"from_capture": {stage: stats}, "work": {stage: stats}}`` (milliseconds)."""
        with self._lock:
            samples = {k: list(v) for k, v in self._samples.items()}
            durations = {k: list(v) for k, v in self._durations.items()}
        order = [s for s in STAGES if s in samples] + sorted(set(samples) - set(STAGES))
        return {"from_capture": {s: self._stats(samples[s]) for s in order},
                "work": {s: self._stats(durations[s]) for s in sorted(durations)}}

    def line(self) -> str:
        """One short status line: p50 / p95 camera-to-stage latency in ms."""
        parts = []
        for stage, stats in self.summary()["from_capture"].items():
            if stats["count"]:
                parts.append(f"{stage} {stats['p50_ms']:.0f}/{stats['p95_ms']:.0f}")
        return "latency p50/p95 ms: " + (", ".join(parts) if parts else "none yet")

