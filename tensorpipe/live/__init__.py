"""``tensorpipe live``: hand poses streamed while the person demonstrates.

capture (:mod:`.sources`) -> 2D keypoints and the depth at them (:mod:`.detection`) -> per hand the
online lifting fit, the causal filter, the palm frame and the gripper (:mod:`.hand_state`) -> sinks
(:mod:`.udp`, :mod:`.ros`, :mod:`.rerun_view`), each stage on its own thread behind a bounded queue
that drops explicitly (:mod:`.stages`), latency from the capture time per stage (:mod:`.latency`),
optionally recording the frames as ``record`` does (:mod:`.recording`); :mod:`.pipeline` wires them.

Nothing heavy is imported here: the command's start-up cost is paid by the stages it uses.
"""
