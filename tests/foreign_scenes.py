"""A fleet's drive as its own tools write it: a ROS 2 bag written with `rosbags` (cameras, the ego pose
on /tf, tracked objects on /perception/tracks as vision_msgs/msg/Detection3DArray or Autoware's
autoware_perception_msgs/msg/TrackedObjects) and a Lanelet2 map
of its road written with `lanelet2`'s own writer (UTM projector at the map's origin), never the
project's writers. The road is straight; the ego truck holds lane 0's centre at constant speed.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from foreign_logs import CAMERAS, ROS2_CAMERAS, START_NS, frames
from lanelet2.core import AttributeMap, Lanelet, LaneletMap, LineString3d, Point3d
from lanelet2.io import Origin, write
from lanelet2.projection import UtmProjector
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

ORIGIN = (48.1351, 11.5820)  # lat, lon of the map frame's (0, 0) (UtmProjector: UTM less the origin)
TRACKS = "/perception/tracks"
TOPICS = {  # ingest.topics of the bag
    "cameras": ROS2_CAMERAS,
    "pose": {"topic": "/tf", "kind": "transform", "world_frame": "map", "vehicle_frame": "base_link"},
}
VISION_MSGS = {  # vision_msgs 4.x (ROS 2 Humble), not in rosbags' stores: registered from their text
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\n"
                                                "geometry_msgs/PoseWithCovariance pose",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size",
    "vision_msgs/msg/Detection3D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox3D bbox\nstring id",
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nvision_msgs/Detection3D[] detections",
}
AUTOWARE_MSGS = {  # autoware_perception_msgs (Autoware), registered from their text
    "autoware_perception_msgs/msg/ObjectClassification": "uint8 UNKNOWN=0\nuint8 CAR=1\nuint8 TRUCK=2\n"
        "uint8 BUS=3\nuint8 TRAILER=4\nuint8 MOTORCYCLE=5\nuint8 BICYCLE=6\nuint8 PEDESTRIAN=7\n"
        "uint8 label\nfloat32 probability",
    "autoware_perception_msgs/msg/Shape": "uint8 BOUNDING_BOX=0\nuint8 CYLINDER=1\nuint8 POLYGON=2\n"
        "uint8 type\ngeometry_msgs/Polygon footprint\ngeometry_msgs/Vector3 dimensions",
    "autoware_perception_msgs/msg/TrackedObjectKinematics": "uint8 UNAVAILABLE=0\nuint8 SIGN_UNKNOWN=1\n"
        "uint8 AVAILABLE=2\ngeometry_msgs/PoseWithCovariance pose_with_covariance\n"
        "geometry_msgs/TwistWithCovariance twist_with_covariance\n"
        "geometry_msgs/AccelWithCovariance acceleration_with_covariance\nuint8 orientation_availability\n"
        "bool is_stationary",
    "autoware_perception_msgs/msg/TrackedObject": "unique_identifier_msgs/UUID object_id\n"
        "float32 existence_probability\nautoware_perception_msgs/ObjectClassification[] classification\n"
        "autoware_perception_msgs/TrackedObjectKinematics kinematics\nautoware_perception_msgs/Shape shape",
    "autoware_perception_msgs/msg/TrackedObjects": "std_msgs/Header header\n"
        "autoware_perception_msgs/TrackedObject[] objects",
}
AUTOWARE_LABELS = {"car": 1, "truck": 2}  # ObjectClassification; a cone has no class (UNKNOWN)


@dataclass
class Road:
    """A straight 2-lane road: lane 0's right edge from `start` along `heading`."""

    start: tuple[float, float] = (1520.0, -830.0)
    heading: float = 0.4
    lane_width: float = 3.5
    n_lanes: int = 2
    length: float = 700.0

    def world(self, s, d) -> np.ndarray:
        s, d = np.asarray(s, dtype=float), np.asarray(d, dtype=float)
        c, n = math.cos(self.heading), math.sin(self.heading)
        return np.stack([self.start[0] + s * c - d * n, self.start[1] + s * n + d * c], -1)


@dataclass
class Agent:
    id: str
    cls: str
    size: tuple[float, float, float]
    s0: float
    d: float
    speed: float = 0.0


@dataclass
class FleetDrive:
    road: Road = field(default_factory=Road)
    duration_s: float = 14.0
    speed: float = 20.0
    s0: float = 60.0
    lane: int = 0
    agents: list[Agent] = field(default_factory=lambda: [
        Agent("17", "car", (4.6, 1.9, 1.5), 110.0, 5.25, 20.0),  # beside-ahead, lane 1, same speed
        Agent("23", "truck", (16.0, 2.6, 4.0), 290.0, 1.75, 20.0),  # far ahead in the ego's lane
        *(Agent(f"c{k}", "cone", (0.36, 0.36, 0.7), 200.0 + 10 * k, -0.8) for k in range(6)),  # shoulder
    ])
    tracks_frame: str = "map"
    tracks_kind: str = "detection3d"  # or "tracked_objects"

    @property
    def n(self) -> int:
        return int(round(self.duration_s * 10))

    def ego(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) drive-axle centre x, y, yaw."""
        xy = self.road.world(self.s0 + self.speed * t, (self.lane + 0.5) * self.road.lane_width)
        return np.concatenate([xy, np.full((len(t), 1), self.road.heading)], 1)


def _typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in {**VISION_MSGS, **AUTOWARE_MSGS}.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def write_bag(path: Path, drive: FleetDrive) -> Path:
    """The bag directory at `path`; returns its .mcap file (what ingest reads)."""
    store = _typestore()
    T = store.types
    images = frames(drive.n, seed=7)

    def stamp(ns):
        return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(ns, frame):
        return T["std_msgs/msg/Header"](stamp=stamp(ns), frame_id=frame)

    def pose(x, y, yaw, z=0.0):
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=z),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                          w=math.cos(yaw / 2)))

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        cams = {c: writer.add_connection(ROS2_CAMERAS[c], "sensor_msgs/msg/CompressedImage", typestore=store)
                for c in CAMERAS}
        tf = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        tracks_type = {"detection3d": "vision_msgs/msg/Detection3DArray",
                       "tracked_objects": "autoware_perception_msgs/msg/TrackedObjects"}[drive.tracks_kind]
        tracks = writer.add_connection(TRACKS, tracks_type, typestore=store)
        t = np.arange(drive.n) * 0.1
        ego = drive.ego(t)
        for k in range(drive.n):
            ns = START_NS + k * 100_000_000
            for c in CAMERAS:
                msg = T["sensor_msgs/msg/CompressedImage"](header=header(ns, f"{c}_optical"), format="jpeg",
                                                           data=np.frombuffer(images[c][k], dtype=np.uint8))
                writer.write(cams[c], ns, store.serialize_cdr(msg, msg.__msgtype__))
            x, y, yaw = ego[k]
            transform = T["geometry_msgs/msg/TransformStamped"](
                header=header(ns, "map"), child_frame_id="base_link",
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=0.0),
                    rotation=pose(0, 0, yaw).orientation))
            msg = T["tf2_msgs/msg/TFMessage"](transforms=[transform])
            writer.write(tf, ns, store.serialize_cdr(msg, msg.__msgtype__))
            detections, objects = [], []
            for n, a in enumerate(drive.agents):
                (ax, ay), = drive.road.world([a.s0 + a.speed * t[k]], [a.d])
                bbox = T["vision_msgs/msg/BoundingBox3D"](
                    center=pose(ax, ay, drive.road.heading, a.size[2] / 2),
                    size=T["geometry_msgs/msg/Vector3"](x=a.size[0], y=a.size[1], z=a.size[2]))
                hyp = T["vision_msgs/msg/ObjectHypothesisWithPose"](
                    hypothesis=T["vision_msgs/msg/ObjectHypothesis"](class_id=a.cls, score=0.9),
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=bbox.center, covariance=np.zeros(36)))
                detections.append(T["vision_msgs/msg/Detection3D"](
                    header=header(ns, drive.tracks_frame), results=[hyp], bbox=bbox, id=a.id))
                objects.append(_tracked_object(T, n, a, bbox))
            if drive.tracks_kind == "detection3d":
                msg = T["vision_msgs/msg/Detection3DArray"](header=header(ns, drive.tracks_frame),
                                                            detections=detections)
            else:
                msg = T["autoware_perception_msgs/msg/TrackedObjects"](header=header(ns, drive.tracks_frame),
                                                                       objects=objects)
            writer.write(tracks, ns, store.serialize_cdr(msg, msg.__msgtype__))
    return next(Path(path).glob("*.mcap"))


def _tracked_object(T, n: int, a: Agent, bbox):
    cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=bbox.center, covariance=np.zeros(36))
    zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    twist = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=a.speed, y=0.0, z=0.0),
                                          angular=zero), covariance=np.zeros(36))
    accel = T["geometry_msgs/msg/AccelWithCovariance"](
        accel=T["geometry_msgs/msg/Accel"](linear=zero, angular=zero), covariance=np.zeros(36))
    kinematics = T["autoware_perception_msgs/msg/TrackedObjectKinematics"](
        pose_with_covariance=cov, twist_with_covariance=twist, acceleration_with_covariance=accel,
        orientation_availability=2, is_stationary=a.speed == 0.0)
    label = T["autoware_perception_msgs/msg/ObjectClassification"](label=AUTOWARE_LABELS.get(a.cls, 0),
                                                                   probability=0.9)
    footprint = T["geometry_msgs/msg/Polygon"](points=[])
    shape = T["autoware_perception_msgs/msg/Shape"](type=0, footprint=footprint, dimensions=bbox.size)
    uuid = np.zeros(16, dtype=np.uint8)
    uuid[:2] = (n + 1, 0xA5)
    return T["autoware_perception_msgs/msg/TrackedObject"](
        object_id=T["unique_identifier_msgs/msg/UUID"](uuid=uuid), existence_probability=0.9,
        classification=[label], kinematics=kinematics, shape=shape)


def write_map(path: Path, road: Road, shift_m: float = 0.0, segment_m: float = 50.0) -> Path:
    """The road's Lanelet2 map (lanelets of `segment_m`, bounds sampled every 2 m), every point moved
    `shift_m` to the left of the road, written with lanelet2 through a UTM projector at ORIGIN."""
    out = LaneletMap()
    ids = iter(range(1, 1_000_000))
    s = np.arange(0.0, road.length + 1e-9, 2.0)
    cuts = list(range(0, len(s), int(segment_m / 2.0))) + [len(s) - 1]
    cuts = sorted(set(cuts))
    bounds = []
    for k in range(road.n_lanes + 1):
        xy = road.world(s, k * road.lane_width + shift_m)
        points = [Point3d(next(ids), float(x), float(y), 0.0) for x, y in xy]
        kind = {"type": "line_thin", "subtype": "dashed" if 0 < k < road.n_lanes else "solid"}
        bounds.append([LineString3d(next(ids), points[i:j + 1], AttributeMap(kind))
                       for i, j in zip(cuts[:-1], cuts[1:], strict=True)])
    for lane in range(road.n_lanes):
        for left, right in zip(bounds[lane + 1], bounds[lane], strict=True):
            out.add(Lanelet(next(ids), left, right, AttributeMap({"type": "lanelet", "subtype": "road",
                                                                  "one_way": "yes"})))
    write(str(path), out, UtmProjector(Origin(*ORIGIN)))
    return path


def write_table(path: Path, rows: list[dict]) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["file", "scenario_id", "family", "vehicle", "map", "map_origin",
                                          "map_projector"])
        w.writeheader()
        w.writerows(rows)
    return path


def table_row(bag_file: Path, map_file: str | None) -> dict:
    return {"file": bag_file.name, "scenario_id": bag_file.stem, "family": "general", "vehicle": "truck",
            "map": map_file or "", "map_origin": f"{ORIGIN[0]} {ORIGIN[1]}" if map_file else "",
            "map_projector": "utm" if map_file else ""}
