"""Where a corpus's logs are: MCAP files and ROS 2 bag directories under a source, at any depth.

A log is one of
  - a rosbag2 bag directory (`ros2 bag record -o NAME` writes NAME/metadata.yaml and its parts
    NAME_0.mcap, NAME_1.mcap, ... or NAME_0.db3, ...; `--compression-mode file` makes them
    NAME_0.mcap.zstd): one log, however many parts it was split into, named by its directory;
    a directory of such parts without metadata.yaml (a recording that never closed) is one too;
  - a file outside any bag directory: `*.mcap`, `*.mcap.zstd`, `*.db3` (read alone).
Everything else under a source is listed as skipped with the reason (`scan`), so nothing is left
out without a word. A source may itself be a directory of logs, a bag directory or a single file.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

BAG_METADATA = "metadata.yaml"
LOG_SUFFIXES = (".mcap", ".mcap.zstd", ".db3", ".db3.zstd")  # files read as logs (or bag parts)
_PART = re.compile(r"^(?P<bag>.+)_(?P<index>\d+)(?P<suffix>\.mcap|\.db3)(?P<zstd>\.zstd)?$")
_OTHER = {  # what a skipped file is, by suffix, and what to do about it
    ".bag": "a ROS 1 bag: convert it to a ROS 2 bag (e.g. `rosbags-convert --src X.bag --dst X`) first",
    ".zstd": "a zstd-compressed file that is not a bag part (*.mcap.zstd / *.db3.zstd)",
    ".yaml": "a YAML file outside a bag directory (a bag's metadata.yaml belongs beside its parts)",
}
NOT_A_LOG = (
    "not a log: ingest reads *.mcap, *.mcap.zstd and *.db3 files and rosbag2 bag directories "
    "(a directory with metadata.yaml and its parts)"
)


@dataclass(frozen=True)
class Skipped:
    """A path under a source that is not read, and why."""

    path: str
    reason: str


def is_log_file(path: Path) -> bool:
    return path.name.endswith(LOG_SUFFIXES)


def bag_parts(directory: Path) -> list[Path]:
    """The parts NAME_<k>.mcap|db3[.zstd] of bag directory NAME, in index order (ros2 bag record's names)."""
    found = []
    for p in directory.iterdir():
        m = _PART.match(p.name)
        if m and m["bag"] == directory.name:
            found.append((int(m["index"]), p.name, p))
    return [p for _, _, p in sorted(found)]


def is_bag(path: Path) -> bool:
    """A rosbag2 bag directory: it has metadata.yaml, or it holds only parts named after it and no
    subdirectory (a recording that never closed, so never wrote its metadata.yaml)."""
    if not path.is_dir():
        return False
    if (path / BAG_METADATA).is_file():
        return True
    children = list(path.iterdir())
    parts = bag_parts(path)
    logs = [p for p in children if is_log_file(p)]
    return bool(parts) and len(parts) == len(logs) and not any(p.is_dir() for p in children)


def log_name(path: Path) -> str:
    """A log's name: the bag directory's or the file's name (windows' `source_file`, the sidecar's `file`)."""
    return Path(path).name


def log_stem(path: Path) -> str:
    """A log's name without its storage suffix: the default scenario_id."""
    name = log_name(path)
    if Path(path).is_dir():
        return name
    for suffix in sorted(LOG_SUFFIXES, key=len, reverse=True):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return Path(name).stem


def scan(source: str | Path, ignore: tuple[str | Path, ...] = ()) -> tuple[list[Path], list[Skipped]]:
    """Every log under `source` (see the module docstring) sorted by name, then path (so the order, and
    the window table, do not depend on how logs are spread over subdirectories), and every other path
    under it with why it is not read. `ignore`: files that are known not to be logs (the scenario
    table), listed as skipped with that reason."""
    source = Path(source)
    ignored = {Path(p).resolve() for p in ignore}
    logs: list[Path] = []
    skipped: list[Skipped] = []

    def visit(path: Path) -> None:
        if path.is_dir():
            if is_bag(path) and (path != source or (path / BAG_METADATA).is_file()):
                logs.append(path)
            elif path.is_symlink():
                why = "a symlinked directory: not followed; link the logs instead"
                skipped.append(Skipped(str(path), why))
            else:
                for child in sorted(path.iterdir()):
                    visit(child)
        elif is_log_file(path):
            logs.append(path)  # a dangling link too: it is read, and rejected naming its target
        elif path.resolve() in ignored:
            skipped.append(Skipped(str(path), "the scenario table (ingest.scenario_table), not a log"))
        else:
            why = next((w for s, w in _OTHER.items() if path.name.endswith(s)), NOT_A_LOG)
            skipped.append(Skipped(str(path), why))

    if source.is_dir() or is_log_file(source):
        visit(source)  # a source directory is a bag only by its metadata.yaml, never by its files' names
    elif source.exists():
        skipped.append(Skipped(str(source), NOT_A_LOG))
    return sorted(logs, key=lambda p: (p.name, str(p))), skipped


def log_files(source: str | Path) -> list[Path]:
    """Every log under ``source`` (bag directories and log files; see `scan`), sorted by name, then path."""
    return scan(source)[0]


def log_size(path: str | Path) -> int:
    """Bytes of a log: its file, or every file of its bag directory."""
    path = Path(path)
    if path.is_dir():
        return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
    return path.stat().st_size if path.is_file() else 0
