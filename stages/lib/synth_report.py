"""The work of the `synth_report` stage (the synth shards' reports and samples -> one report over every
drive).

Its entry module, stages/synth_report.py, holds main and says what the stage reads and writes.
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

