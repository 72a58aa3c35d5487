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

from tqdm import tqdm

from stages.lib.common import params, run, shard_arg, write_json
from stages.lib.pool import worker_count
from stages.lib.synth import CORPORA, OUT, SHARDS, corpus_specs, shard_dirs, synth_one
from truckvla.sharding import shard_of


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
        pool = multiprocessing.get_context("fork").Pool(min(worker_count(cfg.workers), len(jobs)))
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

