"""UDP sink: each pose message as one JSON line in one datagram (schema in :mod:`.messages`).

UDP because a late pose is worth nothing to a robot following the hand: nothing is resent and a
slow receiver never holds the pipeline up. A send error (no route, receiver's buffer full) is
counted, not raised.
"""

from __future__ import annotations

import socket

from .messages import encode


class UdpSink:
    """Sends messages to ``(host, port)``."""

    name = "udp"

    def __init__(self, host: str, port: int) -> None:
        self.address = (host, int(port))
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._socket = socket.socket(family, socket.SOCK_DGRAM)
        self.sent = self.errors = 0

    def publish(self, message: dict, frame=None, pose=None) -> None:
        try:
            self._socket.sendto(encode(message), self.address)
            self.sent += 1
        except OSError:
            self.errors += 1

    def close(self) -> None:
        self._socket.close()

    def counters(self) -> dict[str, int]:
        return {"sent": self.sent, "errors": self.errors}
