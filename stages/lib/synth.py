"""The work of the `synth` stage (shard k of the embedded default's drive logs ->
data/raw/synth/<corpus>/shard-<k>/<scenario>.mcap).

Its entry module, stages/synth.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.lib import paths
from truckvla.config import SynthConfig
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate
from truckvla.world.types import ScenarioSpec
from truckvla.world.validation import drive_samples

OUT = paths.SYNTH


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

