"""ROS 2 bags as `ros2 bag record` lays them out, written with `rosbags` (an independent rosbag2 writer).

`write_bag(bag, messages)` writes a bag directory BAG/ with metadata.yaml and its parts: one part, or one
per `split_s` boundary (as `--max-bag-duration` splits a recording: BAG_0.mcap, BAG_1.mcap, ... each a
complete file with every topic's connection), in mcap or sqlite3 storage, with `--compression-mode file`
(BAG_<k>.mcap.zstd) or `message`, or zstd chunks (`chunk_zstd`, the mcap storage presets). Messages are
the dicts of tests/foreign_logs.py (`ros2_messages`), serialized by rosbags' typestore.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
_BASIC = {"str", "int", "float", "bool"}


def to_ros(msgtype: str, value: dict):
    """A message dict -> the typestore's message object of `msgtype`."""
    cls = TYPESTORE.types[msgtype]
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name == "__msgtype__":
            continue
        kwargs[f.name] = _field(f.type, value[f.name])
    return cls(**kwargs)


def _field(tp: str, value):
    if tp in _BASIC:
        return value
    if tp.startswith("np.ndarray"):
        dtype = np.dtype(tp.rsplit("np.", 1)[1].rstrip("]"))
        if isinstance(value, bytes | bytearray):
            return np.frombuffer(value, dtype)
        return np.asarray(value, dtype)
    if tp.startswith("list["):
        inner = tp[5:-1]
        return [_field(inner, v) for v in value]
    return to_ros(tp.replace("__", "/"), value)


def write_bag(
    bag: Path,
    messages: list[tuple[int, str, str, dict]],
    *,
    storage: str = "mcap",
    split_s: tuple[float, ...] = (),
    compression: str = "",
    chunk_zstd: bool = False,
    custom_data: dict[str, str] | None = None,
    start_ns: int | None = None,
) -> list[Path]:
    """Write `messages` [(log_time, topic, type, dict)] as bag directory `bag`; returns its parts.

    split_s: seconds after start_ns (default: the first log_time) at which a new part begins.
    compression: "" | "file" | "message" (zstd, as `ros2 bag record --compression-mode`).
    """
    bag = Path(bag)
    msgs = sorted(messages, key=lambda m: m[0])
    start = msgs[0][0] if start_ns is None else start_ns
    bounds = [start + int(s * 1e9) for s in split_s]
    groups: list[list] = [[] for _ in range(len(bounds) + 1)]
    for m in msgs:
        groups[sum(m[0] >= b for b in bounds)].append(m)
    topics = {}  # every part has every topic's connection, as rosbag2 writes them
    for _, topic, msgtype, _ in msgs:
        topics.setdefault(topic, msgtype)
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    bag.mkdir(parents=True)
    infos, parts = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k, group in enumerate(groups):
            name = f"{bag.name}_{k}"
            writer = Writer(Path(tmp) / name, version=9, storage_plugin=plugin)
            if compression:
                mode = {"file": CompressionMode.FILE, "message": CompressionMode.MESSAGE}[compression]
                writer.set_compression(mode, CompressionFormat.ZSTD)
            elif chunk_zstd:
                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            for key, value in (custom_data or {}).items():
                writer.set_custom_data(key, value)
            with writer:
                conns = {t: writer.add_connection(t, mt, typestore=TYPESTORE) for t, mt in topics.items()}
                for lt, topic, msgtype, msg in group:
                    writer.write(conns[topic], lt, TYPESTORE.serialize_cdr(to_ros(msgtype, msg), msgtype))
            info = yaml.safe_load((Path(tmp) / name / "metadata.yaml").read_text())
            info = info["rosbag2_bagfile_information"]
            (part,) = info["relative_file_paths"]
            shutil.move(Path(tmp) / name / part, bag / part)
            infos.append(info)
            parts.append(bag / part)
    _write_metadata(bag, infos)
    return parts


def _write_metadata(bag: Path, infos: list[dict]) -> None:
    """One metadata.yaml for the parts, as rosbag2 writes it after a split recording."""
    merged = dict(infos[0])
    merged["relative_file_paths"] = [p for i in infos for p in i["relative_file_paths"]]
    merged["files"] = [f for i in infos for f in i["files"]]
    starts = [f["starting_time"]["nanoseconds_since_epoch"] for f in merged["files"] if f["message_count"]]
    ends = [
        f["starting_time"]["nanoseconds_since_epoch"] + f["duration"]["nanoseconds"]
        for f in merged["files"]
        if f["message_count"]
    ]
    merged["starting_time"] = {"nanoseconds_since_epoch": min(starts)}
    merged["duration"] = {"nanoseconds": max(ends) - min(starts)}
    merged["message_count"] = sum(i["message_count"] for i in infos)
    counts: dict[str, int] = {}
    for info in infos:
        for entry in info["topics_with_message_count"]:
            name = entry["topic_metadata"]["name"]
            counts[name] = counts.get(name, 0) + entry["message_count"]
    for entry in merged["topics_with_message_count"]:
        entry["message_count"] = counts[entry["topic_metadata"]["name"]]
    (bag / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": merged}))
