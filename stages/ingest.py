"""DVC stage `ingest`: MCAP logs and ROS 2 bags -> prediction windows.

Reads every log under each corpus source of `ingest.sources` (a directory, at any depth: the synth shards
write <corpus>/shard-<k>/; or one bag directory or file): MCAP files (`*.mcap`, `*.mcap.zstd`), rosbag2
bag directories (metadata.yaml and its parts, one log however split) and `*.db3` files
(truckvla.logs.files), through the configured topic map, and writes
  data/windows/windows.parquet          one row per window (truckvla.logs.windows.window_row)
  data/windows/images/<corpus>.parquet  image_id -> JPEG bytes of every referenced frame
  data/windows/ingest_report.json       logs read, windows made, every rejection with its reason, every
                                        path under a source that is not read, and why (`skipped`)
A bad file or window is rejected with a reason and the rest goes on; the stage fails only when
nothing usable remains, or on the first rejection when `ingest.strict` is set. Files are read sorted
by file name (then path) per corpus, and a window records its log's file name (`source_file`), not its
directory, so the table does not depend on the shard count. A scenario_id or file name seen before in
the corpus keeps its first file and rejects the later ones.
"""

from __future__ import annotations

import multiprocessing
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from stages.lib.common import StageError, params, run, write_json
from stages.lib.ingest import (
    IMAGE_SCHEMA,
    OUT,
    RETRAIN_CORPORA,
    duplicate,
    ingest_file,
    scenario_table,
)
from stages.lib.pool import worker_count
from stages.lib.topics import topic_map
from truckvla.logs.files import scan


def main() -> None:
    study = params()
    cfg = study.ingest
    # a bad topic map or table stops the stage before any file is read
    topic_map(cfg, scene=False), scenario_table(cfg)
    jobs, missing, skipped = [], [], []
    table = (cfg.scenario_table,) if cfg.scenario_table else ()
    for corpus, source in cfg.sources.items():
        if not Path(source).exists():
            missing.append(f"{corpus}: {source}")
            continue
        logs, passed = scan(source, ignore=table)
        jobs += [(str(p), corpus, cfg) for p in logs]
        skipped += [{"corpus": corpus, "path": s.path, "reason": s.reason} for s in passed]
    # Logs accepted by the retraining flow (pipeline/retrain.py) join their training corpus, never test.
    accepted = Path(study.orchestration.retrain.accepted_dir)
    for corpus in RETRAIN_CORPORA:
        jobs += [(str(p), corpus, cfg) for p in scan(accepted / corpus)[0]]
    if missing:
        raise StageError(f"ingest.sources not found ({'; '.join(missing)}): run the synth stage "
                         "(dvc repro synth) or point ingest.sources at your logs (directories, bag "
                         "directories or files)")

    (OUT / "images").mkdir(parents=True, exist_ok=True)
    writers: dict[str, pq.ParquetWriter] = {}
    rows, rejections, warnings = [], [], []
    first_file: dict[str, str] = {}  # scenario_id -> the file that holds it
    first_name: dict[tuple[str, str], str] = {}  # (corpus, file name) -> the file that has it
    image_formats: dict[str, int] = {}  # "jpeg" / "png" -> accepted files
    per_corpus = {c: {"files": 0, "windows": 0} for c in cfg.sources}
    n_bytes, start = 0, time.perf_counter()
    with multiprocessing.get_context("fork").Pool(worker_count(cfg.workers)) as pool:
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
        "files_skipped": len(skipped),
        "skipped": skipped,  # every path under a source that is not a log, and why
    }
    write_json(OUT / "ingest_report.json", report)
    if not rows:
        raise StageError(f"no usable windows in {len(jobs)} files; see {OUT / 'ingest_report.json'}")
    pq.write_table(pa.Table.from_pylist(rows), OUT / "windows.parquet")
    print(f"ingest: {len(jobs)} files ({report['mb_read']} MB) -> {len(rows)} windows in {seconds:.1f} s; "
          f"rejected {len(rejected_files)} files and {report['windows_rejected']} windows, skipped "
          f"{len(skipped)} paths that are not logs (reasons in {OUT / 'ingest_report.json'})")


if __name__ == "__main__":
    run(main)

