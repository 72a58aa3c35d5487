"""Which shard a scenario belongs to: the synth and embed stages run one DVC matrix member per shard."""

from __future__ import annotations

import zlib


def shard_of(scenario_id: str, n_shards: int) -> int:
    """crc32 of the scenario id mod ``n_shards``: a function of the scenario alone (never of the
    process, the order or the other scenarios), so foreign logs shard the same way as synthetic ones."""
    return zlib.crc32(scenario_id.encode()) % n_shards
