"""Decoded camera and pose messages, foxglove protobuf or ROS 2, as plain stamped values.

`schema_name` normalizes a schema's name ("sensor_msgs/CompressedImage" -> "sensor_msgs/msg/CompressedImage");
`image_of` and `transforms_of` read the fields the reader needs from a decoded message of one of the
schemas in `truckvla.logs.topics` (CAMERA_SCHEMAS, POSE_KINDS). A stamp of 0 means "unset".

The two ROS 2 messages every frame and pose of a bag comes in, sensor_msgs/msg/CompressedImage and
tf2_msgs/msg/TFMessage, have a direct CDR reader (`CDR_READERS`, little-endian CDR as rosbag2 records
it) straight into `Image` / [`Transform`]: the generic decoder (mcap-ros2-support) builds an object per
nested field, which made ROS 2 logs the slow kind to ingest. Anything else, or a payload the direct
reader does not take, goes through the generic decoder.
"""

from __future__ import annotations

import struct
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
    if isinstance(msg, Image):  # read directly from its CDR bytes
        return msg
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
        if isinstance(msg, list):  # read directly from its CDR bytes
            return msg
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


_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_POSE7 = struct.Struct("<7d")
CDR_LE = b"\x00\x01"  # the encapsulation of little-endian plain CDR (what rosbag2 records)


def _cdr_string(b, pos: int) -> tuple[str, int]:
    pos += -pos % 4
    (n,) = _U32.unpack_from(b, pos)
    end = pos + 4 + n
    if n == 0 or end > len(b):
        raise ValueError("bad CDR string")
    return bytes(b[pos + 4 : end - 1]).decode(), end


def cdr_compressed_image(data: bytes) -> Image:
    """sensor_msgs/msg/CompressedImage from CDR: header (stamp, frame_id), format, data."""
    if data[:2] != CDR_LE:
        raise ValueError("not little-endian plain CDR")
    b = memoryview(data)[4:]
    sec, nanosec = _TIME.unpack_from(b, 0)
    _, pos = _cdr_string(b, 8)
    fmt, pos = _cdr_string(b, pos)
    pos += -pos % 4
    (n,) = _U32.unpack_from(b, pos)
    if pos + 4 + n > len(b):
        raise ValueError("CompressedImage data runs past the message")
    return Image(sec * 1_000_000_000 + nanosec, fmt, bytes(b[pos + 4 : pos + 4 + n]))


def cdr_tf_message(data: bytes) -> list[Transform]:
    """tf2_msgs/msg/TFMessage from CDR: every TransformStamped as a Transform."""
    if data[:2] != CDR_LE:
        raise ValueError("not little-endian plain CDR")
    b = memoryview(data)[4:]
    (count,) = _U32.unpack_from(b, 0)
    pos, out = 4, []
    for _ in range(count):
        pos += -pos % 4
        sec, nanosec = _TIME.unpack_from(b, pos)
        parent, pos = _cdr_string(b, pos + 8)
        child, pos = _cdr_string(b, pos)
        pos += -pos % 8
        values = _POSE7.unpack_from(b, pos)
        pos += 56
        out.append(Transform(sec * 1_000_000_000 + nanosec, parent, child, *values))
    return out


CDR_READERS = {
    "sensor_msgs/msg/CompressedImage": cdr_compressed_image,
    "tf2_msgs/msg/TFMessage": cdr_tf_message,
}
