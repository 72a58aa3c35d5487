"""The work of the `ingest` stage (MCAP logs and ROS 2 bags -> prediction windows).

Its entry module, stages/ingest.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

import functools
from pathlib import Path

import pyarrow as pa

from stages.lib import paths
from stages.lib.common import StageError
from stages.lib.topics import topic_map
from truckvla.config import IngestConfig
from truckvla.logs.files import log_name, log_size
from truckvla.logs.mcap_reader import Checks, LogError, read_log
from truckvla.logs.scenarios import ScenarioTable
from truckvla.logs.windows import LogWindows, Rejection, make_windows

OUT = paths.WINDOWS_DIR


IMAGE_SCHEMA = pa.schema([("image_id", pa.string()), ("jpeg", pa.binary())])


RETRAIN_CORPORA = ("car", "targeted", "general")  # corpora new logs may join (the test corpus is held out)


def ingest_file(job: tuple[str, str, IngestConfig]) -> tuple[LogWindows, list[str], int]:
    """One log (a file or a bag directory) -> its windows, the reader's warnings (e.g. a damaged chunk),
    and its size in bytes."""
    path, corpus, cfg = job
    size = log_size(path)
    scenarios = scenario_table(cfg)
    checks = Checks(cfg.clock_tolerance_s, cfg.jump_tolerance_m, cfg.strict)
    try:
        log = read_log(path, topic_map(cfg, scene=False), read_scene=False, scenarios=scenarios,
                       checks=checks)
    except LogError as e:
        return LogWindows([], {}, [Rejection(path, str(e))]), [], size
    warnings = [f"{path}: {w}" for w in log.warnings]
    hint = log.metadata.get("corpus")
    if hint and hint != corpus:
        reason = (f"{path}: metadata:corpus: {scenarios.path} puts it in corpus {hint!r}, but it is read as "
                  f"corpus {corpus!r}: move the file to ingest.sources.{hint} or fix its row")
        return LogWindows([], {}, [Rejection(path, reason)]), warnings, size
    found = make_windows(log, cfg.window, corpus, dict(cfg.topics.cameras))
    for row in found.rows:  # the name only: where the log sits (which shard) is not part of the data
        row["source_file"] = log_name(path)
    return found, warnings, size


def scenario_table(cfg: IngestConfig) -> ScenarioTable | None:
    """The sidecar table of `ingest.scenario_table` (read once per process), or None."""
    if cfg.scenario_table is None:
        return None
    path = Path(cfg.scenario_table)
    if not any(path.resolve().is_relative_to(Path(d).resolve()) for d in cfg.sources.values()
               if Path(d).is_dir()):
        raise StageError(f"ingest.scenario_table: {path} is outside every ingest.sources directory, so dvc "
                         "would not rerun ingest when it changes; move it into one of them")
    try:
        return _load_table(str(path))
    except ValueError as e:
        raise StageError(f"ingest.scenario_table: {e}") from None


@functools.cache
def _load_table(path: str) -> ScenarioTable:
    return ScenarioTable.load(path)


def duplicate(found: LogWindows, path: str, corpus: str, first_file: dict[str, str],
              first_name: dict[tuple[str, str], str]) -> LogWindows:
    """`found`, or its rejection when another file already holds its scenario_id, or its file name in
    the same corpus (score finds a window's log by that name)."""
    name = (corpus, Path(path).name)
    if name in first_name:
        reason = (f"{path}: file name {name[1]!r} is already taken in corpus {corpus} by {first_name[name]} "
                  "(the first file in sorted order wins); give each log its own file name")
        return LogWindows([], {}, [Rejection(path, reason)])
    first_name[name] = path
    if found.scenario_id is None:
        return found
    if found.scenario_id not in first_file:
        first_file[found.scenario_id] = path
        return found
    reason = (f"{path}: metadata:scenario_id: scenario_id {found.scenario_id!r} is already taken by "
              f"{first_file[found.scenario_id]} (the first file in sorted order wins); give each drive its "
              "own scenario_id")
    return LogWindows([], {}, [Rejection(path, reason)])

