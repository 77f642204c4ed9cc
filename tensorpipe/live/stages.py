"""Stage threads joined by bounded queues that drop explicitly.

A live pipeline must never queue without bound: a stage slower than the camera would let the
latency grow for as long as the demonstration lasts. Each stage reads a :class:`DropQueue` of at
most ``size`` items. With ``when_full="drop"`` a full queue throws its *oldest* item away and
counts it (the freshest frame is what a robot following the hand needs); with ``"wait"`` the
producer waits for room, for a replay that must not lose frames (it then runs slower than real time).
"""

from __future__ import annotations

import collections
import logging
import threading
from typing import Any, Callable, Iterable

log = logging.getLogger(__name__)

#: put on a queue after the last item: the stage finishes and passes it on
END = object()


class DropQueue:
    """A bounded FIFO with explicit, counted drops.

    Attributes:
        name: the stage that reads it (counters, messages).
        offered, dropped: items put / thrown away because the queue was full.
        high_water: the most items it ever held.
    """

    def __init__(self, name: str, size: int, when_full: str = "drop") -> None:
        if size < 1:
            raise ValueError(f"queue {name}: size must be >= 1, got {size}")
        if when_full not in ("drop", "wait"):
            raise ValueError(f"queue {name}: when_full must be drop or wait, got {when_full!r}")
        self.name, self.size, self.when_full = name, size, when_full
        self._items: collections.deque = collections.deque()
        self._lock = threading.Condition()
        self.offered = self.dropped = self.high_water = 0
        self.on_drop: Callable[[Any], None] | None = None

    def put(self, item: Any) -> None:
        """Add ``item``; the end marker is never dropped and never waits."""
        dropped = None
        with self._lock:
            if item is not END:
                self.offered += 1
                if self.when_full == "wait":
                    while len(self._items) >= self.size:
                        self._lock.wait()
                elif len(self._items) >= self.size:
                    dropped = self._items.popleft()
                    self.dropped += 1
            self._items.append(item)
            if item is not END:
                self.high_water = max(self.high_water, len(self._items))
            self._lock.notify_all()
        if dropped is not None and self.on_drop is not None:
            self.on_drop(dropped)

    def get(self) -> Any:
        with self._lock:
            while not self._items:
                self._lock.wait()
            item = self._items.popleft()
            self._lock.notify_all()
            return item

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"offered": self.offered, "dropped": self.dropped, "high_water": self.high_water}


class Stage(threading.Thread):
    """A thread that takes items from ``inbox``, runs ``work`` on each and sends what it returns on.

    ``work(item)`` returns an iterable of ``(queue, item)`` pairs to put (nothing = the item ends
    here). An exception in ``work`` is logged with the stage's name and counted; the stage goes on
    with the next item (one bad frame must not stop the stream). After the end marker it calls
    ``finish`` (if any) and puts the marker on every queue in ``downstream``.
    """

    def __init__(self, name: str, inbox: DropQueue, work: Callable[[Any], Iterable[tuple[DropQueue, Any]]],
                 downstream: Iterable[DropQueue] = (), finish: Callable[[], None] | None = None,
                 setup: Callable[[], None] | None = None) -> None:
        super().__init__(name=f"live-{name}", daemon=True)
        self.stage, self.inbox, self.work = name, inbox, work
        self.downstream, self.finish, self.setup = tuple(downstream), finish, setup
        self.processed = self.errors = 0
        self.first_error: str | None = None

    def run(self) -> None:
        if self.setup is not None:
            self.setup()
        while True:
            item = self.inbox.get()
            if item is END:
                break
            try:
                outputs = self.work(item) or ()
                for queue, value in outputs:
                    queue.put(value)
                self.processed += 1
            except Exception as exc:  # noqa: BLE001 - a failing frame is reported, the stream goes on
                self.errors += 1
                if self.first_error is None:
                    self.first_error = f"{type(exc).__name__}: {exc}"
                log.warning("live stage %s: %s: %s", self.stage, type(exc).__name__, exc, exc_info=self.errors == 1)
        try:
            if self.finish is not None:
                self.finish()
        finally:
            for queue in self.downstream:
                queue.put(END)
