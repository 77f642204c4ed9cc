"""The live pose message: one JSON object per hand per frame (UDP JSON lines, README "Live").

Schema ``handtraj.live.pose/1`` (every key always present; ``null`` where not known)::

    schema        "handtraj.live.pose/1"
    hand          "left" | "right" (the person's real hand)
    frame         running frame number of this live run (0, 1, ...; gaps = frames dropped before lifting)
    t             capture time on the camera's clock (replay: the session's timestamps), seconds
    stamp         the same moment on the sender's wall clock, Unix seconds (for a robot's clock)
    valid         true when position and orientation were measured this frame
    position      [x, y, z] metres, camera frame (OpenCV: x right, y down, z forward), causally filtered
    quaternion    [w, x, y, z] unit, w FIRST (ROS and scipy are x, y, z, w): the hand axes
                  (README "Hand frame") as the columns of R in the camera frame
    aperture      thumb-tip to index-tip distance, metres (filtered)
    grasp         true = closed (hysteresis: below gripper.close_m, open again above gripper.open_m)
    calibrated    the person's bone lengths are in use (false: the table hand, before fit.calibration_frames)
    frame_id      "camera"
    latency_ms    capture to the message being sent, milliseconds

``position``, ``quaternion``, ``aperture`` and ``grasp`` are ``null`` whenever ``valid`` is false;
``aperture`` / ``grasp`` also where a fingertip was not seen.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time

SCHEMA = "handtraj.live.pose/1"
HAND_NAMES = ("left", "right")
KEYS = ("schema", "hand", "frame", "t", "stamp", "valid", "position", "quaternion", "aperture", "grasp",
        "calibrated", "frame_id", "latency_ms")


def _finite(values):
    if values is None:
        return None
    values = [float(v) for v in values]
    return values if all(math.isfinite(v) for v in values) else None


def pose_message(hand: int, frame, pose, latency_s: float, frame_id: str = "camera") -> dict:
    """The message of ``pose`` (:class:`~.hand_state.HandPose`) of ``hand`` in ``frame`` (:class:`~.sources.CapturedFrame`)."""
    position, quaternion = _finite(pose.position), _finite(pose.quaternion)
    valid = bool(pose.valid and position is not None and quaternion is not None)
    aperture = pose.aperture if valid and pose.aperture is not None and math.isfinite(pose.aperture) else None
    return {
        "schema": SCHEMA, "hand": HAND_NAMES[hand], "frame": int(frame.sequence), "t": float(frame.timestamp_s),
        "stamp": float(frame.wall_time), "valid": valid,
        "position": position if valid else None, "quaternion": quaternion if valid else None,
        "aperture": aperture, "grasp": bool(pose.grasp) if aperture is not None and pose.grasp is not None else None,
        "calibrated": bool(pose.calibrated), "frame_id": frame_id, "latency_ms": round(1e3 * latency_s, 3),
    }


def encode(message: dict) -> bytes:
    """One JSON line (UTF-8, ``\\n``-terminated, no NaN: ``allow_nan=False`` refuses one)."""
    return (json.dumps(message, separators=(",", ":"), allow_nan=False) + "\n").encode()


def check_message(message: dict) -> None:
    """Raise ``ValueError`` naming the key when ``message`` does not follow the schema (receivers, tests)."""
    missing = [k for k in KEYS if k not in message]
    if missing:
        raise ValueError(f"live message lacks {missing}")
    if message["schema"] != SCHEMA or message["hand"] not in HAND_NAMES:
        raise ValueError(f"live message: schema {message['schema']!r} / hand {message['hand']!r}")
    if message["valid"]:
        if len(message["position"]) != 3 or len(message["quaternion"]) != 4:
            raise ValueError("live message: position needs 3 numbers, quaternion 4")
        if abs(math.fsum(q * q for q in message["quaternion"]) - 1.0) > 1e-6:
            raise ValueError(f"live message: quaternion {message['quaternion']} is not unit")
    elif any(message[k] is not None for k in ("position", "quaternion", "aperture", "grasp")):
        raise ValueError("live message: an invalid pose must leave position, quaternion, aperture, grasp null")


class PoseReceiver:
    """Collect the JSON lines sent to a UDP port, on a thread (a minimal receiver of this schema).

    ``PoseReceiver()`` binds a free loopback port (``.port``); ``close()`` waits briefly for the
    last datagrams, stops, and returns the messages decoded, in arrival order. A receive buffer of
    ``buffer_bytes`` keeps bursts of datagrams from being dropped by the kernel.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, buffer_bytes: int | None = None) -> None:
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if buffer_bytes is not None:
            self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, buffer_bytes)
        self.socket.bind((host, port))
        self.socket.settimeout(0.2)
        self.port = self.socket.getsockname()[1]
        self.lines: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.lines.append(self.socket.recv(65536))
            except socket.timeout:
                continue

    def close(self, linger_s: float = 0.3) -> list[dict]:
        time.sleep(linger_s)
        self._stop.set()
        self._thread.join()
        self.socket.close()
        return [json.loads(line) for line in self.lines]
