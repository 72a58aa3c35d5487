"""DVC stage `synth`: the embedded default's drive logs -> data/raw/synth/<corpus>/<scenario>.mcap.

Each scenario is simulated, rendered by its vehicle's camera rig and written as one MCAP log,
in parallel over processes. `world_validation.json/.png` beside the logs measure what separates the
truck from the car in the generated drives (lane-change duration, braking, clearance, off-tracking).
Everything derives from `synth.base_seed`, so the same params give the same logs. With
`synth.enabled: false` (real logs configured) it writes only empty directories.
"""

from __future__ import annotations

import multiprocessing
import shutil
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from stages.common import params, run, workers, write_json
from truckvla.config import SynthConfig
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate
from truckvla.world.types import Drive, ScenarioSpec
from truckvla.world.validation import plot_world_validation, world_validation

OUT = Path("data/raw/synth")
CORPORA = {"car": "car", "targeted": "truck", "general": "truck", "test": "truck"}  # corpus -> ego vehicle


def corpus_specs(cfg: SynthConfig) -> dict[str, list[ScenarioSpec]]:
    return {
        corpus: scenario_specs(corpus, getattr(cfg, corpus), vehicle, cfg.duration_s, cfg.base_seed)
        for corpus, vehicle in CORPORA.items()
    }


def synth_one(job: tuple[ScenarioSpec, str, SynthConfig]) -> tuple[int, int, Drive]:
    """Simulate, render and write one scenario -> (log bytes, images rendered, the drive)."""
    spec, path, cfg = job
    drive = simulate(spec)
    rig = CameraRig.for_vehicle(spec.vehicle, width=cfg.image_width, height=cfg.image_height,
                                jpeg_quality=cfg.jpeg_quality)
    images = render_drive_jpeg(drive, rig)
    write_drive_mcap(drive, images, path, pose_jitter_s=cfg.pose_jitter_s, rig=rig,
                     rng=np.random.default_rng([spec.seed, 1]))
    return Path(path).stat().st_size, sum(len(v) for v in images.values()), drive


def main() -> None:
    cfg = params().synth
    shutil.rmtree(OUT, ignore_errors=True)
    for corpus in CORPORA:
        (OUT / corpus).mkdir(parents=True)
    if not cfg.enabled:
        print("synth.enabled is false: no synthetic logs written (ingest.sources point at real logs)")
        return
    specs = corpus_specs(cfg)
    jobs = [(spec, str(OUT / corpus / f"{spec.scenario_id}.mcap"), cfg)
            for corpus, corpus_specs_ in specs.items() for spec in corpus_specs_]
    start, sizes, images, drives = time.perf_counter(), [], 0, []
    with multiprocessing.get_context("fork").Pool(workers(cfg.workers)) as pool:
        for size, n_images, drive in tqdm(pool.imap_unordered(synth_one, jobs), total=len(jobs), desc="synth",
                                          unit="scenario"):
            sizes.append(size)
            images += n_images
            drives.append(drive)
    seconds = time.perf_counter() - start
    validation = world_validation(drives)
    write_json(OUT / "world_validation.json", validation)
    plot_world_validation(validation, OUT / "world_validation.png")
    write_json(OUT / "synth_report.json", {
        "scenarios": {corpus: len(s) for corpus, s in specs.items()},
        "images": images,
        "seconds": round(seconds, 2),
        "scenarios_per_s": round(len(jobs) / seconds, 2),
        "images_per_s": round(images / seconds, 1),
        "mb_total": round(sum(sizes) / 1e6, 2),
        "kb_per_scenario": round(sum(sizes) / max(len(sizes), 1) / 1e3, 1),
    })
    print(f"synth: {len(jobs)} scenarios, {images} images, {sum(sizes) / 1e6:.1f} MB in {seconds:.1f} s")


if __name__ == "__main__":
    run(main)
