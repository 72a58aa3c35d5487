"""Write one simulated drive as an MCAP log with foxglove protobuf schemas.

Contents (topic names from a `TopicMap`, defaults in `truckvla.logs.topics`):
- metadata record "scenario" (written first, so a truncated file still has it): scenario_id,
  family, vehicle, world_seed, duration_s and every `Drive.info` entry, all strings; plus a
  "camera_rig" record with each camera's intrinsics and mount when a rig is given;
- /camera/<name>/compressed: foxglove.CompressedImage, JPEG, one per frame (10 Hz);
- /ego/pose: foxglove.PoseInFrame of the vehicle control point in frame "world" (z = 0, yaw as a
  quaternion about z), one per frame; its header stamp and log_time may carry jitter;
- /scene/objects: foxglove.SceneUpdate at `scene_hz` with cubes for the statics, the actors and the
  ego (tractor + trailer), and the road's lane lines, so the file opens meaningfully in Foxglove.

Times: log_time = publish_time = header stamp = start_time_ns + t * 1e9 (ns). Chunks are zstd
compressed. The file is written to a temporary name beside `path` and renamed when complete.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType
from mcap_protobuf.writer import Writer

from truckvla.logs.topics import DEFAULT_TOPICS, TopicMap
from truckvla.world.cameras import road_arclength
from truckvla.world.types import CAMERAS, CarGeometry, Drive, TruckGeometry

DEFAULT_START_NS = 1_704_067_200_000_000_000  # 2024-01-01T00:00:00Z: a fixed, plausible wall clock
_ROAD_STEP = 10.0  # metres between road-line points in the SceneUpdate


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _quat(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _color(bgr, a: float = 1.0) -> Color:
    b, g, r = (float(c) / 255.0 for c in bgr)
    return Color(r=r, g=g, b=b, a=a)


def _cube(x: float, y: float, z: float, yaw: float, size, bgr) -> CubePrimitive:
    return CubePrimitive(
        pose=Pose(position=Vector3(x=float(x), y=float(y), z=float(z)), orientation=_quat(yaw)),
        size=Vector3(x=float(size[0]), y=float(size[1]), z=float(size[2])),
        color=_color(bgr),
    )


def scenario_metadata(drive: Drive) -> dict[str, str]:
    """The "scenario" metadata record: the spec's fields plus `Drive.info`, all as strings."""
    spec = drive.spec
    meta = {str(k): str(v) for k, v in (drive.info or {}).items()}
    meta.update(
        {
            "scenario_id": str(spec.scenario_id),
            "family": str(spec.family),
            "vehicle": str(spec.vehicle),
            "world_seed": str(int(spec.seed)),
            "duration_s": repr(float(spec.duration_s)),
        }
    )
    return meta


def road_entity(drive: Drive, stamp: Timestamp | None = None, frame_id: str = "world") -> SceneEntity | None:
    """Lane lines of the stretch of road the drive covers (plus 200 m either side)."""
    stamp = stamp if stamp is not None else Timestamp()
    road = drive.road
    s_ego = road_arclength(road, np.asarray(drive.ego)[:, :2])
    lo = max(float(road.s[0]), float(np.nanmin(s_ego)) - 200.0)
    hi = min(float(road.s[-1]), float(np.nanmax(s_ego)) + 200.0)
    if not hi > lo:
        return None
    s = np.append(np.arange(lo, hi, _ROAD_STEP), hi)
    width = road.n_lanes * road.lane_width
    lines = [(-road.shoulder_right, (150, 150, 150), 0.1), (0.0, (255, 255, 255), 0.15)]
    lines += [(k * road.lane_width, (200, 200, 200), 0.1) for k in range(1, road.n_lanes)]
    lines += [(width, (0, 200, 255), 0.15), (width + road.shoulder_left, (150, 150, 150), 0.1)]
    prims = []
    for d, bgr, thickness in lines:
        x, y, _ = road.to_world(s, np.full_like(s, d))
        prims.append(
            LinePrimitive(
                type=LinePrimitive.LINE_STRIP,
                thickness=thickness,
                color=_color(bgr),
                points=[Point3(x=float(a), y=float(b), z=0.0) for a, b in zip(x, y, strict=True)],
                pose=Pose(orientation=Quaternion(w=1.0)),
            )
        )
    return SceneEntity(timestamp=stamp, frame_id=frame_id, id="road", lines=prims)


def scene_update(
    drive: Drive,
    i: int,
    stamp: Timestamp | None = None,
    frame_id: str = "world",
    road: SceneEntity | None = None,
    truck: TruckGeometry | None = None,
) -> SceneUpdate:
    """Frame i's ground truth as a foxglove.SceneUpdate: road lines, statics, actors, the ego."""
    stamp = stamp if stamp is not None else Timestamp()
    truck = truck or TruckGeometry()
    entities = [] if road is None else [road]
    if drive.statics:
        cubes = [_cube(o.x, o.y, o.size[2] / 2, o.yaw, o.size, o.color) for o in drive.statics]
        kinds = sorted({o.kind for o in drive.statics})
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=frame_id,
                id="statics",
                cubes=cubes,
                metadata=[KeyValuePair(key="kinds", value=",".join(kinds))],
            )
        )
    for j, a in enumerate(drive.actors):
        if i >= len(a.poses) or not np.isfinite(a.poses[i]).all():
            continue
        x, y, yaw = (float(v) for v in a.poses[i])
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=frame_id,
                id=f"actor/{j}",
                cubes=[_cube(x, y, a.size[2] / 2, yaw, a.size, a.color)],
                metadata=[
                    KeyValuePair(key="kind", value=a.kind),
                    KeyValuePair(key="flashing", value=str(a.flashing)),
                ],
            )
        )
    ex, ey, eyaw = (float(v) for v in drive.ego[i, :3])
    ty = float(drive.trailer_yaw[i]) if drive.trailer_yaw is not None else float("nan")
    if math.isfinite(ty):
        g = truck
        front, rear = g.wheelbase + g.tractor_front_overhang, g.tractor_rear_overhang
        mid = (front - rear) / 2
        cubes = [
            _cube(
                ex + mid * math.cos(eyaw),
                ey + mid * math.sin(eyaw),
                g.tractor_height / 2,
                eyaw,
                (front + rear, g.width, g.tractor_height),
                (40, 40, 200),
            )
        ]
        kx, ky = ex + g.kingpin_offset * math.cos(eyaw), ey + g.kingpin_offset * math.sin(eyaw)
        tm = g.trailer_front_overhang - g.trailer_length / 2
        cubes.append(
            _cube(
                kx + tm * math.cos(ty),
                ky + tm * math.sin(ty),
                g.trailer_height / 2,
                ty,
                (g.trailer_length, g.width, g.trailer_height),
                (230, 230, 230),
            )
        )
        kind = "truck"
    else:
        c = CarGeometry()
        mid = (c.wheelbase + c.front_overhang - c.rear_overhang) / 2
        cubes = [
            _cube(
                ex + mid * math.cos(eyaw),
                ey + mid * math.sin(eyaw),
                c.height / 2,
                eyaw,
                (c.wheelbase + c.front_overhang + c.rear_overhang, c.width, c.height),
                (40, 40, 200),
            )
        ]
        kind = "car"
    entities.append(
        SceneEntity(
            timestamp=stamp,
            frame_id=frame_id,
            id="ego",
            cubes=cubes,
            metadata=[KeyValuePair(key="kind", value=kind)],
        )
    )
    return SceneUpdate(entities=entities)


def _pose_offsets_ns(n: int, dt_min: float, jitter_s: float, rng) -> np.ndarray:
    """Gaussian stamp jitter (std jitter_s), clipped to 3 std and to 40% of the frame period."""
    if jitter_s <= 0 or n == 0:
        return np.zeros(n, dtype=np.int64)
    limit = min(3.0 * jitter_s, 0.4 * dt_min)
    return np.rint(np.clip(rng.normal(0.0, jitter_s, n), -limit, limit) * 1e9).astype(np.int64)


def write_drive_mcap(
    drive: Drive,
    images: dict[str, list[bytes]],
    path,
    *,
    pose_jitter_s: float = 0.0,
    rng: np.random.Generator | None = None,
    topic_map: TopicMap = DEFAULT_TOPICS,
    rig=None,
    start_time_ns: int = DEFAULT_START_NS,
    chunk_size: int = 1 << 20,
    write_scene: bool = True,
) -> Path:
    """Write `drive` and its camera frames (`images[camera][frame]`, JPEG bytes) to `path`.

    pose_jitter_s: standard deviation of the pose stamp jitter (header stamp and log_time move
        together; clipped to 3 std and to 40% of the frame period so stamps stay increasing).
    rng: source of the jitter (default: seeded from the scenario's world seed).
    rig: a `CameraRig` whose intrinsics/mounts go to a "camera_rig" metadata record (optional).
    Returns the path written.
    """
    path = Path(path)
    t = np.asarray(drive.t, dtype=float)
    n = len(t)
    if n == 0:
        raise ValueError(f"{drive.spec.scenario_id}: the drive has no frames")
    if not np.all(np.diff(t) > 0):
        raise ValueError(f"{drive.spec.scenario_id}: Drive.t must be strictly increasing")
    ego = np.asarray(drive.ego, dtype=float)
    if ego.shape[0] != n or not np.isfinite(ego[:, :3]).all():
        raise ValueError(f"{drive.spec.scenario_id}: Drive.ego must be (N, 4) and finite")
    missing = [c for c in CAMERAS if c not in images]
    if missing:
        raise ValueError(f"{drive.spec.scenario_id}: no images for camera(s) {missing}")
    bad = {c: len(images[c]) for c in CAMERAS if len(images[c]) != n}
    if bad:
        raise ValueError(f"{drive.spec.scenario_id}: expected {n} frames per camera, got {bad}")
    if pose_jitter_s < 0:
        raise ValueError("pose_jitter_s must be >= 0")
    rng = rng if rng is not None else np.random.default_rng([int(drive.spec.seed), 7])
    dt_min = float(np.min(np.diff(t))) if n > 1 else 0.1
    stamps = start_time_ns + np.rint(t * 1e9).astype(np.int64)
    pose_stamps = stamps + _pose_offsets_ns(n, dt_min, pose_jitter_s, rng)
    period = 1.0 / topic_map.scene_hz
    scene_every = max(1, int(round(period / dt_min))) if n > 1 else 1
    truck = getattr(rig, "truck", None) or TruckGeometry()
    cam_topics = topic_map.camera_topics
    frame_id = topic_map.pose.world_frame

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            writer.add_metadata(topic_map.metadata, scenario_metadata(drive))
            if rig is not None:
                writer.add_metadata("camera_rig", rig.to_metadata())
            road = None
            for i in range(n):
                ns = int(stamps[i])
                stamp = _stamp(ns)
                for cam in CAMERAS:
                    msg = CompressedImage(
                        timestamp=stamp, frame_id=cam, data=images[cam][i], format=topic_map.image_format
                    )
                    writer.write_message(cam_topics[cam], msg, log_time=ns, publish_time=ns, sequence=i)
                pns = int(pose_stamps[i])
                x, y, yaw = (float(v) for v in ego[i, :3])
                pose = PoseInFrame(
                    timestamp=_stamp(pns),
                    frame_id=frame_id,
                    pose=Pose(position=Vector3(x=x, y=y, z=0.0), orientation=_quat(yaw)),
                )
                writer.write_message(topic_map.pose.topic, pose, log_time=pns, publish_time=pns, sequence=i)
                if write_scene and topic_map.scene and i % scene_every == 0:
                    if road is None:
                        road = road_entity(drive, stamp, frame_id) or SceneEntity(
                            id="road", frame_id=frame_id
                        )
                    road.timestamp.CopyFrom(stamp)
                    update = scene_update(drive, i, stamp, frame_id, road if road.lines else None, truck)
                    writer.write_message(
                        topic_map.scene, update, log_time=ns, publish_time=ns, sequence=i // scene_every
                    )
            writer.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
