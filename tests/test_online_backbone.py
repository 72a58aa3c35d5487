"""The online-backbone path end to end on the smoke profile's real models: the default backbone with
`embed.online: true` is computed by nothing in the embed stage, and fvs, a sweep member and eval read
their contexts through truckvla.cache.OnlineContext, matching the cached path within fp16 tolerance."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import sys

import pytest
import yaml

import stages.embed
import stages.eval
import stages.fvs
import stages.lib.runs
import stages.sweep
from truckvla.backbones import forward_calls
from truckvla.cache import OnlineContext, read_active
from truckvla.config import load_params

EXPERIMENT = "test-online-backbone"
PARTS = ("data/windows", "data/splits", "data/cache", "data/models", "params.yaml")
TOLERANCE_M = 5e-3  # the cache stores fp16 tokens, online ones are fp32: mean FDEs differed by 1.2-1.6 mm
TRAINED_TOLERANCE_M = 2e-2  # 100 training updates amplify that rounding a little
MEMBER = ("targeted", "2", "0")


def set_smoke(root, section, **values):
    raw = yaml.safe_load((root / "params.yaml").read_text())
    raw["profiles"]["smoke"].setdefault(section, {}).update(values)
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))


def run_stage(root, mp, mlflow_store, main, argv=("stage",)) -> str:
    mp.chdir(root)
    mp.setenv("MLFLOW_TRACKING_URI", mlflow_store)
    mp.setenv("MLFLOW_EXPERIMENT_NAME", EXPERIMENT)
    mp.setattr(sys, "argv", list(argv))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        main()
    return out.getvalue()


def copy(src, dst):
    for part in PARTS:
        (shutil.copytree if (src / part).is_dir() else shutil.copy)(src / part, dst / part)
    set_smoke(dst, "eval", workers=1, seeds=[0, 1], candidates=4)  # both paths alike, and quicker


def read(root, path):
    return json.loads((root / path).read_text())


@pytest.fixture(scope="module")
def both(smoke_workspace, tmp_path_factory, mlflow_store):
    """The same models through the cache and online: eval, the fvs stage and one sweep member each."""
    src = smoke_workspace
    cached, online = tmp_path_factory.mktemp("cached"), tmp_path_factory.mktemp("online")
    copy(src, cached)
    copy(src, online)
    logs = {}
    with pytest.MonkeyPatch.context() as mp:
        run_stage(cached, mp, mlflow_store, stages.eval.main)
        run_stage(cached, mp, mlflow_store, stages.sweep.main, ("sweep", *MEMBER))
        set_smoke(online, "embed", online=True)
        before = {p.name for p in (online / "data/cache").iterdir()}
        calls = forward_calls()
        logs["embed"] = "".join(run_stage(online, mp, mlflow_store, stages.embed.main, ("embed", str(k)))
                                for k in load_params(online / "params.yaml").shards)
        logs["embed_calls"] = forward_calls() - calls
        logs["cache_entries"] = (before, {p.name for p in (online / "data/cache").iterdir()})
        mp.chdir(online)
        logs["source"] = stages.lib.runs.load_inputs().cache
        run_stage(online, mp, mlflow_store, stages.eval.main)
        run_stage(online, mp, mlflow_store, stages.sweep.main, ("sweep", *MEMBER))
        run_stage(online, mp, mlflow_store, stages.fvs.main)
    return cached, online, logs


def test_the_embed_stage_computes_nothing_for_an_online_backbone(both):
    cached, online, logs = both
    assert logs["embed_calls"] == 0 and "is an online backbone; no cache written" in logs["embed"]
    before, after = logs["cache_entries"]
    assert after == before  # no new cache directory; each shard's active.json rewritten in place
    active = read_active(online / "data/cache")
    assert active["online"] is True and active["directories"] == []
    assert active["backbone_id"] == read_active(cached / "data/cache")["backbone_id"]  # same backbone


def test_training_and_evaluation_read_contexts_through_online_context(both):
    _, _, logs = both
    source = logs["source"]
    assert isinstance(source, OnlineContext) and source.backbone.online


def test_eval_online_matches_the_cached_path_for_every_method(both):
    cached, online, _ = both
    a, b = read(cached, "data/eval/metrics.json"), read(online, "data/eval/metrics.json")
    assert set(a["methods"]) == set(b["methods"])
    for method, cells in a["methods"].items():
        for metric, stat in cells["k1"].items():
            if metric.startswith(("ade", "fde")):
                assert b["methods"][method]["k1"][metric]["mean"] == pytest.approx(
                    stat["mean"], abs=TOLERANCE_M), (method, metric)


def test_fvs_and_a_sweep_member_validate_online_as_through_the_cache(both, smoke_workspace):
    cached, online, _ = both
    src = smoke_workspace
    frozen_cached = read(src, "data/models/fvs-mlp/metrics.json")["sft_val"]["ade@6.4s"]
    frozen_online = read(online, "data/models/fvs-mlp/metrics.json")["sft_val"]["ade@6.4s"]
    assert frozen_online == pytest.approx(frozen_cached, abs=TOLERANCE_M)
    member = "data/sweep/" + "-".join(MEMBER) + "/metrics.json"
    on, off = read(online, member), read(cached, member)
    assert on["init_val"]["ade@6.4s"] == pytest.approx(off["init_val"]["ade@6.4s"], abs=TOLERANCE_M)
    assert on["val"]["ade@6.4s"] == pytest.approx(off["val"]["ade@6.4s"], abs=TRAINED_TOLERANCE_M)
    assert on["test"]["ade@6.4s"]["mean"] == pytest.approx(off["test"]["ade@6.4s"]["mean"],
                                                           abs=TRAINED_TOLERANCE_M)
