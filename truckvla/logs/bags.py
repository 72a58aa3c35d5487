"""A rosbag2 bag directory as one log: its metadata.yaml and the parts it lists.

`ros2 bag record -o NAME` writes NAME/metadata.yaml (format version, storage, the relative file paths in
recording order, per-file start and duration, per-topic types and message counts, compression,
custom_data) and the parts NAME_0.<ext>, NAME_1.<ext>, ... (`--max-bag-duration` / `--max-bag-size`
split a recording). `bag_info` reads and checks it; the reader (truckvla.logs.mcap_reader) reads every
part and joins them into one timeline, so windows across a split are kept.

Storage: `mcap` parts are read by the MCAP reader (damaged chunks and cut-off parts as for any MCAP
file); `sqlite3` parts (`*.db3`) through rosbags' reader (the `rosbags` package), which reads both.
Compression: `file` (each part is `*.<ext>.zstd`) is undone part by part; `message` (each message's
payload is zstd-compressed) is undone message by message; any other format is rejected by name.
A directory without metadata.yaml whose files are all NAME_<k> parts (a recording that was killed) is
read in part order with a warning that `ros2 bag reindex` would rewrite its metadata.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import yaml

from truckvla.logs.errors import LogError
from truckvla.logs.files import BAG_METADATA, bag_parts, is_log_file

STORAGES = {"mcap": ".mcap", "sqlite3": ".db3"}
_REINDEX = "`ros2 bag reindex BAG` rewrites it from the parts"
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml: a split bag's metadata.yaml is long


@dataclass(frozen=True)
class BagInfo:
    path: Path  # the bag directory
    storage: str  # "mcap" or "sqlite3"
    parts: tuple[Path, ...]  # in recording order
    compression_mode: str  # "", "file" or "message"
    topics: dict[str, tuple[str, int]] = field(default_factory=dict)  # topic -> (type, message count)
    custom_data: dict[str, str] = field(default_factory=dict)
    unlisted: tuple[Path, ...] = ()  # files in the directory that metadata.yaml does not list
    has_metadata: bool = True


def _fail(bag: Path, what: str, reason: str) -> LogError:
    return LogError(bag, f"{BAG_METADATA}{':' + what if what else ''}", reason)


def _storage_of(name: str) -> str | None:
    for storage, ext in STORAGES.items():
        if name.endswith(ext) or name.endswith(ext + ".zstd"):
            return storage
    return None


def bag_info(bag: str | Path) -> BagInfo:
    """The bag's metadata.yaml, checked: LogError naming the bag, the field or part, and the fix."""
    bag = Path(bag)
    meta_path = bag / BAG_METADATA
    if not meta_path.is_file():
        parts = bag_parts(bag)
        if not parts:
            raise LogError(bag, None, f"a directory without {BAG_METADATA} or bag parts named {bag.name}_<k>")
        storages = {_storage_of(p.name) for p in parts}
        zipped = {p.name.endswith(".zstd") for p in parts}
        if len(storages) > 1 or len(zipped) > 1:
            raise _fail(bag, "", f"no {BAG_METADATA} and the parts mix storages or compression "
                                 f"({', '.join(p.name for p in parts)}): {_REINDEX}")
        return BagInfo(bag, storages.pop(), tuple(parts), "file" if zipped.pop() else "",
                       has_metadata=False)
    try:
        raw = yaml.load(meta_path.read_text(), Loader=_LOADER)
        info = raw["rosbag2_bagfile_information"]
    except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
        raise _fail(bag, "", f"unreadable ({type(e).__name__}: {e}); {_REINDEX}") from None
    storage = str(info.get("storage_identifier") or "")
    if storage not in STORAGES:
        raise _fail(bag, "storage_identifier", f"storage {storage!r} is not one ingest reads "
                    f"({', '.join(STORAGES)}); convert the bag with `ros2 bag convert` to mcap")
    mode = str(info.get("compression_mode") or "").lower()
    mode = "" if mode == "none" else mode
    fmt = str(info.get("compression_format") or "").lower()
    if mode not in ("", "file", "message"):
        raise _fail(bag, "compression_mode", f"unknown compression mode {mode!r} (rosbag2 writes file or "
                                             "message); re-record or `ros2 bag convert` the bag")
    if mode and fmt != "zstd":
        raise _fail(bag, "compression_format", f"{mode}-compressed with {fmt or 'no format'!r}: ingest "
                    "undoes zstd only; decompress the bag with `ros2 bag convert` (no compression)")
    names = [Path(str(p)).name for p in info.get("relative_file_paths") or []]
    if not names:
        raise _fail(bag, "relative_file_paths", f"the bag lists no parts; {_REINDEX}")
    parts = tuple(bag / n for n in names)
    missing = [p.name for p in parts if not p.is_file()]
    if missing:
        raise _fail(bag, "relative_file_paths", f"part(s) {', '.join(missing)} listed in {BAG_METADATA} "
                    f"are missing from the bag directory ({len(parts)} parts in all): copy the whole bag "
                    "directory")
    wrong = [p.name for p in parts if _storage_of(p.name) != storage]
    if wrong:
        raise _fail(bag, "relative_file_paths", f"part(s) {', '.join(wrong)} are not {storage} storage as "
                                                f"storage_identifier says; {_REINDEX}")
    if (mode == "file") != all(p.name.endswith(".zstd") for p in parts):
        raise _fail(bag, "compression_mode", f"compression_mode is {mode or 'none'!r} but the parts are "
                    f"{', '.join(p.name for p in parts)}; {_REINDEX}")
    topics = {}
    for entry in info.get("topics_with_message_count") or []:
        try:
            tm = entry["topic_metadata"]
            topics[str(tm["name"])] = (str(tm.get("type", "")), int(entry.get("message_count", 0)))
        except (KeyError, TypeError, ValueError):
            continue
    listed = {p.resolve() for p in parts} | {meta_path.resolve()}
    unlisted = tuple(p for p in sorted(bag.iterdir()) if p.resolve() not in listed)
    custom = {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}
    return BagInfo(bag, storage, parts, mode, topics, custom, unlisted)


def unlisted_warnings(info: BagInfo) -> list[str]:
    """One warning per file in the bag directory that is not read (not a part metadata.yaml lists)."""
    out = []
    for p in info.unlisted:
        what = "a log file" if is_log_file(p) else "a file"
        out.append(f"{p.name}: {what} in the bag directory that {BAG_METADATA} does not list: not read "
                   f"(a part of another recording? {_REINDEX} if it belongs to this one)")
    if not info.has_metadata:
        out.append(f"{BAG_METADATA} is missing (the recording never closed): read the parts "
                   f"{', '.join(p.name for p in info.parts)} in index order; {_REINDEX}")
    return out
