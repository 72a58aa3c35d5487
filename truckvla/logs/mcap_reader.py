"""Read one drive log (MCAP, foxglove protobuf schemas) into a `RawLog`, or say why it is unusable.

Reading uses the mcap library's indexed reader (summary + chunk indexes) with the protobuf decoder
factory of mcap-protobuf-support. Every problem is a `LogError` naming the file, the topic (or
metadata field) and what to do about it.

Truncated files (a recorder that crashed, a copy cut short: the footer or summary is missing or
unreadable, or a chunk is cut off) are read a second way, as a plain record stream from the start,
keeping every complete chunk up to the damage. Such a log is accepted, flagged `truncated=True`
with a warning, when what was recovered passes every check below (all camera topics, the pose
topic, the scenario metadata, usable poses); otherwise the LogError says that the file is
truncated and what is missing. Pass `allow_truncated=False` to reject every truncated file.

Times: stamps are the messages' own header stamps (`TopicMap.time_source="header"`; log_time where
a stamp is unset) or their log_time, converted to seconds relative to `RawLog.t0_ns`, the earliest
camera frame stamp. Poses may therefore start a few ms before 0 when their stamps jitter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from truckvla.logs.topics import (
    CAMERA_SCHEMA,
    CAMERAS,
    DEFAULT_TOPICS,
    POSE_SCHEMAS,
    REQUIRED_METADATA_KEYS,
    SCENE_SCHEMA,
    TopicMap,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECOVER_HINT = "repair it with `mcap recover` (mcap CLI) or copy it again from the recorder"


class LogError(ValueError):
    """A log that cannot be used: `path`, the `topic` (or "metadata:<record>.<key>", "<file>") and why."""

    def __init__(self, path, topic: str | None, reason: str):
        self.path = str(path)
        self.topic = topic or "<file>"
        self.reason = reason
        super().__init__(f"{self.path}: {self.topic}: {reason}")

    def __reduce__(self):
        return (type(self), (self.path, self.topic, self.reason))


@dataclass(frozen=True)
class SceneSnapshot:
    """The ground-truth objects of one foxglove.SceneUpdate message (world frame)."""

    boxes: np.ndarray  # (K, 6): x, y, yaw, length, width, height of every cube
    colors: np.ndarray  # (K, 3) uint8 BGR
    entity: tuple[str, ...]  # entity id of each cube ("statics", "actor/3", "ego", ...)
    lines: tuple[np.ndarray, ...] = ()  # (P, 2) xy polylines (the road's lane lines)
    line_colors: tuple[tuple[int, int, int], ...] = ()  # BGR


@dataclass(frozen=True)
class RawLog:
    path: Path
    metadata: dict[str, str]  # the scenario record (TopicMap.metadata)
    pose_t: np.ndarray  # (N,) seconds from t0_ns, strictly increasing
    pose: np.ndarray  # (N, 3) x, y, yaw (yaw from the quaternion, in (-pi, pi])
    camera_t: dict[str, np.ndarray]  # camera -> (M,) seconds from t0_ns, strictly increasing
    camera_jpeg: dict[str, list[bytes]]  # camera -> encoded frames as logged (not decoded here)
    t0_ns: int = 0  # the time origin, ns on the log's clock
    scene_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) seconds
    scene: tuple[SceneSnapshot, ...] = ()
    records: dict[str, dict[str, str]] = field(default_factory=dict)  # every metadata record by name
    truncated: bool = False
    warnings: tuple[str, ...] = ()

    @property
    def duration_s(self) -> float:
        return float(self.pose_t[-1] - self.pose_t[0]) if len(self.pose_t) > 1 else 0.0

    def scene_at(self, t: float) -> SceneSnapshot | None:
        """The SceneUpdate nearest in time to t (None when the log has none)."""
        if not len(self.scene):
            return None
        return self.scene[int(np.argmin(np.abs(self.scene_t - t)))]


@dataclass
class _Collected:
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[str, str] = field(default_factory=dict)  # topic -> schema name ("" if none)
    messages: dict[str, list[tuple[int, object]]] = field(
        default_factory=dict
    )  # topic -> [(log_time, decoded)]
    error: str | None = None  # why a stream read stopped early


class _NeedsStream(Exception):
    pass


def _decode_all(path, raw: list[tuple[Schema | None, Channel, Message]], out: _Collected) -> None:
    factory = DecoderFactory()
    decoders: dict[int, object] = {}
    for schema, channel, message in raw:
        dec = decoders.get(channel.id)
        if dec is None:
            try:
                dec = factory.decoder_for(channel.message_encoding, schema)
            except Exception as e:  # a broken FileDescriptorSet
                raise LogError(
                    path,
                    channel.topic,
                    f"its protobuf schema cannot be loaded ({e}); the "
                    "recorder wrote a bad schema record: re-record or re-export the log",
                ) from e
            if dec is None:
                raise LogError(
                    path,
                    channel.topic,
                    f"message encoding {channel.message_encoding!r} with schema "
                    f"{getattr(schema, 'name', None)!r} is not protobuf; this reader needs foxglove "
                    "protobuf schemas: convert the log (e.g. with the foxglove SDK)",
                )
            decoders[channel.id] = dec
        try:
            decoded = dec(message.data)
        except Exception as e:
            raise LogError(
                path,
                channel.topic,
                f"message at log_time {message.log_time} does not decode as "
                f"{getattr(schema, 'name', '?')} ({type(e).__name__}); the file is corrupt: "
                f"{_RECOVER_HINT}",
            ) from e
        out.messages.setdefault(channel.topic, []).append((message.log_time, decoded))


def _read_indexed(path, f: BinaryIO, wanted: set[str]) -> _Collected:
    try:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
    except Exception as e:
        raise _NeedsStream(f"no readable footer/summary ({type(e).__name__}: {e})") from e
    if summary is None or not summary.chunk_indexes:
        raise _NeedsStream("no summary section")
    out = _Collected()
    for ch in summary.channels.values():
        sch = summary.schemas.get(ch.schema_id)
        out.channels[ch.topic] = sch.name if sch is not None else ""
    try:
        for rec in reader.iter_metadata():
            out.metadata[rec.name] = dict(rec.metadata)
        topics = sorted(wanted & set(out.channels))
        raw = list(reader.iter_messages(topics=topics, log_time_order=True)) if topics else []
    except Exception as e:
        raise _NeedsStream(f"damaged data ({type(e).__name__}: {e})") from e
    _decode_all(path, raw, out)
    return out


def _read_stream(path, f: BinaryIO, size: int, wanted: set[str]) -> _Collected:
    """Records in file order from the start, stopping at the first damaged record."""
    out = _Collected()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    raw = []
    complete = False
    try:
        for rec in StreamReader(f, validate_crcs=True, record_size_limit=size).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
                sch = schemas.get(rec.schema_id)
                out.channels.setdefault(rec.topic, sch.name if sch is not None else "")
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is not None and ch.topic in wanted:
                    raw.append((schemas.get(ch.schema_id), ch, rec))
            elif isinstance(rec, Metadata):
                out.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                complete = True
    except Exception as e:
        out.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
    if not complete and out.error is None:
        out.error = "no footer"
    raw.sort(key=lambda r: r[2].log_time)
    _decode_all(path, raw, out)
    return out


def _stamp_ns(msg, log_time: int, time_source: str) -> int:
    if time_source == "header" and msg.HasField("timestamp"):
        ns = int(msg.timestamp.seconds) * 1_000_000_000 + int(msg.timestamp.nanos)
        if ns:
            return ns
    return int(log_time)


def _pose_of(msg, schema: str, child: str | None):
    """(pose-like with position/orientation or translation/rotation, header source) or None to skip."""
    if schema == "foxglove.PoseInFrame":
        return msg.pose.position, msg.pose.orientation, msg
    if schema == "foxglove.PosesInFrame":
        return (msg.poses[0].position, msg.poses[0].orientation, msg) if len(msg.poses) else None
    if schema == "foxglove.Odometry":
        return msg.pose.position, msg.pose.orientation, msg
    if schema == "foxglove.FrameTransform":
        if child is not None and msg.child_frame_id != child:
            return None
        return msg.translation, msg.rotation, msg
    if schema == "foxglove.FrameTransforms":
        for tf in msg.transforms:
            if child is None or tf.child_frame_id == child:
                return tf.translation, tf.rotation, tf
        return None
    return None


def _yaw(qx, qy, qz, qw) -> np.ndarray:
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _topics_hint(c: _Collected) -> str:
    names = sorted(c.channels)
    shown = ", ".join(names[:12]) + (f", ... ({len(names)} in all)" if len(names) > 12 else "")
    return f"topics in the file: [{shown}]" if names else "the file has no channels"


def _poses(path, c: _Collected, tm: TopicMap) -> tuple[np.ndarray, np.ndarray]:
    topic = tm.pose
    msgs = c.messages.get(topic)
    if not msgs:
        what = "has no messages" if topic in c.channels else "not found"
        raise LogError(
            path,
            topic,
            f"pose topic {what} ({_topics_hint(c)}); set ingest.topics.pose to the "
            "topic carrying the ego vehicle-control-point pose",
        )
    schema = c.channels.get(topic, "")
    if schema not in POSE_SCHEMAS:
        raise LogError(
            path,
            topic,
            f"schema {schema or 'none'!r} is not a pose; expected one of "
            f"{', '.join(POSE_SCHEMAS)}: point ingest.topics.pose at the ego pose topic",
        )
    t = np.empty(len(msgs), dtype=np.int64)
    vals = np.empty((len(msgs), 6))
    k = 0
    for log_time, msg in msgs:
        got = _pose_of(msg, schema, tm.pose_child_frame)
        if got is None:
            continue
        p, q, header = got
        t[k] = _stamp_ns(header, log_time, tm.time_source)
        vals[k] = (p.x, p.y, q.x, q.y, q.z, q.w)
        k += 1
    t, vals = t[:k], vals[:k]
    if k < 2:
        raise LogError(
            path,
            topic,
            f"only {k} usable pose message(s); need at least 2 (for FrameTransform "
            "topics check ingest.topics pose_child_frame)",
        )
    bad = ~np.isfinite(vals).all(1)
    if bad.any():
        j = int(np.argmax(bad))
        raise LogError(
            path,
            f"{topic}.pose",
            f"pose {j} (log_time {msgs[j][0]}) has NaN/inf position or "
            f"orientation ({int(bad.sum())} such poses); drop or repair those messages",
        )
    qn = np.sqrt((vals[:, 2:] ** 2).sum(1))
    if (qn < 1e-9).any():
        j = int(np.argmax(qn < 1e-9))
        raise LogError(
            path,
            f"{topic}.pose.orientation",
            f"pose {j} has a zero quaternion (orientation unset); "
            "the recorder must write the vehicle's heading",
        )
    dt = np.diff(t)
    if (dt <= 0).any():
        j = int(np.argmax(dt <= 0)) + 1
        raise LogError(
            path,
            topic,
            f"pose timestamps are not strictly increasing at message {j} "
            f"({t[j]} ns after {t[j - 1]} ns); fix the recorder's clock, or set the topic map's "
            "time_source to 'log_time' if only the header stamps are wrong",
        )
    q = vals[:, 2:] / qn[:, None]
    yaw = _yaw(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
    return t, np.stack([vals[:, 0], vals[:, 1], yaw], axis=1)


def _cameras(path, c: _Collected, tm: TopicMap) -> tuple[dict[str, np.ndarray], dict[str, list[bytes]]]:
    stamps, jpeg = {}, {}
    for cam in CAMERAS:
        topic = tm.camera_topic(cam)
        msgs = c.messages.get(topic)
        if not msgs:
            what = "has no messages" if topic in c.channels else "not found"
            raise LogError(
                path,
                topic,
                f"camera '{cam}' topic {what} ({_topics_hint(c)}); set "
                f"ingest.topics.cameras.{cam} to the topic carrying that camera's images",
            )
        schema = c.channels.get(topic, "")
        if schema != CAMERA_SCHEMA:
            raise LogError(
                path,
                topic,
                f"camera '{cam}' topic has schema {schema or 'none'!r}, expected "
                f"{CAMERA_SCHEMA}; point ingest.topics.cameras.{cam} at the compressed image topic",
            )
        t = np.array([_stamp_ns(m, lt, tm.time_source) for lt, m in msgs], dtype=np.int64)
        dt = np.diff(t)
        if (dt <= 0).any():
            j = int(np.argmax(dt <= 0)) + 1
            raise LogError(
                path,
                topic,
                f"camera '{cam}' timestamps are not strictly increasing at frame {j} "
                f"({t[j]} ns after {t[j - 1]} ns); fix the recorder's clock or set the topic map's "
                "time_source to 'log_time'",
            )
        stamps[cam] = t
        jpeg[cam] = [bytes(m.data) for _, m in msgs]
    return stamps, jpeg


def _metadata(path, c: _Collected, tm: TopicMap) -> dict[str, str]:
    rec = c.metadata.get(tm.metadata)
    if rec is None:
        have = sorted(c.metadata) or "none"
        raise LogError(
            path,
            f"metadata:{tm.metadata}",
            f"no '{tm.metadata}' metadata record (records: {have}); "
            f"add one with keys {', '.join(REQUIRED_METADATA_KEYS)} (e.g. `mcap add metadata`), or "
            "set ingest.topics.metadata to the record's name",
        )
    for key in REQUIRED_METADATA_KEYS:
        if not rec.get(key):
            raise LogError(
                path,
                f"metadata:{tm.metadata}.{key}",
                f"the '{tm.metadata}' metadata record has no "
                f"'{key}'; add it (required keys: {', '.join(REQUIRED_METADATA_KEYS)})",
            )
    return dict(rec)


def scene_snapshot(msg, log_time: int = 0, time_source: str = "header") -> tuple[int, SceneSnapshot]:
    """A decoded foxglove.SceneUpdate -> (stamp ns, SceneSnapshot) with its cubes and lines."""
    boxes, colors, ids, lines, lcols = [], [], [], [], []
    ns = None
    for ent in msg.entities:
        if ns is None and ent.HasField("timestamp"):
            ns = _stamp_ns(ent, log_time, time_source)
        for cube in ent.cubes:
            o = cube.pose.orientation
            yaw = float(_yaw(o.x, o.y, o.z, o.w)) if (o.x or o.y or o.z or o.w) else 0.0
            boxes.append(
                (cube.pose.position.x, cube.pose.position.y, yaw, cube.size.x, cube.size.y, cube.size.z)
            )
            colors.append((cube.color.b, cube.color.g, cube.color.r))
            ids.append(ent.id)
        for line in ent.lines:
            if len(line.points) >= 2:
                lines.append(np.array([(p.x, p.y) for p in line.points], dtype=float))
                lcols.append(tuple(int(round(255 * v)) for v in (line.color.b, line.color.g, line.color.r)))
    snap = SceneSnapshot(
        np.array(boxes, dtype=float).reshape(-1, 6),
        np.clip(np.array(colors, dtype=float).reshape(-1, 3) * 255, 0, 255).round().astype(np.uint8),
        tuple(ids),
        tuple(lines),
        tuple(lcols),
    )
    return (ns if ns is not None else int(log_time)), snap


def _scene(c: _Collected, tm: TopicMap, t0_ns: int, warnings: list[str]) -> tuple[np.ndarray, tuple]:
    if not tm.scene or not c.messages.get(tm.scene):
        return np.zeros(0), ()
    if c.channels.get(tm.scene) != SCENE_SCHEMA:
        warnings.append(f"{tm.scene}: schema {c.channels.get(tm.scene)!r} is not {SCENE_SCHEMA}; ignored")
        return np.zeros(0), ()
    times, snaps = [], []
    for log_time, msg in c.messages[tm.scene]:
        ns, snap = scene_snapshot(msg, log_time, tm.time_source)
        times.append((ns - t0_ns) / 1e9)
        snaps.append(snap)
    return np.array(times), tuple(snaps)


def read_log(
    path, topic_map: TopicMap = DEFAULT_TOPICS, *, allow_truncated: bool = True, read_scene: bool = True
) -> RawLog:
    """Read the cameras, poses, scenario metadata (and scene, if any) of one MCAP log.

    Raises LogError for an empty, non-MCAP or unusable file (see the module docstring).
    """
    path = Path(path)
    if not path.is_file():
        raise LogError(path, None, "file not found (or not a regular file); check ingest.sources")
    size = path.stat().st_size
    if size == 0:
        raise LogError(
            path,
            None,
            "empty file (0 bytes): the recording or copy never completed; copy it again "
            "or remove it from the log directory",
        )
    wanted = set(topic_map.topics) - ({topic_map.scene} if not read_scene else set())
    warnings: list[str] = []
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise LogError(
                path,
                None,
                f"not an MCAP file (it starts with {head!r}, not the MCAP magic); convert "
                "it to MCAP (e.g. `mcap convert` for ROS bags) or remove it from the log directory",
            )
        try:
            f.seek(0)
            c = _read_indexed(path, f, wanted)
        except _NeedsStream as why:
            f.seek(0)
            c = _read_stream(path, f, size, wanted)
            if c.error is not None:
                c.error = f"{why}; stream read stopped at: {c.error}"
    truncated = c.error is not None
    if truncated:
        if not allow_truncated:
            raise LogError(path, None, f"truncated or damaged MCAP ({c.error}); {_RECOVER_HINT}")
        n = sum(len(v) for v in c.messages.values())
        warnings.append(f"truncated or damaged MCAP ({c.error}): kept the {n} messages before the damage")
    try:
        metadata = _metadata(path, c, topic_map)
        cam_ns, jpeg = _cameras(path, c, topic_map)
        pose_ns, pose = _poses(path, c, topic_map)
    except LogError as e:
        if truncated:
            raise LogError(
                path,
                e.topic,
                f"{e.reason} [the file is truncated or damaged ({c.error}) and what "
                f"could be read is not usable: {_RECOVER_HINT}]",
            ) from None
        raise
    t0 = int(min(int(v[0]) for v in cam_ns.values()))
    scene_t, scene = _scene(c, topic_map, t0, warnings) if read_scene else (np.zeros(0), ())
    return RawLog(
        path=path,
        metadata=metadata,
        pose_t=(pose_ns - t0) / 1e9,
        pose=pose,
        camera_t={cam: (v - t0) / 1e9 for cam, v in cam_ns.items()},
        camera_jpeg=jpeg,
        t0_ns=t0,
        scene_t=scene_t,
        scene=scene,
        records={k: dict(v) for k, v in c.metadata.items()},
        truncated=truncated,
        warnings=tuple(warnings),
    )


def decode_jpeg(data: bytes, *, path=None, topic: str | None = None) -> np.ndarray:
    """Encoded image bytes -> (H, W, 3) uint8 BGR; LogError when they are not a decodable image."""
    buf = np.frombuffer(bytes(data), np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise LogError(
            path if path is not None else "<memory>",
            topic or "<image>",
            f"{buf.size} bytes are not a decodable JPEG/PNG image; the frame is corrupt: drop it or "
            "re-export the camera topic",
        )
    return img


def yaw_from_quaternion(qx: float, qy: float, qz: float, qw: float) -> float:
    return float(_yaw(qx, qy, qz, qw)) if math.isfinite(qw) else float("nan")
