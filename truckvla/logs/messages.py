"""Decoded camera and pose messages, foxglove protobuf or ROS 2, as plain stamped values.

`schema_name` normalizes a schema's name ("sensor_msgs/CompressedImage" -> "sensor_msgs/msg/CompressedImage");
`image_of` and `transforms_of` read the fields the reader needs from a decoded message of one of the
schemas in `truckvla.logs.topics` (CAMERA_SCHEMAS, POSE_KINDS). A stamp of 0 means "unset".
"""

from __future__ import annotations

from typing import NamedTuple


class Image(NamedTuple):
    stamp_ns: int
    format: str  # as logged ("jpeg", "png", "rgb8; jpeg compressed bgr8", ...)
    data: bytes


class Transform(NamedTuple):
    """The pose of `child` in `parent` (for a pose-kind message, child is "" = the vehicle)."""

    stamp_ns: int
    parent: str
    child: str
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float


def schema_name(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def proto_stamp_ns(msg) -> int:
    if not msg.HasField("timestamp"):
        return 0
    return int(msg.timestamp.seconds) * 1_000_000_000 + int(msg.timestamp.nanos)


def _ros_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pose(stamp: int, parent: str, child: str, p, q) -> Transform:
    return Transform(stamp, parent, child, p.x, p.y, p.z, q.x, q.y, q.z, q.w)


def image_of(msg, schema: str) -> Image:
    if schema == "foxglove.CompressedImage":
        return Image(proto_stamp_ns(msg), msg.format, msg.data)
    return Image(_ros_ns(msg.header), msg.format, bytes(msg.data))


def transforms_of(msg, schema: str) -> list[Transform]:
    """Every transform a pose message carries (empty for a PosesInFrame without poses)."""
    if schema == "foxglove.PoseInFrame":
        return [_pose(proto_stamp_ns(msg), msg.frame_id, "", msg.pose.position, msg.pose.orientation)]
    if schema == "foxglove.PosesInFrame":
        first = msg.poses[:1]
        return [_pose(proto_stamp_ns(msg), msg.frame_id, "", p.position, p.orientation) for p in first]
    if schema == "foxglove.Odometry":
        return [
            _pose(
                proto_stamp_ns(msg), msg.frame_id, msg.body_frame_id, msg.pose.position, msg.pose.orientation
            )
        ]
    if schema == "foxglove.FrameTransform":
        return [
            _pose(proto_stamp_ns(msg), msg.parent_frame_id, msg.child_frame_id, msg.translation, msg.rotation)
        ]
    if schema == "foxglove.FrameTransforms":
        return [
            _pose(proto_stamp_ns(tf), tf.parent_frame_id, tf.child_frame_id, tf.translation, tf.rotation)
            for tf in msg.transforms
        ]
    if schema == "geometry_msgs/msg/PoseStamped":
        return [_pose(_ros_ns(msg.header), msg.header.frame_id, "", msg.pose.position, msg.pose.orientation)]
    if schema == "nav_msgs/msg/Odometry":
        pose = msg.pose.pose
        return [
            _pose(
                _ros_ns(msg.header), msg.header.frame_id, msg.child_frame_id, pose.position, pose.orientation
            )
        ]
    if schema == "tf2_msgs/msg/TFMessage":
        return [
            _pose(
                _ros_ns(tf.header),
                tf.header.frame_id,
                tf.child_frame_id,
                tf.transform.translation,
                tf.transform.rotation,
            )
            for tf in msg.transforms
        ]
    raise ValueError(f"not a pose schema: {schema!r}")
