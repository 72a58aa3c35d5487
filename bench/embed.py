"""Embed throughput of the default backbone (EfficientNet-Lite0): images/s, windows/s, cache bytes/window.

1. The backbone alone on decoded images, per CPU route: the package's eager network (NCHW and
   channels_last, small and large batches), the BN-folded network in torch and compiled by OpenVINO
   (embed.runtime), one process with 1 or 2 threads.
2. The embed stage end to end (read + JPEG decode + encode + fp16 shards), its default pool of one
   single-thread worker per core, then a re-run with nothing new (must make zero backbone calls).
3. The cache: bytes on disk per window, and ContextCache random-batch reads.

Targets on the 2-core laptop: >= 150 images/s, <= 64 KB per window; the whole `default` profile
(3,575 windows, 57,200 images) within 8 minutes and 4 GB (time it with
`/usr/bin/time -v .venv/bin/dvc repro embed`).

`--device cuda` adds the stage on that GPU (one process) and its largest token difference from the CPU
cache of the same windows.

`--short` synthesizes 3 logs (15 windows), times each backbone route by one call after its warm-up on 2
windows (32 images, not 8 windows) on 1 thread, runs the stage parts as a full run does, and reads 20 cache
batches, not 200 (the same code; figures from far fewer calls, so noisier and lower).

Run: .venv/bin/python bench/embed.py [--logs 24] [--windows DIR [--limit N]] [--device cuda] [--short]
     (DIR: an ingested data/windows, e.g. of the default profile; default: synthesize --logs logs)
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from stages.lib.embed import embed, tune_malloc
from stages.lib.ingest import IMAGE_SCHEMA, ingest_file
from stages.lib.windows import WindowSource
from truckvla.backbones import build_backbone
from truckvla.backbones.efficientnet_lite import MEAN, STD, load_lite0
from truckvla.cache import ContextCache, active_cache, active_cache_dirs
from truckvla.config import load_params
from truckvla.device import describe, torch_device
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
TARGET_IMAGES_S, TARGET_BYTES = 150, 64 * 1024


def synth_windows(directory: Path, n_logs: int) -> Path:
    """Ingested windows of n_logs synthetic 12 s truck logs (5 windows each)."""
    cfg = load_params(REPO / "params.yaml").ingest
    specs = scenario_specs("bench", {"construction": n_logs // 3, "accident": n_logs // 3,
                                     "general": n_logs - 2 * (n_logs // 3)}, "truck", 12.0, base_seed=77)
    rows, images = [], {}
    for spec in specs:
        drive = simulate(spec)
        path = directory / f"{spec.scenario_id}.mcap"
        write_drive_mcap(drive, render_drive_jpeg(drive, CameraRig.for_vehicle("truck")), path,
                         pose_jitter_s=0.003, rng=np.random.default_rng(spec.seed))
        found, _, _ = ingest_file((str(path), "targeted", cfg))
        rows += found.rows
        images.update(found.images)
    return write_windows(directory / "windows", rows, {"targeted": images})


def write_windows(directory: Path, rows: list[dict], stores: dict[str, dict[str, bytes]]) -> Path:
    (directory / "images").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), directory / "windows.parquet")
    for corpus, store in stores.items():
        ids = sorted(store)
        pq.write_table(pa.table({"image_id": ids, "jpeg": [store[i] for i in ids]}, schema=IMAGE_SCHEMA),
                       directory / "images" / f"{corpus}.parquet")
    return directory


def subset(source: Path, directory: Path, limit: int) -> Path:
    """The first `limit` windows of an ingested data/windows, with just their images."""
    rows = pq.read_table(source / "windows.parquet").to_pylist()[:limit]
    stores: dict[str, dict[str, bytes]] = {}
    for corpus in sorted({r["corpus"] for r in rows}):
        t = pq.read_table(source / "images" / f"{corpus}.parquet")
        store = dict(zip(t.column("image_id").to_pylist(), t.column("jpeg").to_pylist(), strict=True))
        wanted = {i for r in rows if r["corpus"] == corpus for i in r["image_ids"]}
        stores[corpus] = {i: store[i] for i in wanted if i in store}
    return write_windows(directory, rows, stores)


def rate(fn, n_items: int, seconds: float = 4.0) -> str:
    """Items per wall second and per CPU second of this process (the latter is robust to other load)."""
    fn()  # warm-up
    n, start, cpu = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        fn()
        n += n_items
    return f"{n / (time.perf_counter() - start):7.1f} {n / (time.process_time() - cpu):9.1f}"


def backbone_routes(images: np.ndarray, history: np.ndarray, short: bool = False) -> None:
    """images uint8 [n, 16, H, W, 3]: n windows (8 in a full run), each route timed for 3 s after a
    warm-up call on 1 and 2 threads (short: one call after the warm-up, on 1 thread)."""
    seconds, thread_counts = (0.01, (1,)) if short else (3.0, (1, 2))
    cfg = load_params(REPO / "params.yaml").embed

    def normalized(x: np.ndarray) -> torch.Tensor:  # NHWC uint8 -> NCHW view, channels_last in memory
        return ((torch.from_numpy(x).float() - MEAN) / STD).permute(0, 3, 1, 2)

    x16, x_all = normalized(images[0]), normalized(images.reshape(-1, *images.shape[2:]))
    n_all, n_windows = len(x_all), len(images)
    net = load_lite0((cfg.input_height, cfg.input_width))
    net_cl = load_lite0((cfg.input_height, cfg.input_width)).to(memory_format=torch.channels_last)

    def routes():  # built per thread count: OpenVINO fixes its threads when it compiles
        on = {r: build_backbone(dataclasses.replace(cfg, runtime=r)) for r in ("torch", "openvino")}
        return [
            ("package eager, NCHW, 16 images/forward", lambda: net.extract_features(x16.contiguous()), 16),
            (f"package eager, NCHW, {n_all} images/forward", lambda: net.extract_features(x_all.contiguous()),
             n_all),
            ("package eager, channels_last, 16/forward", lambda: net_cl.extract_features(x16), 16),
            (f"package eager, channels_last, {n_all}/forward", lambda: net_cl.extract_features(x_all), n_all),
            ("BN folded, torch, 16/forward", lambda: on["torch"].features(x16), 16),
            (f"BN folded, torch, {n_all}/forward", lambda: on["torch"].features(x_all), n_all),
            ("BN folded, OpenVINO, 16/forward", lambda: on["openvino"].features(x16), 16),
            (f"BN folded, OpenVINO, {n_all}/forward", lambda: on["openvino"].features(x_all), n_all),
            (f"encode(), {n_windows} windows, torch", lambda: on["torch"].encode(images, history), n_all),
            (f"encode(), {n_windows} windows, OpenVINO", lambda: on["openvino"].encode(images, history),
             n_all),
        ]

    print(f"backbone alone (decoded images in memory) {'images/s':>41s}  /cpu-s")
    threads = torch.get_num_threads()
    with torch.inference_mode():
        for n_threads in thread_counts:
            torch.set_num_threads(n_threads)
            for label, fn, n in routes():
                print(f"  {n_threads} thread(s)  {label:44s} {rate(fn, n, seconds)}")
        tune_malloc()  # what the stage's workers do (process-wide, so measured last)
        torch.set_num_threads(1)
        for label, fn, n in routes()[-2:]:
            print(f"  1 thread(s)  {label + ', malloc tuned':44s} {rate(fn, n, seconds)}")
    torch.set_num_threads(threads)
    print(f"  (the stage: embed.runtime {cfg.runtime}, 2 workers x 1 thread, measured end to end below)")


class TreeRSS(threading.Thread):
    """Peak resident memory of this process plus its descendants (the stage's workers), from /proc."""

    def __init__(self):
        super().__init__(daemon=True)
        self.peak, self._done = 0, threading.Event()

    @staticmethod
    def total() -> int:
        parents, rss = {}, {}
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
                parents[int(stat.parent.name)] = int(fields[1])
                rss[int(stat.parent.name)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
            except (OSError, IndexError, ValueError):
                continue
        tree, grew = {os.getpid()}, True
        while grew:
            new = {pid for pid, ppid in parents.items() if ppid in tree} - tree
            tree |= new
            grew = bool(new)
        return sum(rss.get(pid, 0) for pid in tree)

    def run(self):
        while not self._done.wait(0.2):
            self.peak = max(self.peak, self.total())

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self._done.set()
        self.join()


def stage(cfg, windows: Path, tmp: Path, n_windows: int, device: torch.device) -> Path:
    print(f"\nembed stage end to end, {n_windows} windows ({16 * n_windows} images), "
          f"{cfg.batch_windows} windows/task:")
    for n_workers in (2, 1):
        with TreeRSS() as memory:
            r = embed(dataclasses.replace(cfg, workers=n_workers), windows, tmp / f"cache-{n_workers}")
        label = "2 workers x 1 thread" if n_workers == 2 else "1 process x 1 thread"
        verdict = "ok" if r["images_per_s"] >= TARGET_IMAGES_S else "MISSED"
        print(f"  {label}: {r['images_per_s']:7.1f} images/s  {r['windows_per_s']:6.2f} windows/s  "
              f"{r['images_per_cpu_s']:6.1f} images/cpu-s  "
              f"(stage wall {r['seconds']:.1f} s incl. start-up; target >= {TARGET_IMAGES_S}: {verdict}); "
              f"peak memory of the process tree {memory.peak / 2**20:.0f} MB")
    again = embed(cfg, windows, tmp / "cache-2")
    print(f"  re-run with nothing new: {again['embedded']} embedded, {again['backbone_calls']} backbone "
          f"calls, {again['seconds']:.1f} s")
    if device.type == "cuda":
        r = embed(cfg, windows, tmp / "cache-gpu", device=device)
        cpu = active_cache(tmp / "cache-2")
        gpu = active_cache(tmp / "cache-gpu")
        ids = sorted(cpu.window_ids)
        diff = float((cpu.get(ids).float() - gpu.get(ids).float()).abs().max())
        print(f"  {describe(device)}, 1 process: {r['images_per_s']:7.1f} images/s  "
              f"{r['windows_per_s']:6.2f} windows/s (stage wall {r['seconds']:.1f} s); "
              f"largest token difference from the CPU cache {diff:.2e} (fp16 tokens)")
    (directory,) = active_cache_dirs(tmp / "cache-2")  # one shard
    return directory


def cache_report(directory: Path, ids: list[str], n_batches: int = 200) -> None:
    n = len(ids)
    shards = sum(p.stat().st_size for p in directory.glob("shard-*.safetensors"))
    total = sum(p.stat().st_size for p in directory.iterdir())
    cache = ContextCache(directory)
    verdict = "ok" if total / n <= TARGET_BYTES else "MISSED"
    tokens = cache.n_tokens * cache.dim * 2
    print(f"\ncache: {cache.n_tokens} tokens x {cache.dim} fp16 = {tokens} B/window of tokens; on disk "
          f"{shards / n / 1024:.1f} KB/window in shards, {total / n / 1024:.1f} KB/window with index and "
          f"reports (target <= {TARGET_BYTES // 1024} KB: {verdict})")
    rng = np.random.default_rng(0)
    batches = [[ids[i] for i in rng.choice(n, 32)] for _ in range(n_batches)]
    start = time.perf_counter()
    cache.get(ids)
    first = time.perf_counter() - start
    start = time.perf_counter()
    for b in batches:
        cache.get(b)
    print(f"ContextCache: first read of all {n} windows {first * 1e3:.0f} ms (opens and decodes the shards), "
          f"then random batches of 32: {n_batches * 32 / (time.perf_counter() - start):,.0f} windows/s")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--logs", type=int, default=24, help="synthetic 12 s logs (5 windows each)")
    parser.add_argument("--windows", type=Path, help="an ingested data/windows to read instead")
    parser.add_argument("--limit", type=int, default=200, help="windows taken from --windows")
    parser.add_argument("--device", default="cpu", help="also embed on this device (compute.device)")
    parser.add_argument("--short", action="store_true", help="3 logs, one call per route: a quick check")
    args = parser.parse_args()
    if args.short:
        args.logs, args.limit = 3, min(args.limit, 15)
    device = torch_device(args.device)
    cfg = load_params(REPO / "params.yaml").embed
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.windows:
            windows = subset(args.windows, tmp / "windows", args.limit)
        else:
            windows = synth_windows(tmp, args.logs)
        ids = pq.read_table(windows / "windows.parquet", columns=["window_id"])["window_id"].to_pylist()
        images, history = WindowSource(windows).load(ids[:2] if args.short else ids[:8])
        print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (other work on the machine "
              "lowers the wall-clock rates; the per-CPU-second rates are what this code costs)")
        backbone_routes(images, history, args.short)
        cache_report(stage(cfg, windows, tmp, len(ids), device), ids, 20 if args.short else 200)
        print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
