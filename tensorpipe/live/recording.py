"""Record the live frames to a session folder while streaming, the way ``tensorpipe record`` writes it.

The frames go through :class:`~handtraj.tensorpipe.session.SessionWriter` (the same format, the
same crash safety: every file renamed into place, ``frames.csv`` appended per frame, the manifest
rewritten atomically) on writer threads behind their own bounded queue, so a slow disk never
holds up the poses: a frame the disk cannot take is dropped and counted (``offered`` / ``written``
/ ``dropped`` in the manifest, as ``record``). Depth is stored as the source gives it (uint16 mm
from a Kinect, so lossless); colour as JPG of ``record.yaml``'s quality.
"""

from __future__ import annotations

import logging
import threading

from .stages import END, DropQueue

log = logging.getLogger(__name__)


class RecordingSink:
    """Frames -> a new session folder at ``path`` (never an existing one: ``SessionExistsError``)."""

    def __init__(self, path, camera, nominal_rate_hz: float, depth_unit: str, device_info: dict,
                 queue_size: int = 90, writers: int = 2) -> None:
        from handtraj.tensorpipe.record.settings import load_record_settings
        from handtraj.tensorpipe.session import SessionWriter

        settings = load_record_settings()
        self.writer = SessionWriter(path, camera, nominal_rate_hz=nominal_rate_hz, depth_unit=depth_unit,
                                    device=device_info, frames_per_folder=settings.session.frames_per_folder,
                                    fsync=settings.session.fsync, jpeg_quality=settings.session.jpeg_quality,
                                    extra={"recorded_by": "tensorpipe live"})
        self.path = self.writer.path
        self.queue = DropQueue("record", queue_size, "drop")
        self._lock = threading.Lock()
        self.written = self.write_errors = 0
        self.first_error: str | None = None
        self._threads = [threading.Thread(target=self._write, name=f"live-record-{i}", daemon=True) for i in range(writers)]
        for thread in self._threads:
            thread.start()

    def offer(self, frame) -> None:
        if frame.rgb is None:
            raise ValueError("recording needs the colour frames")
        self.queue.put(frame)

    def _write(self) -> None:
        while True:
            frame = self.queue.get()
            if frame is END:
                self.queue.put(END)  # for the other writer threads
                return
            try:
                self.writer.write_frame(frame.rgb, frame.raw_depth, frame.timestamp_s, index=frame.sequence)
                with self._lock:
                    self.written += 1
            except Exception as exc:  # noqa: BLE001 - a full disk: counted, the stream goes on
                with self._lock:
                    self.write_errors += 1
                    if self.first_error is None:
                        self.first_error = f"frame {frame.sequence}: {exc}"
                        log.warning("recording %s: %s", self.path, self.first_error)

    def counters(self) -> dict[str, int]:
        q = self.queue.counters()
        return {"offered": q["offered"], "written": self.written,
                "dropped": q["dropped"] + self.write_errors, "write_errors": self.write_errors}

    def close(self) -> None:
        self.queue.put(END)
        for thread in self._threads:
            thread.join()
        self.writer.close(clean=self.write_errors == 0, counters=self.counters())
