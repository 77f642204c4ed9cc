"""The live pipeline: capture -> detect -> lift (both hands) -> smooth (per hand) -> publish.

::

    capture ──q detect──▶ detect ──q lift──▶ lift ──q smooth──▶ smooth ──q publish──▶ publish ─▶ sinks
       └──▶ recording (own queue, writer threads)

Every arrow is a :class:`~.stages.DropQueue` of ``pipeline.queue_size`` frames, each stage a
thread: when a stage cannot keep up, its queue drops the oldest frame and counts it
(``pipeline.when_full: wait`` makes the producer wait instead, for a replay that must keep every
frame). The lifting solves both hands at once (:class:`~.hand_state.OnlineLift`: the solver costs
per call, hardly per hand), by default in a worker process of its own
(:class:`~.lift_process.LiftProcess`, ``pipeline.lift_process``: the lift stage's thread then
waits for it without holding the interpreter's lock, and the solver's many short torch calls do
not wait for the other stages' Python); each hand then has its own
:class:`~.hand_state.HandState` (palm frame, causal filter, gripper) and its own message. Latency
from the capture time is noted after every stage (:mod:`.latency`).
"""

from __future__ import annotations

import collections
import logging
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import torch

from .latency import LatencyLog
from .messages import pose_message
from .stages import END, DropQueue, Stage

log = logging.getLogger(__name__)

#: the stages in order; each reads a queue of its name
STAGE_NAMES = ("detect", "lift", "smooth", "publish")


@dataclass
class LiveResult:
    """What a live run did.

    Attributes:
        frames: frames the source delivered.
        published: messages sent per hand.
        queues: per queue ``offered`` / ``dropped`` / ``high_water``.
        latency: :meth:`LatencyLog.summary` (ms).
        sinks: per sink its counters. stage_errors / stage_frames: per stage the frames that failed / went through.
        elapsed_s: first capture to the last message. rate_hz: messages per second per hand, sustained.
        stop_reason: ``end of source`` | ``interrupted`` | ``source error: ...``.
    """

    frames: int
    published: dict[str, int]
    queues: dict[str, dict[str, int]]
    latency: dict
    sinks: dict[str, dict[str, int]]
    stage_errors: dict[str, int]
    stage_frames: dict[str, int]
    elapsed_s: float
    rate_hz: dict[str, float]
    stop_reason: str
    recording: dict[str, Any] | None = None
    errors: list[str] = field(default_factory=list)
    #: the causal left/right consistency pass on the detections (``process``'s, without its majority pass)
    identities: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(vars(self))


class LivePipeline:
    """Wires a source, a keypoint provider, both hands' states and the sinks.

    Args:
        source: :class:`~.sources.ReplaySource` or :class:`~.sources.DeviceSource`.
        keypoints: :class:`~.detection.StoredKeypoints` or :class:`~.detection.TrackerKeypoints`.
        lift: :class:`~.hand_state.OnlineLift`. hands: two :class:`~.hand_state.HandState` (left, right).
        depth_config: ``ProcessingConfig.depth`` (joint depth sampling).
        settings: :class:`~.settings.LiveSettings`.
        sinks: objects with ``publish(message, frame, pose)``, ``close()``, ``counters()``.
        recording: a :class:`~.recording.RecordingSink` or None.
        on_status: called from the main thread every ``pipeline.print_every_s`` with a status line.
    """

    def __init__(self, source, keypoints, lift, hands, depth_config, settings, sinks=(), recording=None,
                 on_status: Callable[[str], None] | None = None, tracking=None) -> None:
        from handtraj.tensorpipe.keypoints.tracking import IdentityTracker, TrackingConfig

        self.source, self.keypoints, self.lift, self.hands = source, keypoints, lift, list(hands)
        # each hand keeps its identity by continuity, as process does (a detector swaps left and
        # right in single frames; the lift would move each hand to where the other is)
        self.identities = IdentityTracker(tracking if tracking is not None else TrackingConfig())
        self.depth_config, self.settings, self.sinks, self.recording = depth_config, settings, list(sinks), recording
        self.on_status = on_status
        self.latency = LatencyLog()
        p = settings.pipeline
        self.queues = {name: DropQueue(name, p.queue_size, p.when_full) for name in STAGE_NAMES}
        self.published = {"left": 0, "right": 0}
        self.frames = 0
        self._stop = threading.Event()
        self._source_error: str | None = None
        self._first_capture: float | None = None
        self._last_publish: float | None = None
        self._lock = threading.Lock()
        self._lift_waiting: collections.deque = collections.deque()  # frames in the lift's lag, oldest first

    # ------------------------------------------------------------------ stages
    def _capture(self) -> None:
        try:
            for frame in self.source.frames(self._stop):
                if self._first_capture is None:
                    self._first_capture = frame.captured
                self.frames += 1
                self.latency.note("capture", frame.captured)
                if self.recording is not None:
                    self.recording.offer(frame)
                self.queues["detect"].put(frame)
        except Exception as exc:  # noqa: BLE001 - SourceError, a device gone: end the run, keep what was sent
            self._source_error = f"{type(exc).__name__}: {exc}"
        finally:
            self.queues["detect"].put(END)

    def _detect(self, frame):
        from .detection import joint_depths

        tick = time.perf_counter()
        keypoints = self.keypoints.keypoints(frame)
        self.identities.step(keypoints, frame.timestamp_s)
        depth = joint_depths(frame.depth_m, keypoints, self.source.camera, self.depth_config)
        self.latency.duration("detect", time.perf_counter() - tick)
        self.latency.note("detect", frame.captured)
        return [(self.queues["lift"], (frame, torch.from_numpy(keypoints), depth))]

    def _lift(self, item):
        frame, keypoints, depth = item
        # with a lag the fit returns an earlier frame, solved with the ones after it: the frames
        # wait here in order until their solution comes (frames dropped before this stage never
        # entered the fit's window, so the order holds)
        self._lift_waiting.append(frame)
        lifted = self.lift.step(frame.timestamp_s, keypoints, depth)
        if lifted is None:
            return ()
        self.latency.duration("lift", lifted.seconds)
        return [self._lifted(self._lift_waiting.popleft(), lifted)]

    def _lifted(self, frame, lifted):
        self.latency.note("lift", frame.captured)
        return self.queues["smooth"], (frame, lifted)

    def _lift_finish(self) -> None:
        """End of stream: the frames the lag still holds go on (before the end marker)."""
        for lifted in self.lift.flush():
            if not self._lift_waiting:
                break
            queue, value = self._lifted(self._lift_waiting.popleft(), lifted)
            queue.put(value)

    def _smooth(self, item):
        frame, lifted = item
        tick = time.perf_counter()
        poses = [state.step(frame.timestamp_s, lifted.points[h], lifted.valid[h], lifted.sigma[h], lifted.calibrated,
                            int(lifted.revision[h]))
                 for h, state in enumerate(self.hands)]
        self.latency.duration("smooth", time.perf_counter() - tick)
        self.latency.note("smooth", frame.captured)
        return [(self.queues["publish"], (frame, poses))]  # one item per frame: a drop loses both hands' messages

    def _publish(self, item):
        frame, poses = item
        for h, pose in enumerate(poses):
            now = time.monotonic()
            message = pose_message(h, frame, pose, now - frame.captured, self.settings.ros.frame_id)
            for sink in self.sinks:
                sink.publish(message, frame, pose)
            with self._lock:
                self.published[message["hand"]] += 1
        now = time.monotonic()
        self.latency.note("published", frame.captured, now)
        with self._lock:
            self._last_publish = now
        return ()

    # ------------------------------------------------------------------ run
    def run(self) -> LiveResult:
        torch.set_num_threads(self.settings.pipeline.torch_threads)
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(self.settings.pipeline.switch_interval_s)  # restored at the end of the run
        try:
            return self._run()
        finally:
            sys.setswitchinterval(switch_interval)

    def _run(self) -> LiveResult:
        from .hand_state import warm_up_solver

        warm_up_solver()  # before the first frame is captured
        if self.lift.compiles and self.settings.pipeline.print_every_s > 0:
            print("live: compiling the online fit for its window (once per process; 20-60 s the first time)",
                  file=sys.stderr, flush=True)
        self.lift.warm_up()
        work = {"detect": self._detect, "lift": self._lift, "smooth": self._smooth, "publish": self._publish}
        finish = {"lift": self._lift_finish}
        threads = {name: Stage(name, self.queues[name], work[name],
                               downstream=(self.queues[after],) if after else (), finish=finish.get(name))
                   for name, after in zip(STAGE_NAMES, STAGE_NAMES[1:] + (None,))}
        for thread in threads.values():
            thread.start()
        capture = threading.Thread(target=self._capture, name="live-capture", daemon=True)
        capture.start()
        interrupted = False
        every = self.settings.pipeline.print_every_s
        try:
            last = time.monotonic()
            while threads["publish"].is_alive():
                time.sleep(0.05)
                if every and self.on_status is not None and time.monotonic() - last >= every:
                    last = time.monotonic()
                    self.on_status(self.status_line())
        except KeyboardInterrupt:
            interrupted = True
            self._stop.set()
            log.warning("interrupted: finishing the frames in flight")
        finally:
            self._stop.set()
            capture.join()
            for thread in threads.values():  # the end marker travels behind the last frame
                thread.join()
        errors = [f"{name}: {t.first_error} ({t.errors} frames)" for name, t in threads.items() if t.errors]
        recording = None
        if self.recording is not None:
            self.recording.close()
            recording = {"path": str(self.recording.path), **self.recording.counters()}
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as exc:  # noqa: BLE001
                errors.append(f"closing {sink.name}: {exc}")
        for closer in (getattr(self.keypoints, "close", None),):
            if closer is not None:
                closer()
        elapsed = (self._last_publish - self._first_capture) if self._last_publish and self._first_capture else 0.0
        reason = f"source error: {self._source_error}" if self._source_error else ("interrupted" if interrupted else "end of source")
        return LiveResult(
            frames=self.frames, published=dict(self.published),
            queues={name: q.counters() for name, q in self.queues.items()},
            latency=self.latency.summary(),
            sinks={sink.name: sink.counters() for sink in self.sinks},
            stage_errors={name: t.errors for name, t in threads.items()},
            stage_frames={name: t.processed for name, t in threads.items()},
            elapsed_s=elapsed,
            rate_hz={hand: (n / elapsed if elapsed > 0 else 0.0) for hand, n in self.published.items()},
            stop_reason=reason, recording=recording, errors=errors,
            identities={"swaps": self.identities.swaps, "duplicates_removed": self.identities.duplicates},
        )

    def status_line(self) -> str:
        dropped = {name: q.dropped for name, q in self.queues.items() if q.dropped}
        drops = ", ".join(f"{k} {v}" for k, v in dropped.items()) or "none"
        return (f"frames {self.frames}, sent left {self.published['left']} right {self.published['right']}, "
                f"dropped: {drops}; {self.latency.line()}")


def print_status(line: str) -> None:
    print(line, file=sys.stderr, flush=True)
