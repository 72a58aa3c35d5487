"""The work of the `embed` stage (the frozen-backbone context of every window of shard k, computed once ->
data/cache/shard-<k>/).

Its entry module, stages/embed.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from stages.lib import paths
from stages.lib.common import StageError, write_json
from stages.lib.pool import map_tasks, worker_count
from stages.lib.windows import WINDOWS, image_store, read_image_store, read_windows
from truckvla.backbones import (
    N_IMAGES,
    FrozenBackbone,
    ImageError,
    build_backbone,
    decode_image,
    forward_calls,
)
from truckvla.cache import REPORT_FILE, CacheWriter, set_active, shard_root
from truckvla.config import EmbedConfig
from truckvla.device import describe
from truckvla.numerics import applied as numerics_applied
from truckvla.sharding import shard_of

OUT = paths.CACHE


def content_hash(history: np.ndarray, image_ids: Sequence[str], images: Sequence[bytes]) -> str:
    """What a cached context depends on besides the backbone: the history and every image's bytes."""
    h = hashlib.sha256(np.ascontiguousarray(history, dtype=np.float32).tobytes())
    for image_id, data in zip(image_ids, images, strict=True):
        h.update(image_id.encode() + b"\0" + hashlib.sha256(data).digest())
    return h.hexdigest()[:32]


_backbone: FrozenBackbone | None = None


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters


def tune_malloc() -> None:
    """Keep freed activation buffers in the heap (glibc): each forward otherwise mmaps and unmaps
    ~20 MB, and the page faults cost ~25 % of the encode time (bench/embed.py measures it)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's maximum
        libc.mallopt(M_TRIM_THRESHOLD, 256 << 20)
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


def _init_worker(cfg: EmbedConfig) -> None:
    global _backbone
    torch.set_num_threads(1)
    tune_malloc()
    _backbone = build_backbone(cfg)


def encode_task(task: list[tuple[str, list[bytes], np.ndarray]]):
    """Decode and encode a task of windows.

    Returns ([(window_id, fp16 tokens or None, skip reason or None)], encode calls, images encoded,
    CPU seconds).
    """
    assert _backbone is not None, "worker not initialised"
    calls_before, cpu = forward_calls(), time.process_time()
    done, images, history = [], [], []
    for window_id, jpegs, hist in task:
        try:
            decoded = []
            for k, data in enumerate(jpegs):
                try:
                    decoded.append(decode_image(data, _backbone.input_size))
                except ImageError as e:
                    raise ImageError(f"image {k} of {len(jpegs)}: {e}") from None
        except ImageError as e:
            done.append((window_id, None, f"undecodable {e}"))
            continue
        done.append((window_id, len(images), None))
        images.append(np.stack(decoded))
        history.append(hist)
    z = _backbone.encode(np.stack(images), np.stack(history)).to(torch.float16).numpy() if images else None
    out = [(w, None if slot is None else z[slot], reason) for w, slot, reason in done]
    return out, forward_calls() - calls_before, len(images) * N_IMAGES, time.process_time() - cpu


def embed(cfg: EmbedConfig, windows_dir: Path = WINDOWS, root: Path = OUT,
          backbone: FrozenBackbone | None = None, device: torch.device | str = "cpu",
          shard: int = 0, shards: int = 1) -> dict:
    """Embed every window of shard ``shard`` of ``shards`` of ``windows_dir`` not yet cached under
    ``root``/shard-<shard>; returns the report.

    ``backbone``: an already built instance of what ``cfg`` describes (tests and benchmarks reuse one);
    worker processes always build their own from ``cfg``. On a CUDA ``device`` one process encodes
    (batches of ``embed.batch_windows``) on the GPU.
    """
    device = torch.device(device)
    global _backbone
    start = time.perf_counter()
    every = read_windows(windows_dir)
    mine = [shard_of(s, shards) == shard for s in every.column("scenario_id").to_pylist()]
    table = every.filter(mine)
    try:
        built = build_backbone(cfg)  # cheap: the network loads on first use
    except ValueError as e:
        raise StageError(str(e)) from None
    if backbone is None:
        backbone = built
    elif backbone.backbone_id != built.backbone_id:
        raise ValueError(f"the given backbone {backbone.backbone_id} is not the configured "
                         f"{built.backbone_id}")
    described = backbone.describe()
    if backbone.online:  # nothing to cache: training/eval run it through truckvla.cache.OnlineContext
        set_active(root, described, build=dataclasses.asdict(cfg), shard=shard, shards=shards)
        print(f"embed: {backbone.backbone_id} is an online backbone; no cache written")
        return {"backbone_id": backbone.backbone_id, "online": True}
    directory = shard_root(root, shard) / backbone.backbone_id
    writer = CacheWriter(directory, described, cfg.shard_windows)
    others = {w for w, m in zip(every.column("window_id").to_pylist(), mine, strict=True) if not m}
    moved = [w for w in writer.index if w in others]  # now another shard's (the shard count changed)
    for w in moved:
        writer.drop(w)

    ids = table.column("window_id").to_pylist()
    corpora = table.column("corpus").to_pylist()
    histories = table.column("history").to_pylist()
    image_ids = table.column("image_ids").to_pylist()
    skipped: list[dict] = []
    reused = 0
    todo: list[tuple[str, list[bytes], np.ndarray]] = []
    contents: dict[str, str] = {}
    for corpus in sorted(set(corpora)):
        path = image_store(windows_dir, corpus)
        try:
            store = read_image_store(path) if path.is_file() else None
        except StageError as e:
            store, store_error = None, str(e)
        else:
            store_error = f"image store {path} not found"
        for i in (i for i, c in enumerate(corpora) if c == corpus):
            w = ids[i]
            if store is None:
                skipped.append({"window_id": w, "reason": store_error})
                writer.drop(w)
                continue
            missing = [(k, image_id) for k, image_id in enumerate(image_ids[i]) if image_id not in store]
            if missing:
                k, image_id = missing[0]
                reason = f"image {image_id} (image {k} of {len(image_ids[i])}) missing from {path}"
                skipped.append({"window_id": w, "reason": reason})
                writer.drop(w)
                continue
            history = np.asarray(histories[i], np.float32).reshape(-1, 3)
            if history.shape[0] != 16 or not np.isfinite(history).all() or len(image_ids[i]) != N_IMAGES:
                reason = (f"expected 16 finite history poses and {N_IMAGES} images, "
                          f"got {history.shape[0]} / {len(image_ids[i])}")
                skipped.append({"window_id": w, "reason": reason})
                writer.drop(w)
                continue
            jpegs = [store[image_id] for image_id in image_ids[i]]
            contents[w] = content_hash(history, image_ids[i], jpegs)
            if w in writer.index and writer.index[w][2] == contents[w]:
                reused += 1
            else:
                todo.append((w, jpegs, history))
        del store

    tasks = [todo[i : i + cfg.batch_windows] for i in range(0, len(todo), cfg.batch_windows)]
    n_workers = 1 if device.type == "cuda" else min(worker_count(cfg.workers), max(1, len(tasks)))
    embedded, calls, images, cpu_seconds = 0, 0, 0, 0.0
    progress = tqdm(total=len(todo), desc=f"embed {backbone.backbone_id}", unit="window", disable=not todo)
    t_encode = time.perf_counter()

    def collect(results):
        nonlocal embedded, calls, images, cpu_seconds
        for out, n_calls, n_images, n_cpu in results:
            calls += n_calls
            images += n_images
            cpu_seconds += n_cpu
            for w, z, reason in out:
                if z is None:
                    skipped.append({"window_id": w, "reason": reason})
                    writer.drop(w)
                else:
                    writer.add(w, contents[w], torch.from_numpy(z))
                    embedded += 1
            progress.update(len(out))

    def in_process() -> None:
        global _backbone
        _backbone = backbone.to(device)
        torch.set_num_threads(1)  # the cache bits must not depend on the worker count
        tune_malloc()

    if tasks:
        collect(map_tasks(encode_task, tasks, n_workers, _init_worker, (cfg,), workers_key="embed.workers",
                          in_process=in_process))
    encode_seconds = time.perf_counter() - t_encode
    progress.close()
    writer.close()

    current = sum(1 for w in ids if w in writer.index and writer.index[w][2] == contents.get(w))
    report = {
        "backbone_id": backbone.backbone_id,
        "backbone": backbone.name,
        "config": backbone.config(),
        "n_tokens": backbone.n_tokens,
        "dim": backbone.dim,
        "windows": len(ids),
        "embedded": embedded,
        "reused": reused,
        "skipped": len(skipped),
        "cached": current,
        "index_windows": len(writer.index),
        "shard": shard,
        "shards": shards,
        "moved_to_other_shards": len(moved),
        "backbone_calls": calls,
        "images_encoded": images,
        "workers": n_workers if tasks else 0,
        "device": describe(device),
        "numerics": numerics_applied(),
        "shards_written": writer.shards_written,
        "seconds": round(time.perf_counter() - start, 2),
        "images_per_s": round(images / encode_seconds, 1) if images else None,
        "windows_per_s": round(embedded / encode_seconds, 2) if embedded else None,
        "encode_cpu_seconds": round(cpu_seconds, 1),  # worker CPU time (decode + encode): load-independent
        "images_per_cpu_s": round(images / cpu_seconds, 1) if images else None,
        "skips": skipped,
    }
    write_json(directory / REPORT_FILE, report)
    if current == 0 and ids:
        raise StageError(f"nothing could be embedded: {len(ids)} windows, {len(skipped)} skipped "
                         f"(reasons in {directory / REPORT_FILE})")
    set_active(root, described, shard=shard, shards=shards)
    print(f"embed shard {shard} of {shards}: {len(ids)} windows -> {backbone.backbone_id}: "
          f"{embedded} embedded, {reused} cached, "
          f"{len(skipped)} skipped, in {report['seconds']:.1f} s"
          + (f" ({report['images_per_s']} images/s)" if images else "")
          + (f"; reasons in {directory / REPORT_FILE}" if skipped else ""))
    return report

