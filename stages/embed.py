"""DVC stage `embed@<k>`: the frozen-backbone context of every window of shard k, computed once ->
data/cache/shard-<k>/.

`python -m stages.embed <k>` reads data/windows/windows.parquet and data/windows/images/<corpus>.parquet,
takes the windows whose scenario's shard is k (truckvla.sharding.shard_of over the top-level `shards`;
the synth shards use the same function) and writes
  data/cache/shard-<k>/<backbone-id>/   fp16 safetensors shards + index.parquet + backbone.json
  data/cache/shard-<k>/<backbone-id>/embed_report.json   windows embedded, reused, skipped with the reason
  data/cache/shard-<k>/active.json      the backbone and shard count this run wrote
Readers see every shard's windows through truckvla.cache.active_cache. Incremental: a window whose
inputs (history + image bytes) are already cached under this backbone id is not recomputed; a changed
backbone config is a new id, hence a new directory. A window with an image missing from the image
store or not decodable is skipped with its reason (never zero-filled); the member fails only when
none of its current windows has a context. A window of another shard (the shard count changed) leaves
this shard's index, and is encoded by its own shard.

Work is spread over `embed.workers` processes of one torch thread each (measured faster on 2 cores than
one process with 2 threads, see bench/embed.py). The network runs one window at a time
(truckvla/backbones/efficientnet_lite.py) and a window's tokens are bit-identical alone or in a batch
(tests/test_backbones.py), so they depend neither on the worker count nor on which windows share its
task or shard (tests/test_shards.py compares 1 and 3 shards); no batch needs padding.
"""

from __future__ import annotations

import sys

from stages.lib.common import params, run, shard_arg
from stages.lib.embed import embed
from truckvla.device import torch_device


def main() -> None:
    p = params()
    shard = shard_arg(sys.argv[1:], len(p.shards))
    embed(p.embed, device=torch_device(p.compute.device), shard=shard, shards=len(p.shards))


if __name__ == "__main__":
    run(main)

