"""The `synth_report` stage's work (its entry module, stages/synth_report.py, holds only main).

DVC stage `synth_report`: the synth shards' reports and samples -> one report over every drive.

Reads data/raw/synth/shards/shard-<k>/{report,samples}.json of every shard 0..n-1 (the top-level
`shards`) and writes
  data/raw/synth/world_validation.json/.png  what separates the truck from the car in the generated
                                             drives (truckvla.world.validation), over all shards
  data/raw/synth/synth_report.json           scenarios per corpus, images, MB, and each shard's seconds
The drives are merged sorted by scenario_id, so both files are the same for any shard count.
"""

from __future__ import annotations

import json

from stages.lib import paths
from stages.lib.common import StageError

OUT = paths.SYNTH


SHARDS = OUT / "shards"  # written by stages/synth.py


def read_shard(shard: int, n_shards: int) -> tuple[dict, list[dict]]:
    directory = SHARDS / f"shard-{shard}"
    try:
        report = json.loads((directory / "report.json").read_text())
        samples = json.loads((directory / "samples.json").read_text())["drives"]
    except FileNotFoundError as e:
        raise StageError(f"{e.filename} not found: run synth shard {shard} (dvc repro synth@{shard})"
                         ) from None
    if report["shards"] != n_shards:
        raise StageError(f"{directory / 'report.json'} was written for {report['shards']} shards, "
                         f"params.yaml has {n_shards}: run the synth shards (dvc repro synth)")
    return report, samples

