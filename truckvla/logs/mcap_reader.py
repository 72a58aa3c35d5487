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

import contextlib
import math
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

from truckvla.logs.bags import BagInfo, bag_info, unlisted_warnings
from truckvla.logs.clocks import Fault, Offset, clock_steps, offset_faults
from truckvla.logs.errors import LogError
from truckvla.logs.messages import CDR_READERS, image_of, proto_stamp_ns, schema_name
from truckvla.logs.poses import EgoTrack, ego_poses
from truckvla.logs.scenarios import ScenarioTable, scenario_metadata
from truckvla.logs.topics import (
    CAMERA_SCHEMAS,
    CAMERAS,
    DEFAULT_TOPICS,
    METADATA_KEYS,
    POSE_KINDS,
    SCENE_SCHEMA,
    TopicMap,
)

__all__ = ["LogError", "RawLog", "SceneSnapshot", "decode_jpeg", "read_log", "read_topic", "scene_snapshot"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"  # a zstd frame: rosbag2's --compression-mode message payloads
CHUNK_COMPRESSIONS = ("", "zstd", "lz4")  # what the mcap library decompresses
_SPOOL_BYTES = 512 << 20  # a decompressed *.mcap.zstd part stays in memory up to this size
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
    # z, roll, pitch at pose_t (z in the world frame, roll/pitch ZYX Euler angles); empty or all zero
    # when the log's poses are planar
    attitude: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    faults: tuple[Fault, ...] = ()  # stretches windows must not use (clock steps, TF jumps); ns, log clock
    link_t: dict[str, np.ndarray] = field(default_factory=dict)  # moving TF links above the vehicle's (s)

    @property
    def has_3d(self) -> bool:
        """Whether the poses carry a third dimension (any z, roll or pitch)."""
        return bool(len(self.attitude)) and bool(np.any(self.attitude != 0))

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
    lost_log: dict[str, list[int]] = field(default_factory=dict)  # topic -> log_times of lost messages
    bag: BagInfo | None = None

    def merge(self, part: _Collected, name: str, bag: Path, record: str) -> None:
        """Append the next part of a split bag (`name`: the part's file name)."""
        for topic, schema in part.channels.items():
            if self.channels.setdefault(topic, schema) != schema:
                raise LogError(bag, topic, f"part {name} carries it as {schema!r}, the parts before it as "
                               f"{self.channels[topic]!r}: one topic must keep its type across a bag")
        for topic, msgs in part.messages.items():
            self.messages.setdefault(topic, []).extend(msgs)
        for key, rec in part.metadata.items():
            if key == record and key in self.metadata and self.metadata[key] != rec:
                raise LogError(bag, f"metadata:{record}", f"part {name}'s '{record}' record {rec} differs "
                               f"from the earlier parts' {self.metadata[key]}: one bag is one scenario")
            self.metadata.setdefault(key, rec)
        self.lost += [(a, b, f"part {name}: {why}") for a, b, why in part.lost]
        for topic, times in part.lost_log.items():
            self.lost_log.setdefault(topic, []).extend(times)
        if part.error:
            self.error = "; ".join(filter(None, [self.error, f"part {name}: {part.error}"]))


class _NeedsStream(Exception):
    pass


def _generic_decoder(path, channel: Channel, schema: Schema | None, factories):
    try:
        dec = next(filter(None, (f.decoder_for(channel.message_encoding, schema) for f in factories)), None)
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
    return dec


def _decode_all(path, raw: list[tuple[Schema | None, Channel, Message]], out: _Collected) -> None:
    factories = (ProtobufDecoders(), Ros2Decoders())
    decoders: dict[int, object] = {}
    for schema, channel, message in raw:
        dec = decoders.get(channel.id)
        if dec is None:
            fast = CDR_READERS.get(schema_name(schema.name)) if schema is not None else None
            if fast is not None and channel.message_encoding == "cdr" and schema.encoding == "ros2msg":
                dec = _direct(fast, lambda c=channel, s=schema: _generic_decoder(path, c, s, factories))
            else:
                dec = _generic_decoder(path, channel, schema, factories)
            decoders[channel.id] = dec
        data = message.data
        if data[:4] == ZSTD_MAGIC and channel.message_encoding == "cdr":  # never a CDR header
            try:
                data = zstandard.ZstdDecompressor().decompressobj().decompress(data)
            except zstandard.ZstdError as e:
                raise LogError(
                    path,
                    channel.topic,
                    f"message at log_time {message.log_time} is zstd-compressed (a --compression-mode "
                    f"message bag) and does not decompress ({e}); copy the bag again",
                ) from None
        try:
            decoded = dec(data)
        except Exception as e:
            raise LogError(
                path,
                channel.topic,
                f"message at log_time {message.log_time} does not decode as "
                f"{getattr(schema, 'name', '?')} ({type(e).__name__}); the file is corrupt: "
                f"{_RECOVER_HINT}",
            ) from e
        out.messages.setdefault(channel.topic, []).append((message.log_time, decoded))


def _direct(fast, make_generic):
    """The direct CDR reader; the generic decoder (made on first need) where it does not take the payload."""
    generic = []

    def decode(data: bytes):
        try:
            return fast(data)
        except (ValueError, struct.error, UnicodeDecodeError):
            if not generic:
                generic.append(make_generic())
            return generic[0](data)

    return decode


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
    _check_compression(path, {index.compression for index in summary.chunk_indexes})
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
            chunk = Chunk.read(ReadDataStream(f))
            records = breakup_chunk(chunk, validate_crc=True)
            if chunk.uncompressed_crc == 0:  # no CRC to catch damage: its message index must agree
                _check_counts(f, index, records)
        except Exception as e:
            out.lost.append((index.message_start_time, index.message_end_time, f"{type(e).__name__}: {e}"))
            _lost_times(f, summary, index, ids, out)
            continue
        for rec in records:
            if isinstance(rec, Message) and rec.channel_id in ids:
                ch = summary.channels[rec.channel_id]
                raw.append((summary.schemas.get(ch.schema_id), ch, rec))
    if out.lost and not raw:
        raise _NeedsStream(f"every chunk is damaged ({out.lost[0][2]})")
    _decode_all(path, raw, out)
    return out


def _check_compression(path, found: set[str]) -> None:
    unknown = sorted(found - set(CHUNK_COMPRESSIONS))
    if unknown:
        raise LogError(
            path,
            None,
            f"chunks compressed with {', '.join(map(repr, unknown))}, which the MCAP reader does not "
            "decompress (it reads zstd, lz4 or uncompressed chunks); re-compress the file with `mcap "
            "compress --compression zstd` (mcap CLI) or re-export it",
        )


class _CountMismatch(Exception):
    pass


def _check_counts(f: BinaryIO, index, records) -> None:
    """A chunk written without a CRC (rosbags' writer, some recorders): the messages it parsed into must
    be those its message index records count, per channel, or its bytes are damaged."""
    counted: dict[int, int] = {}
    for rec in records:
        if isinstance(rec, Message):
            counted[rec.channel_id] = counted.get(rec.channel_id, 0) + 1
    for channel_id, offset in index.message_index_offsets.items():
        f.seek(offset + 1 + 8 + 2)  # opcode, length, channel id
        listed = int.from_bytes(f.read(4), "little") // 16
        if counted.get(channel_id, 0) != listed:
            raise _CountMismatch(
                f"the chunk parses into {counted.get(channel_id, 0)} messages of channel {channel_id}, its "
                f"message index lists {listed} (a chunk without CRC whose bytes are damaged)"
            )


def _lost_times(f: BinaryIO, summary, index, ids: set[int], out: _Collected) -> None:
    """The log_times of a damaged chunk's messages, per topic, from its message index records (written
    after the chunk, so usually intact); the chunk's start time for every wanted topic where not."""
    for channel_id, offset in index.message_index_offsets.items():
        if channel_id not in ids:
            continue
        topic = summary.channels[channel_id].topic
        try:
            f.seek(offset + 1 + 8)
            times = [t for t, _ in MessageIndex.read(ReadDataStream(f)).records]
        except Exception:
            times = [index.message_start_time]
        out.lost_log.setdefault(topic, []).extend(times)


def _read_stream(path, f: BinaryIO, size: int, wanted: set[str]) -> _Collected:
    """Records in file order from the start, stopping at the first damaged record."""
    out = _Collected()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    raw = []
    complete = False
    def records():
        for rec in StreamReader(f, validate_crcs=True, record_size_limit=size, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                _check_compression(path, {rec.compression})
                yield from breakup_chunk(rec, validate_crc=True)
            else:
                yield rec

    try:
        for rec in records():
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
    except LogError:
        raise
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


@dataclass(frozen=True)
class Checks:
    """How far a log's clocks and poses may stray (params ingest.clock_tolerance_s, jump_tolerance_m)."""

    clock_tolerance_s: float = 0.2
    jump_tolerance_m: float = 0.5
    strict: bool = False  # a topic whose clock disagrees with the log's rejects the log (ingest.strict)


def _poses(path, c: _Collected, tm: TopicMap, warnings: list[str], checks: Checks, origin: int) -> EgoTrack:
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
    return ego_poses(
        path,
        spec,
        schema,
        msgs,
        static_schema,
        static_msgs,
        warnings,
        clock_tolerance_s=checks.clock_tolerance_s,
        jump_tolerance_m=checks.jump_tolerance_m,
        origin_ns=origin,
    )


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


def image_kind(data: bytes) -> str | None:
    """"jpeg" or "png" by the bytes' signature, None when they are neither."""
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    return None


def _frame_kinds(path, topic: str, cam: str, images, warnings: list[str]) -> str:
    """The camera's image format by the frames' bytes (the format field only where the bytes are neither
    JPEG nor PNG, e.g. a damaged frame); a warning where the field says otherwise."""
    fields = {im.format for im in images}
    kinds, disagree = [], 0
    for im in images:
        kind = image_kind(im.data)
        if kind is None:  # not an image by its bytes: the field decides (and names itself if it is wrong)
            kind = _image_format(path, topic, cam, im.format)
        elif kind != _field_kind(im.format):
            disagree += 1
        kinds.append(kind)
    found = set(kinds)
    if len(found) > 1:
        raise LogError(path, topic,
                       f"camera '{cam}' mixes {sorted(found)} frames; re-export it in one format")
    kind = found.pop()
    if disagree:
        said = ", ".join(sorted(repr(f) for f in fields))
        warnings.append(
            f"{topic}: {disagree} of {len(images)} frames are {kind.upper()} by their bytes while their "
            f"format field says {said}: read as {kind} (the bytes decide); fix the publisher's format field"
        )
    return kind


def _field_kind(fmt: str) -> str | None:
    fmt_l = fmt.lower()
    return "png" if "png" in fmt_l else "jpeg" if ("jpeg" in fmt_l or "jpg" in fmt_l) else None


@dataclass
class _Camera:
    stamps: np.ndarray  # ns, increasing
    data: list[bytes]
    kind: str
    offset: Offset | None
    faults: list[Fault]


def _cameras(path, c: _Collected, tm: TopicMap, warnings: list[str], checks: Checks, origin: int):
    out: dict[str, _Camera] = {}
    for cam in CAMERAS:
        topic = tm.camera_topic(cam)
        schema, msgs = _messages(
            path, c, topic, f"camera '{cam}'", f"ingest.topics.cameras.{cam}", CAMERA_SCHEMAS
        )
        images = [image_of(m, schema) for _, m in msgs]
        lt = np.array([t for t, _ in msgs], dtype=np.int64)
        header = tm.time_source == "header"
        stamps = [im.stamp_ns if header and im.stamp_ns else at for im, at in zip(images, lt, strict=True)]
        t = np.array(stamps, dtype=np.int64)
        offset, faults = None, []
        if header:
            by_receipt = np.argsort(lt, kind="stable")
            keep, faults, offset = clock_steps(topic, lt[by_receipt], t[by_receipt], checks.clock_tolerance_s,
                                               origin, camera=cam)
            if not keep.all():
                kept = np.sort(by_receipt[keep])
                images, t = [images[i] for i in kept], t[kept]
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
        images = [images[i] for i in order]
        kind = _frame_kinds(path, topic, cam, images, warnings)
        out[cam] = _Camera(t, [im.data for im in images], kind, offset, faults)
    return out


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
    if path.is_dir():
        return None  # a bag directory: truckvla.logs.bags checks it
    if not path.is_file():
        return "not a regular file; remove it from the log directory"
    if st.st_size == 0:
        return (
            "empty file (0 bytes): the recording or copy never completed; copy it again or remove it from "
            "the log directory"
        )
    return None


@contextlib.contextmanager
def _mcap_bytes(path: Path):
    """(file object, size) of an MCAP file's bytes: the file, or a *.zstd file decompressed (in memory
    up to _SPOOL_BYTES, then in a temporary file)."""
    if not path.name.endswith(".zstd"):
        with open(path, "rb") as f:
            yield f, path.stat().st_size
        return
    with open(path, "rb") as raw, tempfile.SpooledTemporaryFile(max_size=_SPOOL_BYTES) as out:
        try:
            zstandard.ZstdDecompressor().copy_stream(raw, out)
        except zstandard.ZstdError as e:
            raise LogError(
                path,
                None,
                f"a zstd-compressed file (rosbag2 --compression-mode file) that does not decompress ({e}): "
                "the copy is damaged or cut short; copy it again from the recorder",
            ) from None
        size = out.tell()
        out.seek(0)
        yield out, size


def _read(path: Path, wanted: set[str]) -> _Collected:
    with _mcap_bytes(path) as (f, size):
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
            c = _read_stream(path, f, size, wanted)
            if c.error is not None:
                c.error = f"{why}; stream read stopped at: {c.error}"
            return c


def _read_sqlite(path: Path, wanted: set[str]) -> _Collected:
    """A sqlite3-storage bag (a bag directory, or one *.db3 file) through rosbags' reader: it undoes
    file and message compression; each message is decoded as the MCAP path decodes it (mcap-ros2-support,
    from the bag's message definitions, or the standard ones of rosbags' typestore where the bag has none)."""
    out = _Collected()
    raw: list[tuple[Schema | None, Channel, Message]] = []
    with contextlib.ExitStack() as stack:
        if path.is_file() and path.name.endswith(".zstd"):  # a lone file-compressed part
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory())) / path.name[: -len(".zstd")]
            with _mcap_bytes(path) as (f, _), open(tmp, "wb") as dst:
                dst.write(f.read())
            path_read = tmp
        else:
            path_read = path
        _read_sqlite_into(path, path_read, wanted, out, raw)
    _decode_all(path, raw, out)
    return out


def _read_sqlite_into(path: Path, path_read: Path, wanted, out: _Collected, raw: list) -> None:
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = None
    try:
        with Reader(path_read) as reader:
            channels = {}
            for conn in reader.connections:
                out.channels.setdefault(conn.topic, schema_name(conn.msgtype))
                if conn.topic not in wanted:
                    continue
                text = conn.msgdef.data if conn.msgdef.format == MessageDefinitionFormat.MSG else ""
                if not text:  # a bag older than Iron stores no definitions: the standard ones
                    store = store or get_typestore(Stores.LATEST)
                    if conn.msgtype in store.types:
                        text = store.generate_msgdef(conn.msgtype, ros_version=2)[0]
                schema = Schema(id=conn.id, name=conn.msgtype, encoding="ros2msg", data=text.encode())
                channel = Channel(id=conn.id, topic=conn.topic, message_encoding="cdr", metadata={},
                                  schema_id=conn.id)
                channels[conn.id] = (schema, channel)
            wanted_conns = [c for c in reader.connections if c.id in channels]
            for seq, (conn, timestamp, data) in enumerate(reader.messages(connections=wanted_conns)):
                schema, channel = channels[conn.id]
                message = Message(channel_id=channel.id, log_time=timestamp, data=bytes(data),
                                  publish_time=timestamp, sequence=seq)
                raw.append((schema, channel, message))
    except LogError:
        raise
    except Exception as e:
        raise LogError(
            path,
            None,
            f"the sqlite3 bag does not read ({type(e).__name__}: {e}); check it with `ros2 bag info`, or "
            "convert it to MCAP with `ros2 bag convert`",
        ) from None


def _read_bag(bag: Path, wanted: set[str], record: str) -> _Collected:
    """Every part of a bag directory joined into one timeline (see truckvla.logs.bags)."""
    info = bag_info(bag)
    if info.storage == "sqlite3":
        out = _read_sqlite(bag, wanted) if info.has_metadata else _Collected()
        if not info.has_metadata:
            for part in info.parts:
                out.merge(_read_sqlite(part, wanted), part.name, bag, record)
    else:
        out = _Collected()
        for part in info.parts:
            try:
                c = _read(part, wanted)
            except LogError as e:
                raise LogError(bag, e.topic, f"part {part.name}: {e.reason}") from None
            out.merge(c, part.name, bag, record)
    out.bag = info
    if record not in out.metadata and set(info.custom_data) & set(METADATA_KEYS):
        out.metadata[record] = {k: v for k, v in info.custom_data.items() if k in (*METADATA_KEYS, "corpus")}
    elif record in out.metadata:
        rec = out.metadata[record]
        for key in set(info.custom_data) & set(rec) & set(METADATA_KEYS):
            if info.custom_data[key] != rec[key]:
                raise LogError(bag, f"metadata:{record}.{key}", f"the '{record}' record says {rec[key]!r}, "
                               f"metadata.yaml's custom_data says {info.custom_data[key]!r}; make them agree")
    return out


def _collect(path: Path, wanted: set[str], record: str) -> _Collected:
    if path.is_dir():
        return _read_bag(path, wanted, record)
    if path.name.endswith((".db3", ".db3.zstd")):
        return _read_sqlite(path, wanted)
    return _read(path, wanted)


def read_topic(path, topic: str, record: str = "scenario") -> tuple[str, list[tuple[int, object]], list[str]]:
    """One more topic of a log read_log reads (an MCAP file, a bag directory, a *.db3): its schema name
    ("" when the log has no such topic), its [(log_time, decoded message)] in log order, and every topic
    of the log (for the error a caller writes)."""
    c = _collect(Path(path), {topic}, record)
    msgs = sorted(c.messages.get(topic, []), key=lambda m: m[0])
    return c.channels.get(topic, ""), msgs, sorted(c.channels)


def _t0(c: _Collected, tm: TopicMap, cams: dict[str, _Camera], warnings: list[str]) -> int:
    """The time origin: the earliest camera frame's stamp, counting frames lost with a damaged chunk
    (their log_time from the chunk's message index, moved onto the camera's clock by its offset), so
    window ids count from the log's start whatever was lost."""
    first = int(min(int(cam.stamps[0]) for cam in cams.values()))
    t0 = first
    for name, cam in cams.items():
        lost = c.lost_log.get(tm.camera_topic(name))
        if lost:
            shift = int(round(cam.offset.median_s * 1e9)) if cam.offset is not None else 0
            t0 = min(t0, int(min(lost)) + shift)
    if t0 < first:
        warnings.append(
            f"the first {(first - t0) / 1e9:.2f} s of camera frames were lost with a damaged chunk: the time "
            "origin is the first frame the chunk index records (its log_time on the camera's clock), so "
            "window ids count from the log's start"
        )
    return t0


def read_log(
    path,
    topic_map: TopicMap = DEFAULT_TOPICS,
    *,
    allow_truncated: bool = True,
    read_scene: bool = True,
    scenarios: ScenarioTable | None = None,
    checks: Checks = Checks(),
    require_scenario: bool = True,
) -> RawLog:
    """Read the cameras, poses, scenario metadata (and scene, if any) of one log: an MCAP file (or its
    *.mcap.zstd), a rosbag2 bag directory, or a *.db3 file.

    scenarios: a sidecar table giving the scenario of logs without (or with an incomplete) metadata record.
    require_scenario=False: a log without one is read all the same, with empty `metadata` (a preview).
    Raises LogError for a missing, empty, non-MCAP or unusable file (see the module docstring).
    """
    path = Path(path)
    problem = _open_problem(path)
    if problem:
        raise LogError(path, None, problem)
    wanted = set(topic_map.topics) - ({topic_map.scene} if not read_scene else set())
    try:
        c = _collect(path, wanted, topic_map.metadata)
    except OSError as e:
        raise LogError(
            path, None, f"cannot read the file ({type(e).__name__}: {e}); check permissions"
        ) from None
    warnings: list[str] = unlisted_warnings(c.bag) if c.bag is not None else []
    damage = c.error or (f"{len(c.lost)} damaged chunk(s): {c.lost[0][2]}" if c.lost else None)
    if damage and not allow_truncated:
        raise LogError(path, None, f"truncated or damaged MCAP ({damage}); {_RECOVER_HINT}")
    if c.error:
        n = sum(len(v) for v in c.messages.values())
        warnings.append(f"truncated or damaged MCAP ({c.error}): kept the {n} messages before the damage")
    if c.bag is not None and c.bag.has_metadata:
        for topic in sorted(wanted & set(c.bag.topics)):
            listed, read = c.bag.topics[topic][1], len(c.messages.get(topic, ()))
            if listed != read:
                warnings.append(f"{topic}: metadata.yaml counts {listed} messages, the parts hold {read}")
    origin = min((t for msgs in c.messages.values() for t, _ in msgs[:1]), default=0)
    try:
        try:
            metadata = scenario_metadata(path, c.metadata, topic_map.metadata, scenarios, warnings)
        except LogError:
            if require_scenario:
                raise
            metadata = {}
        cams = _cameras(path, c, topic_map, warnings, checks, origin)
        ego = _poses(path, c, topic_map, warnings, checks, origin)
    except LogError as e:
        if damage:
            raise LogError(
                path,
                e.topic,
                f"{e.reason} [the file is truncated or damaged ({damage}) and what could "
                f"be read is not usable: {_RECOVER_HINT}]",
            ) from None
        raise
    offsets = [cam.offset for cam in cams.values() if cam.offset is not None] + list(ego.offsets)
    for problem in offset_faults(offsets, checks.clock_tolerance_s):
        if checks.strict:
            raise LogError(path, None, f"{problem} [ingest.strict refuses a log whose clocks disagree]")
        warnings.append(problem)
    t0 = _t0(c, topic_map, cams, warnings)
    for start, end, why in c.lost:
        warnings.append(
            f"damaged chunk skipped ({why}): messages logged {(start - t0) / 1e9:.2f} s .. "
            f"{(end - t0) / 1e9:.2f} s (log_time {start} .. {end} ns) are lost; the windows that need "
            f"them are rejected, the rest of the file is read; {_RECOVER_HINT}"
        )
    scene_t, scene = _scene(c, topic_map, t0, warnings) if read_scene else (np.zeros(0), ())
    faults = tuple(f for cam in cams.values() for f in cam.faults) + ego.faults
    return RawLog(
        path=path,
        metadata=metadata,
        pose_t=(ego.t - t0) / 1e9,
        pose=ego.pose,
        camera_t={name: (cam.stamps - t0) / 1e9 for name, cam in cams.items()},
        camera_jpeg={name: cam.data for name, cam in cams.items()},
        t0_ns=t0,
        scene_t=scene_t,
        scene=scene,
        records={k: dict(v) for k, v in c.metadata.items()},
        truncated=damage is not None,
        warnings=tuple(warnings),
        image_format={name: cam.kind for name, cam in cams.items()},
        lost=tuple((start, end) for start, end, _ in c.lost),
        attitude=ego.attitude,
        faults=faults,
        link_t={name: (t - t0) / 1e9 for name, t in ego.links.items()},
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
