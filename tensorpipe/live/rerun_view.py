"""Optional live Rerun view: the hand poses as transforms with their axes, the position trail.

``--rerun`` spawns (or connects to) a Rerun viewer; ``--rerun-save FILE.rrd`` writes a recording
instead. Needs the ``rerun-sdk`` package (extra ``viz``). Entities live under ``live/<hand>``, on
the timeline ``capture`` (seconds of the camera clock); the camera frame is the view's frame
(OpenCV: x right, y down, z forward).
"""

from __future__ import annotations

AXIS_LENGTH_M = 0.05


class RerunSink:
    name = "rerun"

    def __init__(self, save: str | None = None) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream("handtraj_live")
        if save:
            self.rec.save(save)
        else:
            self.rec.spawn()
        self.rec.log("live", rr.ViewCoordinates.RDF, static=True)  # x right, y down, z forward
        self.sent = 0

    def publish(self, message: dict, frame=None, pose=None) -> None:
        rr = self.rr
        self.rec.set_time("capture", duration=float(message["t"]))
        path = f"live/{message['hand']}"
        if not message["valid"]:
            self.rec.log(path, rr.Clear(recursive=True))
            return
        qw, qx, qy, qz = message["quaternion"]
        self.rec.log(path, rr.Transform3D(translation=message["position"], quaternion=rr.Quaternion(xyzw=[qx, qy, qz, qw])))
        self.rec.log(f"{path}/axes", rr.Arrows3D(vectors=[[AXIS_LENGTH_M, 0, 0], [0, AXIS_LENGTH_M, 0], [0, 0, AXIS_LENGTH_M]],
                                                colors=[[230, 40, 40], [40, 200, 40], [40, 90, 230]]))
        if message["aperture"] is not None:
            self.rec.log(f"live/aperture/{message['hand']}", rr.Scalars(message["aperture"]))
        self.sent += 1

    def close(self) -> None:
        self.rec.flush()

    def counters(self) -> dict[str, int]:
        return {"sent": self.sent}
