"""Ingest throughput: MCAP read + window cutting (+ JPEG decode check), windows/s and MB/s, for the
embedded world's foxglove logs and for the same drives as ROS 2 logs (TF pose, cdr messages).

Writes a handful of synthetic 12 s logs to a temporary directory, and a ROS 2 copy of each (the same
camera bytes; the pose as /tf odom->base_link under a static map->odom, written with mcap-ros2-support
by tests/foreign_logs.py), then times the ingest stage's per-file work
(truckvla.logs.mcap_reader.read_log + truckvla.logs.windows.make_windows) on one process for both,
and the whole stage's worker pool on every core for the foxglove logs. ROS 2 must be at least half
as fast as foxglove.

Run: .venv/bin/python bench/ingest.py [--logs 24]
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stages.lib.ingest import ingest_file
from truckvla.config import PoseSpec, TopicsConfig, load_params
from truckvla.logs.mcap_reader import read_log
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from foreign_logs import ROS2_TF_TOPICS, write_ros2_copy  # noqa: E402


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


def one_process(jobs) -> tuple[float, int, float]:
    """(windows/s, windows, MB/s) of ingest_file over `jobs` on this process."""
    megabytes = sum(Path(p).stat().st_size for p, _, _ in jobs) / 1e6
    start = time.perf_counter()
    windows = sum(len(ingest_file(job)[0].rows) for job in jobs)
    seconds = time.perf_counter() - start
    return windows / seconds, windows, megabytes / seconds


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--logs", type=int, default=24)
    args = parser.parse_args()
    cfg = load_params(REPO / "params.yaml").ingest
    topics = TopicsConfig(cameras=ROS2_TF_TOPICS["cameras"], pose=PoseSpec(**ROS2_TF_TOPICS["pose"]),
                          metadata="scenario")
    ros2 = dataclasses.replace(cfg, topics=topics)
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_logs(Path(tmp), args.logs)
        ros2_paths = []
        for p in paths:
            ros2_paths.append(str(Path(p).with_suffix(".ros2.mcap")))
            write_ros2_copy(read_log(p, read_scene=False), ros2_paths[-1])
        jobs = [(p, "targeted", cfg) for p in paths]
        megabytes = sum(Path(p).stat().st_size for p in paths) / 1e6

        fox, windows, fox_mb = one_process(jobs)
        print(f"ingest, 1 process, foxglove: {fox:8.1f} windows/s  {fox_mb:6.1f} MB/s  "
              f"({args.logs} logs, {megabytes:.1f} MB, {windows} windows)")
        ros, ros_windows, ros_mb = one_process([(p, "targeted", ros2) for p in ros2_paths])
        print(f"ingest, 1 process, ROS 2   : {ros:8.1f} windows/s  {ros_mb:6.1f} MB/s  "
              f"({ros_windows} windows; {ros / fox:.2f}x foxglove, floor 0.5x)")
        if ros_windows != windows or ros < 0.5 * fox:
            raise SystemExit(f"ROS 2 ingest: {ros_windows} windows at {ros:.1f}/s, foxglove {windows} at "
                             f"{fox:.1f}/s")

        n = multiprocessing.cpu_count()
        with multiprocessing.get_context("fork").Pool(n) as pool:
            start = time.perf_counter()
            windows = sum(len(found.rows) for found, _, _ in pool.imap(ingest_file, jobs))
            pooled = time.perf_counter() - start
        print(f"ingest, {n} processes, foxglove: {windows / pooled:8.1f} windows/s  "
              f"{megabytes / pooled:6.1f} MB/s")


if __name__ == "__main__":
    main()
