"""The FVS model registry on a real sqlite MLflow store: the champion alias moves only for a better model."""

import json

import pytest

from pipeline.registry import TEST_METRIC, VAL_METRIC, Candidate, register, study_candidate
from stages.tracking import Tracker
from truckvla.config import RegistryConfig


@pytest.fixture
def tracker(mlflow_store, request):
    return Tracker("smoke", uri=mlflow_store, experiment=f"test-registry-{request.node.name}")


def trained_run(tracker, tmp_path, name: str) -> str:
    """A finished run with a `model` artifact directory, like the fvs stage logs."""
    model_dir = tmp_path / name
    model_dir.mkdir()
    (model_dir / "config.json").write_text("{}")
    with tracker.start_run(name) as run:
        run.log_artifacts(model_dir, "model")
    return run.run_id


def candidate(tracker, tmp_path, name, ade, metric=TEST_METRIC):
    return Candidate(variant="fvs-mlp", metric=metric, ade=ade, run_id=trained_run(tracker, tmp_path, name),
                     scores={"fvs-mlp": ade, "fvs-transformer": ade + 0.1})


def champion_version(tracker, cfg) -> str:
    return str(tracker.client.get_model_version_by_alias(cfg.model_name, cfg.alias).version)


def test_a_worse_model_does_not_move_the_champion_and_a_better_one_does(tracker, tmp_path, request):
    cfg = RegistryConfig(model_name=f"fvs-{request.node.name}"[:60], alias="champion")
    first = register(tracker.client, cfg, candidate(tracker, tmp_path, "first", 3.0))
    assert first.promoted and first.champion_version is None
    assert champion_version(tracker, cfg) == first.version

    worse = register(tracker.client, cfg, candidate(tracker, tmp_path, "worse", 3.2))
    assert not worse.promoted
    assert champion_version(tracker, cfg) == first.version
    assert "3.2000" in worse.message() and "3.0000" in worse.message() and "kept" in worse.message()

    better = register(tracker.client, cfg, candidate(tracker, tmp_path, "better", 2.5))
    assert better.promoted and better.champion_version == first.version and better.champion_ade == 3.0
    assert champion_version(tracker, cfg) == better.version
    assert "2.5000" in better.message() and "3.0000" in better.message() and "moved" in better.message()

    # Every version is registered with its score, and the decision is on the version.
    versions = tracker.client.search_model_versions(f"name='{cfg.model_name}'")
    assert len(versions) == 3
    decided = tracker.client.get_model_version(cfg.model_name, worse.version)
    assert decided.tags["ade_6.4s"] == "3.200000" and decided.tags["champion.decision"] == worse.message()
    assert decided.source.endswith("/model") and decided.run_id == worse.candidate.run_id


def test_an_equal_score_keeps_the_champion_and_test_scores_supersede_val_ones(tracker, tmp_path, request):
    cfg = RegistryConfig(model_name=f"fvs-{request.node.name}"[:60], alias="best")
    first = register(tracker.client, cfg, candidate(tracker, tmp_path, "val", 2.0, metric=VAL_METRIC))
    equal = register(tracker.client, cfg, candidate(tracker, tmp_path, "equal", 2.0, metric=VAL_METRIC))
    assert first.promoted and not equal.promoted
    on_test = register(tracker.client, cfg, candidate(tracker, tmp_path, "test", 9.0, metric=TEST_METRIC))
    assert on_test.promoted  # a test-scored model replaces a champion known only on validation
    back_to_val = register(tracker.client, cfg, candidate(tracker, tmp_path, "val2", 1.0, metric=VAL_METRIC))
    assert not back_to_val.promoted
    assert champion_version(tracker, cfg) == on_test.version


def write_model(root, variant, val_ade, run_id):
    d = root / "data/models" / variant
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps({"val": {"ade@6.4s": val_ade}, "mlflow_run_id": run_id}))


def test_the_study_candidate_is_the_better_fvs_variant_on_test_else_on_val(tmp_path):
    write_model(tmp_path, "fvs-mlp", 3.0, "run-mlp")
    write_model(tmp_path, "fvs-transformer", 3.5, "run-tf")
    on_val = study_candidate(tmp_path)
    assert (on_val.variant, on_val.metric, on_val.ade) == ("fvs-mlp", VAL_METRIC, 3.0)
    assert on_val.run_id == "run-mlp"
    methods = {v: {"k1": {"ade@6.4s": {"mean": ade, "std": 0.1}}}
               for v, ade in {"fvs-mlp": 2.9, "fvs-transformer": 2.7, "base": 1.0}.items()}
    (tmp_path / "data/eval").mkdir(parents=True)
    (tmp_path / "data/eval/metrics.json").write_text(json.dumps({"protocol": {}, "methods": methods}))
    on_test = study_candidate(tmp_path)
    assert (on_test.variant, on_test.metric, on_test.ade) == ("fvs-transformer", TEST_METRIC, 2.7)
    assert on_test.scores == {"fvs-mlp": 2.9, "fvs-transformer": 2.7}  # only FVS variants compete
