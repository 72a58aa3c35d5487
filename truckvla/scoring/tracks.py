"""Agents and static objects from a ROS 2 tracks topic, and the ego's articulation from its poses.

A `vision_msgs/msg/Detection3DArray` topic (ROS 2 Humble's vision_msgs 4.x; params `score.tracks`,
kind detection3d) gives, per message, one Detection3D per tracked object: `id` (the track id, the same
object in every message), `bbox` (centre pose and size: length along the box's x, width, height) and
`results[0].hypothesis.class_id`. Objects of a STATIC_CLASSES class become static boxes (their first
observation; DEVICE classes are channelizing devices), every other id an agent track, whose velocity
the scorer takes from its positions over time (truckvla.logs.scene.ActorTrack). The messages must be
in the frame the ego poses are in (PoseSpec.world_frame): tracks in another frame (e.g. base_link, a
sensor frame) are rejected with both frames named, never transformed by a guess.

The ego's trailer is not on a fleet's tracks topic; its yaw is estimated by running the world's
kinematic semitrailer (truckvla.world.vehicles.trailer_yaw_rate) along the logged tractor poses from
the log's start, the trailer taken as aligned there. The estimate forgets its start within a few
trailer wheelbases of travel (the articulation's error decays as exp(-s / L2)), so the first
ARTICULATION_SETTLE_M of a log are too early for a window.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from truckvla.config import TracksSpec
from truckvla.logs.mcap_reader import RawLog
from truckvla.logs.scene import ActorTrack, LoggedScene, SceneMissing
from truckvla.world.types import TruckGeometry
from truckvla.world.vehicles import trailer_yaw_rate

DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"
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


def read_detections(log: RawLog, spec: TracksSpec, world_frame: str,
                    time_source: str = "header") -> LoggedScene:
    """The LoggedScene of a log whose objects are on a Detection3DArray topic (module docstring)."""
    path = Path(log.path)
    rows, frames = [], set()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()} if summary else {}
        schemas = summary.schemas if summary else {}
        channel = channels.get(spec.topic)
        if channel is None:
            raise SceneMissing(path, f"no tracks topic {spec.topic} (score.tracks.topic; topics: "
                                     f"{sorted(channels)}): NC and TTC need the other agents")
        schema = schemas.get(channel.schema_id)
        if schema is None or schema.name != DETECTION3D_ARRAY:
            raise SceneMissing(path, f"tracks topic {spec.topic} has schema "
                                     f"{getattr(schema, 'name', None)!r}, not {DETECTION3D_ARRAY} "
                                     "(score.tracks.kind detection3d)")
        for _, _, message, msg in reader.iter_decoded_messages(topics=[spec.topic]):
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            ns = stamp if time_source == "header" and stamp else message.log_time
            frames.add(msg.header.frame_id)
            t = (ns - log.t0_ns) / 1e9
            for det in msg.detections:
                o, c, s = det.bbox.center.orientation, det.bbox.center.position, det.bbox.size
                yaw = float(np.arctan2(2 * (o.w * o.z + o.x * o.y), 1 - 2 * (o.y * o.y + o.z * o.z)))
                cls = det.results[0].hypothesis.class_id if det.results else ""
                rows.append((t, det.id, cls, (c.x, c.y, yaw, s.x, s.y, s.z)))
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
    )


def ego_scene(log: RawLog) -> LoggedScene:
    """The scene of a log without a tracks topic: the ego alone (no agents, no statics)."""
    trailer = estimate_trailer_yaw(log.pose_t, log.pose) if log.metadata.get("vehicle") == "truck" \
        else np.full(len(log.pose_t), np.nan)
    return LoggedScene(str(log.path), dict(log.metadata), np.zeros((0, 5)), np.zeros(0), (), (),
                       log.pose_t.copy(), np.unwrap(log.pose[:, 2]), trailer, static_kind=())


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
