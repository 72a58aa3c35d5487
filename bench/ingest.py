"""Ingest throughput: MCAP read + window cutting (+ JPEG decode check), windows/s and MB/s.

Writes a handful of synthetic 12 s logs to a temporary directory, then times the ingest stage's
per-file work (truckvla.logs.mcap_reader.read_log + truckvla.logs.windows.make_windows) on one
process, and the whole stage's worker pool on every core.

Run: .venv/bin/python bench/ingest.py [--logs 24]
"""

from __future__ import annotations

import argparse
import multiprocessing
import tempfile
import time
from pathlib import Path

import numpy as np

from stages.ingest import ingest_file
from truckvla.config import load_params
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate

REPO = Path(__file__).resolve().parents[1]


def write_logs(directory: Path, n: int) -> list[str]:
    specs = scenario_specs("bench", {"construction": n // 3, "accident": n // 3, "general": n - 2 * (n // 3)},
                           "truck", 12.0, base_seed=99)
    paths = []
    for spec in specs:
        drive = simulate(spec)
        path = directory / f"{spec.scenario_id}.mcap"
        write_drive_mcap(drive, render_drive_jpeg(drive, CameraRig.for_vehicle("truck")), path,
                         pose_jitter_s=0.003, rng=np.random.default_rng(spec.seed))
        paths.append(str(path))
    return paths


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--logs", type=int, default=24)
    args = parser.parse_args()
    cfg = load_params(REPO / "params.yaml").ingest
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_logs(Path(tmp), args.logs)
        jobs = [(p, "targeted", cfg) for p in paths]
        megabytes = sum(Path(p).stat().st_size for p in paths) / 1e6

        start = time.perf_counter()
        windows = sum(len(ingest_file(job)[0].rows) for job in jobs)
        one = time.perf_counter() - start
        print(f"ingest, 1 process : {windows / one:8.1f} windows/s  {megabytes / one:6.1f} MB/s  "
              f"({args.logs} logs, {megabytes:.1f} MB, {windows} windows)")

        n = multiprocessing.cpu_count()
        with multiprocessing.get_context("fork").Pool(n) as pool:
            start = time.perf_counter()
            windows = sum(len(found.rows) for found, _, _ in pool.imap(ingest_file, jobs))
            pooled = time.perf_counter() - start
        print(f"ingest, {n} processes: {windows / pooled:8.1f} windows/s  {megabytes / pooled:6.1f} MB/s")


if __name__ == "__main__":
    main()
