"""Ingest throughput: MCAP read + window cutting (+ JPEG decode check), windows/s and MB/s, for the
embedded world's foxglove logs and for the same drives as ROS 2 logs (TF pose, cdr messages).

Writes a handful of synthetic 12 s logs to a temporary directory, and two ROS 2 copies of each (the same
camera bytes; the pose as /tf odom->base_link under a static map->odom): one MCAP file written with
mcap-ros2-support (tests/foreign_logs.py), and one bag directory as `ros2 bag record --max-bag-duration 4
--compression-mode file` lays it out, written with rosbags (tests/ros2_bags.py: three *.mcap.zstd parts
and metadata.yaml). It times the ingest stage's per-log work (truckvla.logs.mcap_reader.read_log +
truckvla.logs.windows.make_windows) on one process for all three, and the whole stage's worker pool on
every core for the foxglove logs. Each ROS 2 kind must give the same windows at >= 0.8x foxglove's rate.

`--short` writes 3 logs and times 1 round (the same logs, copies, ingest and pool; fewer windows to
average), and reports the ROS 2 floor without enforcing it (the window counts must still match).

Run: .venv/bin/python bench/ingest.py [--logs 24] [--rounds 3] [--short]
     (it prints bench/host.py's line first)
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
from host import host_line  # bench/host.py: the script's own directory is on sys.path

from stages.lib.ingest import ingest_file
from truckvla.config import PoseSpec, TopicsConfig, load_params
from truckvla.logs.files import log_size
from truckvla.logs.mcap_reader import read_log
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from foreign_logs import ROS2_TF_TOPICS, ros2_copy_messages, write_ros2_copy  # noqa: E402
from ros2_bags import write_bag  # noqa: E402

FLOOR = 0.8  # each ROS 2 kind's windows/s, at least this share of foxglove's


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
    megabytes = sum(log_size(p) for p, _, _ in jobs) / 1e6
    start = time.perf_counter()
    windows = sum(len(ingest_file(job)[0].rows) for job in jobs)
    seconds = time.perf_counter() - start
    return windows / seconds, windows, megabytes / seconds


def best_of(rounds: int, kinds: dict[str, list]) -> dict[str, tuple[float, int, float]]:
    """`one_process` of each kind, `rounds` times taking turns, the fastest round of each (on a shared
    host a round can be slowed by others' work; the kinds alternate so that none gets the quiet moments)."""
    best: dict[str, tuple[float, int, float]] = {}
    for _ in range(rounds):
        for kind, jobs in kinds.items():
            got = one_process(jobs)
            if kind not in best or got[0] > best[kind][0]:
                best[kind] = got
    return best


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--logs", type=int, default=24)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--short", action="store_true", help="3 logs, 1 round: a quick check that it runs")
    args = parser.parse_args()
    if args.short:
        args.logs, args.rounds = 3, 1
    cfg = load_params(REPO / "params.yaml").ingest
    topics = TopicsConfig(cameras=ROS2_TF_TOPICS["cameras"], pose=PoseSpec(**ROS2_TF_TOPICS["pose"]),
                          metadata="scenario")
    ros2 = dataclasses.replace(cfg, topics=topics)
    print(host_line(0.1 if args.short else 0.4))
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_logs(Path(tmp), args.logs)
        ros2_paths, bag_paths = [], []
        for p in paths:
            log = read_log(p, read_scene=False)
            ros2_paths.append(str(Path(p).with_suffix(".ros2.mcap")))
            write_ros2_copy(log, ros2_paths[-1])
            bag_paths.append(str(Path(tmp) / "bags" / Path(p).stem))
            write_bag(Path(bag_paths[-1]), ros2_copy_messages(log), split_s=(4.0, 8.0), compression="file",
                      custom_data=dict(log.metadata))
        jobs = [(p, "targeted", cfg) for p in paths]
        megabytes = sum(Path(p).stat().st_size for p in paths) / 1e6

        kinds = {"foxglove": jobs, "ROS 2 MCAP": [(p, "targeted", ros2) for p in ros2_paths],
                 "ROS 2 bag": [(p, "targeted", ros2) for p in bag_paths]}
        rates = best_of(args.rounds, kinds)
        fox, windows, fox_mb = rates["foxglove"]
        print(f"ingest, 1 process, foxglove  : {fox:8.1f} windows/s  {fox_mb:6.1f} MB/s  "
              f"({args.logs} logs, {megabytes:.1f} MB, {windows} windows; best of {args.rounds} rounds)")
        failed = []
        for kind in ("ROS 2 MCAP", "ROS 2 bag"):
            rate, kind_windows, kind_mb = rates[kind]
            print(f"ingest, 1 process, {kind:10s}: {rate:8.1f} windows/s  {kind_mb:6.1f} MB/s  "
                  f"({kind_windows} windows; {rate / fox:.2f}x foxglove, floor {FLOOR}x)")
            if kind_windows != windows or (rate < FLOOR * fox and not args.short):
                failed.append(f"{kind}: {kind_windows} windows at {rate:.1f}/s")
        print("  (ROS 2 bag: split at 4 s and 8 s, --compression-mode file: 3 *.mcap.zstd parts per drive)")
        if failed:
            raise SystemExit(f"ROS 2 ingest below {FLOOR}x foxglove ({windows} windows at {fox:.1f}/s): "
                             + "; ".join(failed))

        n = multiprocessing.cpu_count()
        with multiprocessing.get_context("fork").Pool(n) as pool:
            start = time.perf_counter()
            windows = sum(len(found.rows) for found, _, _ in pool.imap(ingest_file, jobs))
            pooled = time.perf_counter() - start
        print(f"ingest, {n} processes, foxglove: {windows / pooled:8.1f} windows/s  "
              f"{megabytes / pooled:6.1f} MB/s")


if __name__ == "__main__":
    main()
