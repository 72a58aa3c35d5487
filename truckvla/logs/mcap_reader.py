"""Read one drive log (MCAP: foxglove protobuf or ROS 2) into a `RawLog`, or say why it is unusable.

Reading uses the mcap library's indexed reader (summary + chunk indexes). Each channel's decoder is
chosen from its message encoding and schema (protobuf: mcap-protobuf-support; cdr/ros2msg:
mcap-ros2-support), so both kinds of log take the same path from here on. Every problem is a
`LogError` naming the file, the topic (or metadata field) and what to do about it.

Damage: a chunk that fails its CRC or does not decompress is skipped, the intact chunks around it
are read through the chunk index, and the log_time range it held is recorded (`RawLog.lost`, and a
warning). Files whose footer or summary is missing or unreadable (a recorder that crashed, a copy cut
short) are read a second way, as a plain record stream from the start, keeping every complete chunk
up to the damage. Such a log is accepted, flagged `truncated=True` with a warning, when what was
recovered passes every check below (all camera topics, the pose, the scenario metadata); otherwise the
LogError says that the file is damaged and what is missing. `allow_truncated=False` rejects both.

Times: every topic is read by `PoseSpec.time_source` (the messages' own header stamps, log_time where
a stamp is unset; or log_time) and ordered by it before any check, converted to seconds relative to
`RawLog.t0_ns`, the earliest camera frame stamp. Poses may start a few ms before 0 when stamps jitter.

Scenario metadata comes from the MCAP metadata record (`TopicMap.metadata`) and/or a sidecar table
(`truckvla.logs.scenarios.ScenarioTable`); values the two disagree on reject the file.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

from truckvla.logs.errors import LogError
from truckvla.logs.messages import image_of, proto_stamp_ns, schema_name
from truckvla.logs.poses import ego_poses
from truckvla.logs.scenarios import ScenarioTable, scenario_metadata
from truckvla.logs.topics import (
    CAMERA_SCHEMAS,
    CAMERAS,
    DEFAULT_TOPICS,
    POSE_KINDS,
    SCENE_SCHEMA,
    TopicMap,
)

__all__ = ["LogError", "RawLog", "SceneSnapshot", "decode_jpeg", "read_log", "scene_snapshot"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECOVER_HINT = "repair it with `mcap recover` (mcap CLI) or copy it again from the recorder"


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
    metadata: dict[str, str]  # the scenario: the metadata record and/or the sidecar row
    pose_t: np.ndarray  # (N,) seconds from t0_ns, strictly increasing
    pose: np.ndarray  # (N, 3) x, y, yaw (yaw from the quaternion, in (-pi, pi])
    camera_t: dict[str, np.ndarray]  # camera -> (M,) seconds from t0_ns, strictly increasing
    camera_jpeg: dict[str, list[bytes]]  # camera -> encoded frames as logged (not decoded here)
    t0_ns: int = 0  # the time origin, ns on the log's clock
    scene_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) seconds
    scene: tuple[SceneSnapshot, ...] = ()
    records: dict[str, dict[str, str]] = field(default_factory=dict)  # every metadata record by name
    truncated: bool = False  # part of the file could not be read (see `lost` and `warnings`)
    warnings: tuple[str, ...] = ()
    image_format: dict[str, str] = field(default_factory=dict)  # camera -> "jpeg" or "png"
    lost: tuple[tuple[int, int], ...] = ()  # log_time ranges (ns) of damaged chunks that were skipped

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
    lost: list[tuple[int, int, str]] = field(default_factory=list)  # damaged chunks: log_time range, why


class _NeedsStream(Exception):
    pass


def _decode_all(path, raw: list[tuple[Schema | None, Channel, Message]], out: _Collected) -> None:
    factories = (ProtobufDecoders(), Ros2Decoders())
    decoders: dict[int, object] = {}
    for schema, channel, message in raw:
        dec = decoders.get(channel.id)
        if dec is None:
            try:
                dec = next(
                    filter(None, (f.decoder_for(channel.message_encoding, schema) for f in factories)), None
                )
            except Exception as e:  # a broken FileDescriptorSet or message definition
                raise LogError(
                    path,
                    channel.topic,
                    f"its {channel.message_encoding} schema "
                    f"{getattr(schema, 'name', None)!r} cannot be loaded ({type(e).__name__}: {e}); "
                    "the recorder wrote a bad schema record: re-record or re-export the log",
                ) from e
            if dec is None:
                raise LogError(
                    path,
                    channel.topic,
                    f"message encoding {channel.message_encoding!r} with schema "
                    f"encoding {getattr(schema, 'encoding', None)!r} is neither protobuf nor ROS 2 "
                    "(cdr + ros2msg); convert the log (e.g. with the foxglove SDK or `mcap convert`)",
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
    """Chunk by chunk through the chunk index; a damaged chunk is recorded in `lost` and skipped."""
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
        out.channels[ch.topic] = schema_name(sch.name) if sch is not None else ""
    try:
        for rec in reader.iter_metadata():
            out.metadata[rec.name] = dict(rec.metadata)
    except Exception as e:
        raise _NeedsStream(f"damaged metadata ({type(e).__name__}: {e})") from e
    ids = {i for i, ch in summary.channels.items() if ch.topic in wanted}
    raw = []
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if index.message_index_offsets and not ids & set(index.message_index_offsets):
            continue
        try:
            f.seek(index.chunk_start_offset + 1 + 8)  # past the record's opcode and length
            records = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
        except Exception as e:
            out.lost.append((index.message_start_time, index.message_end_time, f"{type(e).__name__}: {e}"))
            continue
        for rec in records:
            if isinstance(rec, Message) and rec.channel_id in ids:
                ch = summary.channels[rec.channel_id]
                raw.append((summary.schemas.get(ch.schema_id), ch, rec))
    if out.lost and not raw:
        raise _NeedsStream(f"every chunk is damaged ({out.lost[0][2]})")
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
                out.channels.setdefault(rec.topic, schema_name(sch.name) if sch is not None else "")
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
    _decode_all(path, raw, out)
    return out


def _yaw(qx, qy, qz, qw) -> np.ndarray:
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _topics_hint(c: _Collected) -> str:
    names = sorted(c.channels)
    shown = ", ".join(names[:12]) + (f", ... ({len(names)} in all)" if len(names) > 12 else "")
    return f"topics in the file: [{shown}]" if names else "the file has no channels"


def _messages(path, c: _Collected, topic: str, what: str, key: str, schemas) -> tuple[str, list]:
    """(schema, [(log_time, decoded)]) of a required topic, or the LogError saying what to set."""
    msgs = c.messages.get(topic)
    if not msgs:
        state = "has no messages" if topic in c.channels else "not found"
        raise LogError(
            path, topic, f"{what} topic {state} ({_topics_hint(c)}); set {key} to the topic carrying it"
        )
    schema = c.channels.get(topic, "")
    if schema not in schemas:
        raise LogError(
            path,
            topic,
            f"{what} topic has schema {schema or 'none'!r}, expected one of "
            f"{', '.join(schemas)}; point {key} at the right topic",
        )
    return schema, msgs


def _poses(path, c: _Collected, tm: TopicMap, warnings: list[str]) -> tuple[np.ndarray, np.ndarray]:
    spec = tm.pose
    schema, msgs = _messages(path, c, spec.topic, "pose", "ingest.topics.pose.topic", POSE_KINDS[spec.kind])
    static_schema, static_msgs = None, []
    if spec.static_topic and c.messages.get(spec.static_topic):
        static_schema, static_msgs = _messages(
            path,
            c,
            spec.static_topic,
            "static transform",
            "ingest.topics.pose.static_topic",
            POSE_KINDS["transform"],
        )
    return ego_poses(path, spec, schema, msgs, static_schema, static_msgs, warnings)


def _image_format(path, topic: str, cam: str, fmt: str) -> str:
    fmt_l = fmt.lower()
    if "png" in fmt_l:
        return "png"
    if "jpeg" in fmt_l or "jpg" in fmt_l:
        return "jpeg"
    raise LogError(
        path,
        topic,
        f"camera '{cam}' frames are {fmt!r}; ingest takes JPEG or PNG compressed images: "
        "re-export the camera topic as JPEG",
    )


def _cameras(path, c: _Collected, tm: TopicMap):
    stamps, data, formats = {}, {}, {}
    for cam in CAMERAS:
        topic = tm.camera_topic(cam)
        schema, msgs = _messages(
            path, c, topic, f"camera '{cam}'", f"ingest.topics.cameras.{cam}", CAMERA_SCHEMAS
        )
        images = [image_of(m, schema) for _, m in msgs]
        t = np.array(
            [
                im.stamp_ns if tm.time_source == "header" and im.stamp_ns else lt
                for im, (lt, _) in zip(images, msgs, strict=True)
            ],
            dtype=np.int64,
        )
        order = np.argsort(t, kind="stable")
        t = t[order]
        dt = np.diff(t)
        if (dt <= 0).any():
            j = int(np.argmax(dt <= 0)) + 1
            raise LogError(
                path,
                topic,
                f"camera '{cam}' has two frames stamped {t[j]} ns (frames {j - 1} and {j} "
                f"in time order); fix the recorder's clock, or set ingest.topics.pose.time_source to "
                "'log_time' if only the header stamps are wrong",
            )
        kinds = {_image_format(path, topic, cam, images[i].format) for i in order}
        if len(kinds) > 1:
            raise LogError(
                path, topic, f"camera '{cam}' mixes {sorted(kinds)} frames; re-export it in one format"
            )
        stamps[cam], data[cam], formats[cam] = t, [images[i].data for i in order], kinds.pop()
    return stamps, data, formats


def scene_snapshot(msg, log_time: int = 0, time_source: str = "header") -> tuple[int, SceneSnapshot]:
    """A decoded foxglove.SceneUpdate -> (stamp ns, SceneSnapshot) with its cubes and lines."""
    boxes, colors, ids, lines, lcols = [], [], [], [], []
    ns = None
    for ent in msg.entities:
        if ns is None and ent.HasField("timestamp"):
            ns = (time_source == "header" and proto_stamp_ns(ent)) or int(log_time)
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


def _open_problem(path: Path) -> str | None:
    """Why `path` cannot be read as a file, or None."""
    if path.is_symlink() and not path.exists():
        return (
            f"dangling symlink (it points to {os.readlink(path)!r}, which does not exist); fix or remove "
            "the link in the log directory"
        )
    try:
        st = path.stat()
    except FileNotFoundError:
        return "file not found; check ingest.sources"
    except OSError as e:
        why = f"{type(e).__name__}: {e.strerror or e}"
        return f"cannot stat the file ({why}); check ingest.sources and the permissions"
    if not path.is_file():
        return "not a regular file; remove it from the log directory"
    if st.st_size == 0:
        return (
            "empty file (0 bytes): the recording or copy never completed; copy it again or remove it from "
            "the log directory"
        )
    return None


def _read(path: Path, wanted: set[str]) -> _Collected:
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
            return _read_indexed(path, f, wanted)
        except _NeedsStream as why:
            f.seek(0)
            c = _read_stream(path, f, path.stat().st_size, wanted)
            if c.error is not None:
                c.error = f"{why}; stream read stopped at: {c.error}"
            return c


def read_log(
    path,
    topic_map: TopicMap = DEFAULT_TOPICS,
    *,
    allow_truncated: bool = True,
    read_scene: bool = True,
    scenarios: ScenarioTable | None = None,
) -> RawLog:
    """Read the cameras, poses, scenario metadata (and scene, if any) of one MCAP log.

    scenarios: a sidecar table giving the scenario of logs without (or with an incomplete) metadata record.
    Raises LogError for a missing, empty, non-MCAP or unusable file (see the module docstring).
    """
    path = Path(path)
    problem = _open_problem(path)
    if problem:
        raise LogError(path, None, problem)
    wanted = set(topic_map.topics) - ({topic_map.scene} if not read_scene else set())
    try:
        c = _read(path, wanted)
    except OSError as e:
        raise LogError(
            path, None, f"cannot read the file ({type(e).__name__}: {e}); check permissions"
        ) from None
    warnings: list[str] = []
    damage = c.error or (f"{len(c.lost)} damaged chunk(s): {c.lost[0][2]}" if c.lost else None)
    if damage and not allow_truncated:
        raise LogError(path, None, f"truncated or damaged MCAP ({damage}); {_RECOVER_HINT}")
    if c.error:
        n = sum(len(v) for v in c.messages.values())
        warnings.append(f"truncated or damaged MCAP ({c.error}): kept the {n} messages before the damage")
    try:
        metadata = scenario_metadata(path, c.metadata, topic_map.metadata, scenarios, warnings)
        cam_ns, jpeg, formats = _cameras(path, c, topic_map)
        pose_ns, pose = _poses(path, c, topic_map, warnings)
    except LogError as e:
        if damage:
            raise LogError(
                path,
                e.topic,
                f"{e.reason} [the file is truncated or damaged ({damage}) and what could "
                f"be read is not usable: {_RECOVER_HINT}]",
            ) from None
        raise
    t0 = int(min(int(v[0]) for v in cam_ns.values()))
    for start, end, why in c.lost:
        warnings.append(
            f"damaged chunk skipped ({why}): messages logged {(start - t0) / 1e9:.2f} s .. "
            f"{(end - t0) / 1e9:.2f} s (log_time {start} .. {end} ns) are lost; the windows that need "
            f"them are rejected, the rest of the file is read; {_RECOVER_HINT}"
        )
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
        truncated=damage is not None,
        warnings=tuple(warnings),
        image_format=formats,
        lost=tuple((start, end) for start, end, _ in c.lost),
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
