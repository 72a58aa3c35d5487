"""DVC stage `synth@<k>`: shard k of the embedded default's drive logs ->
data/raw/synth/<corpus>/shard-<k>/<scenario>.mcap.

`python -m stages.synth <k>` simulates, renders (by its vehicle's camera rig) and writes as one MCAP
log each scenario whose shard is k (truckvla.sharding.shard_of over the top-level `shards`), in
parallel over processes, and writes data/raw/synth/shards/shard-<k>/:
  samples.json   every drive's world-validation samples (truckvla.world.validation.drive_samples)
  report.json    scenarios per corpus, images, bytes, seconds of this shard
which the `synth_report` stage merges. Everything derives from `synth.base_seed` and the scenario
(`ScenarioSpec.seed`), so a log's bytes do not depend on the shard count or on which process wrote it.
With `synth.enabled: false` (real logs configured) it writes only empty directories.
"""

from __future__ import annotations

import multiprocessing
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from stages.common import params, run, shard_arg, workers, write_json
from truckvla.config import SynthConfig
from truckvla.sharding import shard_of
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate
from truckvla.world.types import ScenarioSpec
from truckvla.world.validation import drive_samples

OUT = Path("data/raw/synth")
SHARDS = OUT / "shards"  # per-shard samples and reports
CORPORA = {"car": "car", "targeted": "truck", "general": "truck", "test": "truck"}  # corpus -> ego vehicle


def corpus_specs(cfg: SynthConfig) -> dict[str, list[ScenarioSpec]]:
    return {
        corpus: scenario_specs(corpus, getattr(cfg, corpus), vehicle, cfg.duration_s, cfg.base_seed)
        for corpus, vehicle in CORPORA.items()
    }


def shard_dirs(shard: int) -> list[Path]:
    """What member `shard` writes: its directory of each corpus, and of its samples and report."""
    return [OUT / corpus / f"shard-{shard}" for corpus in CORPORA] + [SHARDS / f"shard-{shard}"]


def synth_one(job: tuple[ScenarioSpec, str, SynthConfig]) -> tuple[int, int, dict]:
    """Simulate, render and write one scenario -> (log bytes, images rendered, its validation samples)."""
    spec, path, cfg = job
    drive = simulate(spec)
    rig = CameraRig.for_vehicle(spec.vehicle, width=cfg.image_width, height=cfg.image_height,
                                jpeg_quality=cfg.jpeg_quality)
    images = render_drive_jpeg(drive, rig)
    write_drive_mcap(drive, images, path, pose_jitter_s=cfg.pose_jitter_s, rig=rig,
                     rng=np.random.default_rng([spec.seed, 1]))
    return Path(path).stat().st_size, sum(len(v) for v in images.values()), drive_samples(drive)


def main() -> None:
    p = params()
    cfg, n_shards = p.synth, len(p.shards)
    shard = shard_arg(sys.argv[1:], n_shards)
    for directory in shard_dirs(shard):
        shutil.rmtree(directory, ignore_errors=True)
        directory.mkdir(parents=True)
    specs = corpus_specs(cfg) if cfg.enabled else {corpus: [] for corpus in CORPORA}
    mine = {corpus: [s for s in found if shard_of(s.scenario_id, n_shards) == shard]
            for corpus, found in specs.items()}
    jobs = [(spec, str(OUT / corpus / f"shard-{shard}" / f"{spec.scenario_id}.mcap"), cfg)
            for corpus, corpus_specs_ in mine.items() for spec in corpus_specs_]
    start, sizes, images, samples = time.perf_counter(), [], 0, []
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    if jobs:
        pool = multiprocessing.get_context("fork").Pool(min(workers(cfg.workers), len(jobs)))
        for size, n_images, found in tqdm(pool.imap_unordered(synth_one, jobs), total=len(jobs),
                                          desc=f"synth shard {shard}", unit="scenario"):
            sizes.append(size)
            images += n_images
            samples.append(found)
        pool.close()
        pool.join()  # the workers exit and are reaped, so RUSAGE_CHILDREN holds their CPU time
    seconds = time.perf_counter() - start
    cpu = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_seconds = cpu.ru_utime + cpu.ru_stime - cpu_before.ru_utime - cpu_before.ru_stime
    write_json(SHARDS / f"shard-{shard}" / "samples.json",
               {"drives": sorted(samples, key=lambda d: d["scenario_id"])})
    write_json(SHARDS / f"shard-{shard}" / "report.json", {
        "shard": shard,
        "shards": n_shards,
        "enabled": cfg.enabled,
        "scenarios": {corpus: len(s) for corpus, s in mine.items()},
        "images": images,
        "bytes": sum(sizes),
        "seconds": round(seconds, 2),
        "scenarios_per_s": round(len(jobs) / seconds, 2) if jobs else None,
        "images_per_s": round(images / seconds, 1) if jobs else None,
        "cpu_seconds": round(cpu_seconds, 1),  # the workers' CPU time: independent of the machine's load
        "scenarios_per_cpu_s": round(len(jobs) / cpu_seconds, 3) if jobs else None,
    })
    if not cfg.enabled:
        print("synth.enabled is false: no synthetic logs written (ingest.sources point at real logs)")
        return
    print(f"synth shard {shard} of {n_shards}: {len(jobs)} scenarios, {images} images, "
          f"{sum(sizes) / 1e6:.1f} MB in {seconds:.1f} s")


if __name__ == "__main__":
    run(main)
