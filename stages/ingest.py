"""DVC stage `ingest`: MCAP logs -> prediction windows.

Reads every `*.mcap` under each corpus directory of `ingest.sources` (at any depth: the synth shards
write <corpus>/shard-<k>/) through the configured topic map and writes
  data/windows/windows.parquet          one row per window (truckvla.logs.windows.window_row)
  data/windows/images/<corpus>.parquet  image_id -> JPEG bytes of every referenced frame
  data/windows/ingest_report.json       files read, windows made, every rejection with its reason
A bad file or window is rejected with a reason and the rest goes on; the stage fails only when
nothing usable remains, or on the first rejection when `ingest.strict` is set. Files are read sorted
by file name (then path) per corpus, and a window records its log's file name (`source_file`), not its
directory, so the table does not depend on the shard count. A scenario_id or file name seen before in
the corpus keeps its first file and rejects the later ones.
"""

from __future__ import annotations

import functools
import multiprocessing
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from stages.common import StageError, params, run, workers, write_json
from truckvla.config import IngestConfig
from truckvla.logs.files import log_files
from truckvla.logs.mcap_reader import LogError, read_log
from truckvla.logs.scenarios import ScenarioTable
from truckvla.logs.topics import TopicMap
from truckvla.logs.windows import LogWindows, Rejection, make_windows

OUT = Path("data/windows")
IMAGE_SCHEMA = pa.schema([("image_id", pa.string()), ("jpeg", pa.binary())])
RETRAIN_CORPORA = ("car", "targeted", "general")  # corpora new logs may join (the test corpus is held out)


def topic_map(cfg: IngestConfig) -> TopicMap:
    """The topic map of `ingest.topics`; StageError naming the key when a camera name is unknown."""
    try:
        return TopicMap(cameras=dict(cfg.topics.cameras), pose=cfg.topics.pose, metadata=cfg.topics.metadata,
                        scene=None)
    except ValueError as e:
        raise StageError(f"ingest.topics.{e}") from None


def ingest_file(job: tuple[str, str, IngestConfig]) -> tuple[LogWindows, list[str], int]:
    """One log -> its windows, the reader's warnings (e.g. a damaged chunk), and its size in bytes."""
    path, corpus, cfg = job
    size = Path(path).stat().st_size if Path(path).is_file() else 0
    scenarios = scenario_table(cfg)
    try:
        log = read_log(path, topic_map(cfg), read_scene=False, scenarios=scenarios)
    except LogError as e:
        return LogWindows([], {}, [Rejection(path, str(e))]), [], size
    warnings = [f"{path}: {w}" for w in log.warnings]
    hint = log.metadata.get("corpus")
    if hint and hint != corpus:
        reason = (f"{path}: metadata:corpus: {scenarios.path} puts it in corpus {hint!r}, but it is read as "
                  f"corpus {corpus!r}: move the file to ingest.sources.{hint} or fix its row")
        return LogWindows([], {}, [Rejection(path, reason)]), warnings, size
    found = make_windows(log, cfg.window, corpus, dict(cfg.topics.cameras))
    for row in found.rows:  # the name only: where the file sits (which shard) is not part of the data
        row["source_file"] = Path(path).name
    return found, warnings, size


def scenario_table(cfg: IngestConfig) -> ScenarioTable | None:
    """The sidecar table of `ingest.scenario_table` (read once per process), or None."""
    if cfg.scenario_table is None:
        return None
    path = Path(cfg.scenario_table)
    if not any(path.resolve().is_relative_to(Path(d).resolve()) for d in cfg.sources.values()):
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


def main() -> None:
    study = params()
    cfg = study.ingest
    topic_map(cfg), scenario_table(cfg)  # a bad topic map or table stops the stage before any file is read
    jobs, missing = [], []
    for corpus, directory in cfg.sources.items():
        if not Path(directory).is_dir():
            missing.append(f"{corpus}: {directory}")
            continue
        jobs += [(str(p), corpus, cfg) for p in log_files(directory)]
    # Logs accepted by the retraining flow (pipeline/retrain.py) join their training corpus, never test.
    accepted = Path(study.orchestration.retrain.accepted_dir)
    for corpus in RETRAIN_CORPORA:
        jobs += [(str(p), corpus, cfg) for p in log_files(accepted / corpus)]
    if missing:
        raise StageError(f"ingest.sources directories not found ({'; '.join(missing)}): run the synth stage "
                         "(dvc repro synth) or point ingest.sources at your MCAP logs")

    (OUT / "images").mkdir(parents=True, exist_ok=True)
    writers: dict[str, pq.ParquetWriter] = {}
    rows, rejections, warnings = [], [], []
    first_file: dict[str, str] = {}  # scenario_id -> the file that holds it
    first_name: dict[tuple[str, str], str] = {}  # (corpus, file name) -> the file that has it
    image_formats: dict[str, int] = {}  # "jpeg" / "png" -> accepted files
    per_corpus = {c: {"files": 0, "windows": 0} for c in cfg.sources}
    n_bytes, start = 0, time.perf_counter()
    with multiprocessing.get_context("fork").Pool(workers(cfg.workers)) as pool:
        results = tqdm(pool.imap(ingest_file, jobs, chunksize=1), total=len(jobs), desc="ingest", unit="log")
        for (path, corpus, _), (found, file_warnings, size) in zip(jobs, results, strict=True):
            n_bytes += size
            found = duplicate(found, path, corpus, first_file, first_name)
            if found.rows:
                image_formats[found.image_format] = image_formats.get(found.image_format, 0) + 1
            if cfg.strict and found.rejections:
                raise StageError(f"ingest.strict is set and {found.rejections[0].file} was rejected: "
                                 f"{found.rejections[0].reason}")
            rejections += found.rejections
            warnings += file_warnings
            rows += found.rows
            per_corpus[corpus]["files"] += 1
            per_corpus[corpus]["windows"] += len(found.rows)
            if found.images:
                if corpus not in writers:
                    writers[corpus] = pq.ParquetWriter(OUT / "images" / f"{corpus}.parquet", IMAGE_SCHEMA)
                ids = sorted(found.images)
                batch = {"image_id": ids, "jpeg": [found.images[i] for i in ids]}
                writers[corpus].write_table(pa.table(batch, schema=IMAGE_SCHEMA))
    for writer in writers.values():
        writer.close()
    seconds = time.perf_counter() - start

    rejected_files = [r for r in rejections if r.window is None]
    report = {
        "files_read": len(jobs),
        "files_rejected": len(rejected_files),
        "windows": len(rows),
        "windows_rejected": len(rejections) - len(rejected_files),
        "per_corpus": per_corpus,
        "seconds": round(seconds, 2),
        "mb_read": round(n_bytes / 1e6, 2),
        "image_formats": image_formats,
        "rejections": [r.__dict__ for r in rejections],
        "warnings": warnings,
    }
    write_json(OUT / "ingest_report.json", report)
    if not rows:
        raise StageError(f"no usable windows in {len(jobs)} files; see {OUT / 'ingest_report.json'}")
    pq.write_table(pa.Table.from_pylist(rows), OUT / "windows.parquet")
    print(f"ingest: {len(jobs)} files ({report['mb_read']} MB) -> {len(rows)} windows in {seconds:.1f} s; "
          f"rejected {len(rejected_files)} files and {report['windows_rejected']} windows "
          f"(reasons in {OUT / 'ingest_report.json'})")


if __name__ == "__main__":
    run(main)
