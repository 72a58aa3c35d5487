"""Sharding does not change the data. The smoke study (tests/conftest.py: the study flow on a 2-worker
Dask LocalCluster, with params.yaml's 3 shards) against the smoke profile's synth -> ingest -> embed run
by a real `dvc repro` in a copy of the repository (tests/pipeline_helpers.repo_copy) with `shards` set
to 1 shard: byte-identical logs per scenario, byte-identical window tables and image stores, the same
world validation, and bit-identical context tokens for the same window set."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import torch
import yaml
from pipeline_helpers import dvc, repo_copy

from truckvla.cache import active_cache, read_active
from truckvla.logs.files import log_files
from truckvla.sharding import shard_of

CORPORA = ("car", "targeted", "general", "test")


@pytest.fixture(scope="module")
def sharded(tmp_path_factory, smoke_study) -> dict[int, Path]:
    assert yaml.safe_load((smoke_study.root / "params.yaml").read_text())["shards"] == [0, 1, 2]
    root = repo_copy(tmp_path_factory.mktemp("shards-1") / "repo")
    raw = yaml.safe_load((root / "params.yaml").read_text())
    raw["shards"] = [0]
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    start = time.perf_counter()
    out = dvc("repro", "embed", "synth_report", cwd=root).stdout
    assert "Running stage 'embed@0'" in out and "Running stage 'synth@0'" in out, out
    print(f"shards: 1 shard, synth + synth_report + ingest + embed by dvc repro "
          f"{time.perf_counter() - start:.1f} s")
    return {1: root, 3: smoke_study.root}


def test_each_scenarios_log_is_the_same_bytes_whichever_shard_wrote_it(sharded):
    for corpus in CORPORA:
        logs = {n: {p.name: p for p in log_files(root / "data/raw/synth" / corpus)}
                for n, root in sharded.items()}
        assert logs[1].keys() == logs[3].keys() and logs[1], corpus
        for name, path in logs[3].items():
            assert path.parent.name == f"shard-{shard_of(path.stem, 3)}"  # the scenario's own shard
            assert path.read_bytes() == logs[1][name].read_bytes(), name
    assert len({p.parent for p in log_files(sharded[3] / "data/raw/synth")}) > 4  # really spread


def test_the_merged_world_validation_and_synth_report_do_not_depend_on_the_shard_count(sharded):
    one, three = (sharded[n] / "data/raw/synth" for n in (1, 3))
    assert (one / "world_validation.json").read_bytes() == (three / "world_validation.json").read_bytes()
    reports = [json.loads((d / "synth_report.json").read_text()) for d in (one, three)]
    for key in ("scenarios", "images", "mb_total"):
        assert reports[0][key] == reports[1][key], key
    assert [len(r["shards"]) for r in reports] == [1, 3]


def test_the_window_tables_and_image_stores_are_byte_identical(sharded):
    for name in ("windows.parquet", *(f"images/{c}.parquet" for c in CORPORA)):
        one, three = (sharded[n] / "data/windows" / name for n in (1, 3))
        assert one.read_bytes() == three.read_bytes(), name


def test_the_context_tokens_are_bit_identical_for_the_same_windows(sharded):
    caches = {n: active_cache(root / "data/cache") for n, root in sharded.items()}
    assert read_active(sharded[3] / "data/cache")["shards"] == 3 and len(caches[3].directories) == 3
    ids = caches[1].window_ids
    assert caches[3].window_ids == ids and len(ids) > 100
    assert caches[1].backbone_id == caches[3].backbone_id
    assert torch.equal(caches[1].get(ids), caches[3].get(ids))
    for k, directory in enumerate(caches[3].directories):  # each shard holds its own scenarios' windows
        report = json.loads((directory / "embed_report.json").read_text())
        assert report["shard"] == k and report["cached"] == report["windows"] > 0
    cached = [json.loads((d / "embed_report.json").read_text())["cached"] for d in caches[3].directories]
    assert sum(cached) == len(ids)
