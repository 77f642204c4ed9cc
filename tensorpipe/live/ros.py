"""ROS 2 sink: ``geometry_msgs/PoseStamped`` per hand and a TF frame per hand, where ``rclpy`` is importable.

Topics ``/<topic_prefix>/left/pose`` and ``/<topic_prefix>/right/pose``; TF ``<frame_id>`` ->
``<child_prefix>left`` / ``<child_prefix>right``. ``header.stamp`` is the capture moment on the
sender's wall clock (the message's ``stamp``). ROS quaternions are x, y, z, w: converted here
from the project's w-first. Only valid poses are published (a PoseStamped has no validity field).
"""

from __future__ import annotations


def ros_available() -> bool:
    try:
        import rclpy  # noqa: F401
    except ImportError:
        return False
    return True


class RosSink:
    name = "ros"

    def __init__(self, node_name: str, topic_prefix: str, frame_id: str, child_prefix: str) -> None:
        import rclpy
        from geometry_msgs.msg import PoseStamped, TransformStamped

        try:
            from tf2_ros import TransformBroadcaster
        except ImportError:  # tf2_ros is a separate package: poses without TF
            TransformBroadcaster = None
        self._rclpy, self._pose_type, self._tf_type = rclpy, PoseStamped, TransformStamped
        self._owns_context = not rclpy.ok()
        if self._owns_context:
            rclpy.init()
        self.node = rclpy.create_node(node_name)
        self.frame_id, self.child_prefix = frame_id, child_prefix
        self.publishers = {hand: self.node.create_publisher(PoseStamped, f"/{topic_prefix}/{hand}/pose", 10)
                           for hand in ("left", "right")}
        self.tf = TransformBroadcaster(self.node) if TransformBroadcaster is not None else None
        self.sent = 0

    def publish(self, message: dict, frame=None, pose=None) -> None:
        if not message["valid"]:
            return
        from builtin_interfaces.msg import Time

        seconds = int(message["stamp"])
        stamp = Time(sec=seconds, nanosec=int(round((message["stamp"] - seconds) * 1e9)) % 1_000_000_000)
        (x, y, z), (qw, qx, qy, qz) = message["position"], message["quaternion"]
        msg = self._pose_type()
        msg.header.stamp, msg.header.frame_id = stamp, self.frame_id
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
        msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w = qx, qy, qz, qw
        self.publishers[message["hand"]].publish(msg)
        if self.tf is not None:
            tf = self._tf_type()
            tf.header.stamp, tf.header.frame_id = stamp, self.frame_id
            tf.child_frame_id = f"{self.child_prefix}{message['hand']}"
            tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = x, y, z
            tf.transform.rotation = msg.pose.orientation
            self.tf.sendTransform(tf)
        self.sent += 1

    def close(self) -> None:
        self.node.destroy_node()
        if self._owns_context:
            self._rclpy.shutdown()

    def counters(self) -> dict[str, int]:
        return {"sent": self.sent}
