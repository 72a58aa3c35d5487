"""Logs as other tools write them, made with the `mcap`, `mcap-protobuf-support` and `mcap-ros2-support`
writers directly (never the project's own writer), with a known ground truth to check ingest against.

A drive is a constant-turn arc (`Arc`, yaw crossing +-pi) logged as ROS 2 (sensor_msgs CompressedImage,
tf2_msgs TFMessage on /tf + /tf_static, nav_msgs Odometry, geometry_msgs PoseStamped) or as foxglove
protobuf (CompressedImage, PoseInFrame, FrameTransforms). Every camera frame is unique noise, so a
window's image bytes say exactly which frame it picked. Also used by bench/ingest.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

CAMERAS = ("cross_left", "front_wide", "cross_right", "front_tele")
START_NS = 1_717_000_000_123_000_000
ROS2_CAMERAS = {c: f"/sensors/{c}/image_raw/compressed" for c in CAMERAS}
# ingest.topics for ROS 2 logs with the pose on TF (write_ros2(pose="tf"), write_ros2_copy)
ROS2_TF_TOPICS = {
    "cameras": ROS2_CAMERAS,
    "pose": {
        "topic": "/tf",
        "kind": "transform",
        "world_frame": "map",
        "vehicle_frame": "base_link",
        "static_topic": "/tf_static",
    },
}

_SEP = "\n" + "=" * 80 + "\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
_VEC = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
_QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"
_POSE = "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation"
MSGDEFS = {
    "sensor_msgs/msg/CompressedImage": _SEP.join(
        ["std_msgs/Header header\nstring format\nuint8[] data", _HEADER]
    ),
    "tf2_msgs/msg/TFMessage": _SEP.join(
        [
            "geometry_msgs/TransformStamped[] transforms",
            "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
            "geometry_msgs/Transform transform",
            _HEADER,
            "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n"
            "geometry_msgs/Quaternion rotation",
            _VEC,
            _QUAT,
        ]
    ),
    "nav_msgs/msg/Odometry": _SEP.join(
        [
            "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
            "geometry_msgs/TwistWithCovariance twist",
            _HEADER,
            "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance",
            "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\nfloat64[36] covariance",
            "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
            _POSE,
            _POINT,
            _QUAT,
            _VEC,
        ]
    ),
    "geometry_msgs/msg/PoseStamped": _SEP.join(
        ["std_msgs/Header header\ngeometry_msgs/Pose pose", _HEADER, _POSE, _POINT, _QUAT]
    ),
}


@dataclass(frozen=True)
class Arc:
    """The vehicle frame's true pose in the world frame: a constant-speed, constant-turn arc."""

    speed: float = 15.0
    yaw_rate: float = 0.06
    yaw0: float = 2.8  # so the yaw crosses +pi after ~5.7 s
    x0: float = 120.0
    y0: float = -40.0

    def at(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) x, y, yaw at t seconds after START_NS."""
        t = np.asarray(t, dtype=float)
        yaw = self.yaw0 + self.yaw_rate * t
        r = self.speed / self.yaw_rate
        x = self.x0 + r * (np.sin(yaw) - math.sin(self.yaw0))
        y = self.y0 - r * (np.cos(yaw) - math.cos(self.yaw0))
        return np.stack([x, y, (yaw + np.pi) % (2 * np.pi) - np.pi], axis=1)


def frames(n: int, seed: int, png: bool = False, size: tuple[int, int] = (16, 12)) -> dict[str, list[bytes]]:
    """n unique noise images per camera (16x12 unless `size` says otherwise), JPEG or PNG."""
    rng = np.random.default_rng(seed)
    ext = ".png" if png else ".jpg"
    return {
        c: [
            cv2.imencode(ext, rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))[1].tobytes()
            for _ in range(n)
        ]
        for c in CAMERAS
    }


def compose(a, b):
    """(x, y, yaw) a * b, planar."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2])


def inverse(a):
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-(c * a[0] + s * a[1]), s * a[0] - c * a[1], -a[2])


def quat(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def _ros_stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _tf(ns: int, parent: str, child: str, x: float, y: float, yaw: float, z: float = 0.0) -> dict:
    return {
        "header": {"stamp": _ros_stamp(ns), "frame_id": parent},
        "child_frame_id": child,
        "transform": {"translation": {"x": x, "y": y, "z": z}, "rotation": quat(yaw)},
    }


@dataclass
class Drive:
    """What a foreign log holds: the camera frames and their stamps, for checking the windows."""

    duration_s: float = 12.0
    camera_offset_s: float = 0.0  # camera clock phase against the pose stream
    seed: int = 0
    png: bool = False
    arc: Arc = field(default_factory=Arc)
    frame_size: tuple[int, int] = (16, 12)

    def __post_init__(self):
        self.n = int(round(self.duration_s * 10))
        self.images = frames(self.n, self.seed, self.png, self.frame_size)
        self.camera_ns = START_NS + np.rint((self.camera_offset_s + np.arange(self.n) * 0.1) * 1e9).astype(
            np.int64
        )

    @property
    def camera_start_ns(self) -> int:
        return int(self.camera_ns[0])


def write_ros2(path, drive: Drive, pose: str = "tf", *, metadata: dict | None = None,
               chunk_size: int = 1 << 20, **kwargs) -> None:
    """A ROS 2 MCAP (mcap-ros2-support's writer) of `ros2_messages(drive, pose, **kwargs)`."""
    _write_ros2_messages(path, ros2_messages(drive, pose, **kwargs), metadata, chunk_size)


def quat3(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> dict:
    """The quaternion of ZYX Euler angles: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return {
        "x": sr * cp * cy - cr * sp * sy,
        "y": cr * sp * cy + sr * cp * sy,
        "z": cr * cp * sy - sr * sp * cy,
        "w": cr * cp * cy + sr * sp * sy,
    }


def ros2_messages(
    drive: Drive,
    pose: str = "tf",
    *,
    hz: float = 20.0,
    camera_latency_s: float = 0.12,
    world: str = "map",
    vehicle: str = "base_link",
    tf_frames=None,
    repeat_stamp_at: int | None = None,
    drift=None,
    drift_hz: float = 1.0,
    lift=None,
) -> list[tuple[int, str, str, dict]]:
    """[(log_time, topic, datatype, message dict)] of a ROS 2 drive: four CompressedImage topics and the ego
    pose as `pose`: "tf" (map->odom drifting slowly, odom->base_link at `hz`, sensor mounts on /tf_static, a
    trailer articulation on /tf), "odometry" (/odom, nav_msgs) or "pose" (/localization/pose, PoseStamped).
    Camera log_time lags its header stamp by camera_latency_s; pose log_time by 2 ms. tf_frames=(world, odom,
    vehicle) renames the TF tree. repeat_stamp_at: that pose repeats the previous one's stamp with other
    values (a recorder clock fault). drift: t -> (x, y, yaw) of map->odom (default: linear in t), published
    at drift_hz. lift: t -> (z, pitch, roll) of the vehicle (default: flat), its x, y, yaw unchanged.
    """
    rng = np.random.default_rng(drive.seed + 1)
    msgs = []  # (log_time, topic, datatype, message)
    for cam in CAMERAS:
        for k, ns in enumerate(drive.camera_ns):
            fmt = "png" if drive.png else "jpeg"
            msg = {
                "header": {"stamp": _ros_stamp(int(ns)), "frame_id": f"{cam}_optical"},
                "format": fmt,
                "data": drive.images[cam][k],
            }
            lt = int(ns + camera_latency_s * 1e9 + rng.integers(0, 5_000_000))
            msgs.append((lt, ROS2_CAMERAS[cam], "sensor_msgs/msg/CompressedImage", msg))
    stamps = START_NS + np.rint(np.arange(int(drive.duration_s * hz) + 1) / hz * 1e9).astype(np.int64)
    truth = drive.arc.at((stamps - START_NS) / 1e9)
    if repeat_stamp_at is not None:
        stamps[repeat_stamp_at] = stamps[repeat_stamp_at - 1]
    w, o, v = tf_frames or (world, "odom", vehicle)
    drift = drift or (lambda t: (3.0 + 0.05 * t, -2.0 + 0.02 * t, 0.3 + 0.002 * t))
    every = int(round(hz / drift_hz))
    for n, (ns, p) in enumerate(zip(stamps, truth, strict=True)):
        ns = int(ns)
        lt = ns + 2_000_000
        t = (ns - START_NS) / 1e9
        z, pitch, roll = lift(t) if lift is not None else (0.0, 0.0, 0.0)
        if pose == "tf":
            d = drift(t)  # map->odom
            local = compose(inverse(d), tuple(p))  # odom->base_link such that map->base_link = p
            ego = _tf(ns, o, v, *local, z=z)
            ego["transform"]["rotation"] = quat3(local[2], pitch, roll)
            tfs = [ego, _tf(ns, v, "trailer", -0.3, 0.0, 0.1 * math.sin(t))]
            if n % every == 0:  # map->odom at drift_hz, in its own message
                msgs.append((lt, "/tf", "tf2_msgs/msg/TFMessage", {"transforms": [_tf(ns, w, o, *d)]}))
            msgs.append((lt, "/tf", "tf2_msgs/msg/TFMessage", {"transforms": tfs}))
        elif pose == "odometry":
            msgs.append(
                (
                    lt,
                    "/odom",
                    "nav_msgs/msg/Odometry",
                    {
                        "header": {"stamp": _ros_stamp(ns), "frame_id": world},
                        "child_frame_id": vehicle,
                        "pose": {
                            "pose": {
                                "position": {"x": p[0], "y": p[1], "z": z},
                                "orientation": quat3(p[2], pitch, roll),
                            },
                            "covariance": [0.0] * 36,
                        },
                        "twist": {
                            "twist": {
                                "linear": {"x": drive.arc.speed, "y": 0.0, "z": 0.0},
                                "angular": {"x": 0.0, "y": 0.0, "z": drive.arc.yaw_rate},
                            },
                            "covariance": [0.0] * 36,
                        },
                    },
                )
            )
        else:
            msgs.append(
                (
                    lt,
                    "/localization/pose",
                    "geometry_msgs/msg/PoseStamped",
                    {
                        "header": {"stamp": _ros_stamp(ns), "frame_id": world},
                        "pose": {
                            "position": {"x": p[0], "y": p[1], "z": z},
                            "orientation": quat3(p[2], pitch, roll),
                        },
                    },
                )
            )
    if pose == "tf":
        mounts = [
            _tf(START_NS, v, f"{c}_optical", 1.5 + i, 0.4 * (i - 1.5), 0.5 * (i - 1.5), z=2.7)
            for i, c in enumerate(CAMERAS)
        ]
        msgs.append((START_NS, "/tf_static", "tf2_msgs/msg/TFMessage", {"transforms": mounts}))
    return msgs


def _write_ros2_messages(path, msgs, metadata: dict | None, chunk_size: int) -> None:
    """[(log_time, topic, datatype, message dict)] -> a ROS 2 MCAP, in log_time order (as recorded)."""
    with open(path, "wb") as f:
        writer = Ros2Writer(f, chunk_size=chunk_size)
        schemas = {name: writer.register_msgdef(name, text) for name, text in MSGDEFS.items()}
        if metadata is not None:
            writer.add_metadata("scenario", metadata)
        for lt, topic, datatype, msg in sorted(msgs, key=lambda m: m[0]):
            writer.write_message(topic, schemas[datatype], msg, log_time=lt, publish_time=lt)
        writer.finish()


def _pb_stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _pb_pose(p) -> Pose:
    q = quat(p[2])
    return Pose(position=Vector3(x=p[0], y=p[1], z=0.0), orientation=Quaternion(**q))


def write_foxglove(
    path,
    drive: Drive,
    pose: str = "pose_in_frame",
    *,
    metadata: dict | None = None,
    log_jitter_s: float = 0.0,
    frame_id: str = "world",
    hz: float = 10.0,
) -> None:
    """A foxglove protobuf MCAP: four CompressedImage topics and the ego pose as "pose_in_frame"
    (/ego/pose, frame_id `frame_id`) or "transforms" (/tf, FrameTransforms: world->base_link together
    with sensor mounts and another vehicle, world->lead_car, in every message). log_jitter_s: uniform
    receive-time jitter of every message's log_time (more than half a period: log order != stamp order),
    header stamps exact.
    """
    rng = np.random.default_rng(drive.seed + 2)

    def log_time(ns: int) -> int:
        return int(ns + rng.uniform(0, log_jitter_s) * 1e9) if log_jitter_s else int(ns)

    msgs = []
    for cam in CAMERAS:
        for k, ns in enumerate(drive.camera_ns):
            msg = CompressedImage(
                timestamp=_pb_stamp(int(ns)),
                frame_id=cam,
                data=drive.images[cam][k],
                format="png" if drive.png else "jpeg",
            )
            msgs.append((log_time(int(ns)), f"/camera/{cam}/compressed", msg))
    stamps = START_NS + np.rint(np.arange(int(drive.duration_s * hz) + 1) / hz * 1e9).astype(np.int64)
    for ns, p in zip(stamps, drive.arc.at((stamps - START_NS) / 1e9), strict=True):
        ns = int(ns)
        if pose == "pose_in_frame":
            msg = PoseInFrame(timestamp=_pb_stamp(ns), frame_id=frame_id, pose=_pb_pose(p))
            msgs.append((log_time(ns), "/ego/pose", msg))
        else:

            def tf(parent, child, x, y, yaw, ns=ns):
                q = quat(yaw)
                return FrameTransform(
                    timestamp=_pb_stamp(ns),
                    parent_frame_id=parent,
                    child_frame_id=child,
                    translation=Vector3(x=x, y=y, z=0.0),
                    rotation=Quaternion(**q),
                )

            lead = compose(tuple(p), (40.0, 3.5, 0.0))
            mounts = [tf("base_link", f"{c}_optical", 1.0 + i, 0.0, 0.4 * i) for i, c in enumerate(CAMERAS)]
            transforms = [
                tf("world", "lead_car", *lead),
                *mounts[:2],
                tf("world", "base_link", *p),
                *mounts[2:],
            ]
            msgs.append((log_time(ns), "/tf", FrameTransforms(transforms=transforms)))
    msgs.sort(key=lambda m: m[0])
    with open(path, "wb") as f:
        writer = ProtobufWriter(f)
        if metadata is not None:
            writer.add_metadata("scenario", metadata)
        for lt, topic, msg in msgs:
            writer.write_message(topic, msg, log_time=lt, publish_time=lt)
        writer.finish()


def write_ros2_copy(log, path, map_to_odom=(3.0, -2.0, 0.3), chunk_size: int = 1 << 20) -> None:
    """The drive of a `RawLog` (any reader's output) as a ROS 2 MCAP with the topics of `ROS2_TF_TOPICS`:
    the same camera bytes and stamps, the pose as /tf odom->base_link under a static map->odom on
    /tf_static, and the scenario metadata record."""
    _write_ros2_messages(path, ros2_copy_messages(log, map_to_odom), dict(log.metadata), chunk_size)


def ros2_copy_messages(log, map_to_odom=(3.0, -2.0, 0.3)) -> list[tuple[int, str, str, dict]]:
    """The messages of `write_ros2_copy` ([(log_time, topic, datatype, message dict)])."""
    msgs = []
    for cam in CAMERAS:
        for t, data in zip(log.camera_t[cam], log.camera_jpeg[cam], strict=True):
            ns = log.t0_ns + int(round(t * 1e9))
            msg = {"header": {"stamp": _ros_stamp(ns), "frame_id": cam}, "format": "jpeg", "data": data}
            msgs.append((ns, ROS2_CAMERAS[cam], "sensor_msgs/msg/CompressedImage", msg))
    back = inverse(map_to_odom)
    for t, p in zip(log.pose_t, log.pose, strict=True):
        ns = log.t0_ns + int(round(t * 1e9))
        tf = _tf(ns, "odom", "base_link", *compose(back, tuple(p)))
        msgs.append((ns, "/tf", "tf2_msgs/msg/TFMessage", {"transforms": [tf]}))
    static = {"transforms": [_tf(log.t0_ns, "map", "odom", *map_to_odom)]}
    msgs.append((log.t0_ns, "/tf_static", "tf2_msgs/msg/TFMessage", static))
    return msgs
