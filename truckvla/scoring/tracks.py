"""Agents and static objects from a ROS 2 tracks topic, and the ego's articulation from its poses.

Two message types (params `score.tracks.kind`), each giving per message one entry per tracked object:
- detection3d, `vision_msgs/msg/Detection3DArray` (ROS 2 Humble's vision_msgs 4.x): a Detection3D's
  `id` is the track, `bbox` its centre pose and size (length along the box's x, width, height),
  `results[0].hypothesis.class_id` its class;
- tracked_objects, `autoware_perception_msgs/msg/TrackedObjects` (Autoware): a TrackedObject's
  `object_id.uuid` is the track, `kinematics.pose_with_covariance.pose` its pose, `shape.dimensions`
  its size, the most probable `classification` label its class (AUTOWARE_LABELS).
Objects of a STATIC_CLASSES class become static boxes (their first observation; the scorer takes
cone, drum and flare as channelizing devices), every other track an agent, whose velocity the scorer
takes from its positions over time (truckvla.logs.scene.ActorTrack). The messages must be in the
frame the ego poses are in (PoseSpec.world_frame): tracks in another frame (e.g. base_link, a sensor
frame) are rejected with both frames named, never transformed by a guess.

The ego's trailer is not on a fleet's tracks topic; its yaw is estimated by running the world's
kinematic semitrailer (truckvla.world.vehicles.trailer_yaw_rate) along the logged tractor poses from
the log's start, the trailer taken as aligned there. The estimate forgets its start within a few
trailer wheelbases of travel (the articulation's error decays as exp(-s / L2)), so a window whose t0
comes before the ego has travelled ARTICULATION_SETTLE_M (3 L2: 5 % of the start's misalignment left)
is not scored (LoggedScene.articulation_from_t; the score stage lists it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from truckvla.config import TracksSpec
from truckvla.logs.mcap_reader import RawLog, read_topic
from truckvla.logs.scene import ActorTrack, LoggedScene, SceneMissing
from truckvla.world.types import TruckGeometry
from truckvla.world.vehicles import trailer_yaw_rate

SCHEMAS = {"detection3d": "vision_msgs/msg/Detection3DArray",
           "tracked_objects": "autoware_perception_msgs/msg/TrackedObjects"}
# autoware_perception_msgs/msg/ObjectClassification labels (Autoware has no class for a cone)
AUTOWARE_LABELS = ("unknown", "car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")
STATIC_CLASSES = ("cone", "traffic_cone", "barrel", "drum", "flare", "barrier", "sign", "arrow_board")
ARTICULATION_SETTLE_M = 3 * TruckGeometry().trailer_wheelbase
_TRUCK = TruckGeometry()
SCENE_FRAME_TOLERANCE_M = 0.5  # the scene's ego vs the logged pose (stamp jitter is ~0.1 m at speed)
_SUBSTEPS = 5


def estimate_trailer_yaw(t: np.ndarray, pose: np.ndarray, geom: TruckGeometry = _TRUCK) -> np.ndarray:
    """(N,) trailer yaw along logged tractor poses (N, 3) at times t (N,), the trailer aligned at t[0]."""
    yaw1 = np.unwrap(pose[:, 2])
    out = np.empty(len(t))
    out[0] = yaw1[0]
    for k in range(1, len(t)):
        dt = float(t[k] - t[k - 1])
        if dt <= 0:
            out[k] = out[k - 1]
            continue
        heading = np.array([np.cos(yaw1[k - 1]), np.sin(yaw1[k - 1])])
        v = float(np.dot(pose[k, :2] - pose[k - 1, :2], heading)) / dt
        w1 = float(yaw1[k] - yaw1[k - 1]) / dt
        th2, h = out[k - 1], dt / _SUBSTEPS
        for j in range(_SUBSTEPS):
            th1 = yaw1[k - 1] + w1 * h * j
            th2 += h * trailer_yaw_rate(v, w1, th1 - th2, geom.kingpin_offset, geom.trailer_wheelbase)
        out[k] = th2
    return out


def settled_t(t: np.ndarray, pose: np.ndarray) -> float:
    """The first time the ego has travelled ARTICULATION_SETTLE_M (inf if it never does)."""
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pose[:, :2], axis=0).T))])
    k = int(np.searchsorted(travelled, ARTICULATION_SETTLE_M))
    return float(t[k]) if k < len(t) else np.inf


def read_detections(log: RawLog, spec: TracksSpec, world_frame: str,
                    time_source: str = "header") -> LoggedScene:
    """The LoggedScene of a log whose objects are on a ROS 2 tracks topic (module docstring)."""
    path = Path(log.path)
    try:
        rows, frames = _read_rows(path, spec, log.t0_ns, time_source)
    except SceneMissing:
        raise
    except Exception as e:  # a damaged file or a message that does not decode
        raise SceneMissing(path, f"tracks topic {spec.topic} cannot be read ({type(e).__name__}: {e})"
                           ) from None
    return _scene(log, spec, rows, frames, world_frame)


def _read_rows(path: Path, spec: TracksSpec, t0_ns: int, time_source: str):
    schema, messages, topics = read_topic(path, spec.topic)
    if not schema and not messages:
        raise SceneMissing(path, f"no tracks topic {spec.topic} (score.tracks.topic; topics: {topics}): NC "
                                 "and TTC need the other agents")
    want = SCHEMAS[spec.kind]
    if schema != want:
        raise SceneMissing(path, f"tracks topic {spec.topic} has schema {schema!r}, not {want} "
                                 f"(score.tracks.kind {spec.kind})")
    objects = _detections if spec.kind == "detection3d" else _tracked_objects
    rows, frames = [], set()
    for log_time, msg in messages:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        ns = stamp if time_source == "header" and stamp else log_time
        frames.add(msg.header.frame_id)
        rows += [((ns - t0_ns) / 1e9, *obj) for obj in objects(msg)]
    return rows, frames


def _scene(log: RawLog, spec: TracksSpec, rows: list, frames: set, world_frame: str) -> LoggedScene:
    path = Path(log.path)
    if frames - {world_frame}:
        raise SceneMissing(path, f"tracks topic {spec.topic} is in frame(s) {sorted(frames)}, the ego "
                                 f"poses in {world_frame!r} (ingest.topics.pose.world_frame): the agents "
                                 "would be placed in the wrong frame; publish or convert the tracks in the "
                                 "pose frame")
    statics, kinds, tracks = {}, {}, {}
    for t, obj, cls, box in sorted(rows, key=lambda r: r[0]):
        if cls.lower() in STATIC_CLASSES:
            statics.setdefault(obj, box)
            kinds.setdefault(obj, cls.lower())
        else:
            tracks.setdefault(obj, []).append((t, box))
    boxes = np.array([statics[k] for k in sorted(statics)], dtype=float).reshape(-1, 6)
    actors = []
    for obj in sorted(tracks):
        t = np.array([r[0] for r in tracks[obj]])
        b = np.array([r[1] for r in tracks[obj]])
        t, first = np.unique(t, return_index=True)
        pose = b[first, :3].copy()
        pose[:, 2] = np.unwrap(pose[:, 2])
        actors.append(ActorTrack(f"track/{obj}", t, pose, b[first[0], 3:5].copy()))
    trailer = estimate_trailer_yaw(log.pose_t, log.pose) if log.metadata.get("vehicle") == "truck" \
        else np.full(len(log.pose_t), np.nan)
    return LoggedScene(
        path=str(path),
        metadata=dict(log.metadata),
        statics=np.concatenate([boxes[:, :3], boxes[:, 3:5] / 2], 1),
        static_heights=boxes[:, 5].copy(),
        actors=tuple(actors),
        lines=(),
        ego_t=log.pose_t.copy(),
        ego_yaw=np.unwrap(log.pose[:, 2]),
        trailer_yaw=trailer,
        static_kind=tuple(kinds[k] for k in sorted(statics)),
        articulation_from_t=settled_t(log.pose_t, log.pose),
    )


def _yaw(o) -> float:
    return float(np.arctan2(2 * (o.w * o.z + o.x * o.y), 1 - 2 * (o.y * o.y + o.z * o.z)))


def _detections(msg):
    """(track id, class, (x, y, yaw, length, width, height)) of a Detection3DArray's objects."""
    for det in msg.detections:
        p, s = det.bbox.center, det.bbox.size
        cls = det.results[0].hypothesis.class_id if det.results else ""
        yield det.id, cls, (p.position.x, p.position.y, _yaw(p.orientation), s.x, s.y, s.z)


def _tracked_objects(msg):
    """The same of an autoware TrackedObjects' objects."""
    for obj in msg.objects:
        p, s = obj.kinematics.pose_with_covariance.pose, obj.shape.dimensions
        best = max(obj.classification, key=lambda c: c.probability, default=None)
        label = best.label if best is not None else 0
        cls = AUTOWARE_LABELS[label] if label < len(AUTOWARE_LABELS) else "unknown"
        yield bytes(obj.object_id.uuid).hex(), cls, (p.position.x, p.position.y, _yaw(p.orientation),
                                                     s.x, s.y, s.z)


def ego_scene(log: RawLog) -> LoggedScene:
    """The scene of a log without a tracks topic: the ego alone (no agents, no statics)."""
    trailer = estimate_trailer_yaw(log.pose_t, log.pose) if log.metadata.get("vehicle") == "truck" \
        else np.full(len(log.pose_t), np.nan)
    return LoggedScene(str(log.path), dict(log.metadata), np.zeros((0, 5)), np.zeros(0), (), (),
                       log.pose_t.copy(), np.unwrap(log.pose[:, 2]), trailer, static_kind=(),
                       articulation_from_t=settled_t(log.pose_t, log.pose))


def check_scene_frame(logged: LoggedScene, log: RawLog, geom: TruckGeometry = _TRUCK) -> float:
    """The largest distance (m) between the scene's ego (its tractor cube, less the cube's offset ahead
    of the drive axle) and the logged pose at the same time; SceneMissing past SCENE_FRAME_TOLERANCE_M,
    where the scene's objects are in another frame than the poses (or at another time)."""
    if logged.ego_xy is None or not len(logged.ego_xy) or not logged.articulated:
        return 0.0
    mid = (geom.wheelbase + geom.tractor_front_overhang - geom.tractor_rear_overhang) / 2
    yaw = logged.ego_yaw
    vcp = logged.ego_xy - mid * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    inside = (logged.ego_t >= log.pose_t[0]) & (logged.ego_t <= log.pose_t[-1])
    if not inside.any():
        raise SceneMissing(log.path, "the scene's messages are all outside the pose topic's time span: "
                                     "they cannot be matched to the drive")
    px = np.interp(logged.ego_t[inside], log.pose_t, log.pose[:, 0])
    py = np.interp(logged.ego_t[inside], log.pose_t, log.pose[:, 1])
    offset = float(np.hypot(vcp[inside, 0] - px, vcp[inside, 1] - py).max())
    if offset > SCENE_FRAME_TOLERANCE_M:
        raise SceneMissing(log.path, f"the scene's ego is up to {offset:.2f} m from the logged pose at the "
                                     "same time: the tracks topic is in another frame than the poses "
                                     f"({log.path}); nothing of this log is scored")
    return offset
