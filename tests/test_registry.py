"""The FVS model registry on a real sqlite MLflow store: the variant and the champion are chosen on
validation, never on test, and the alias moves only for a better model."""

import json

import pytest

from pipeline.registry import DECIDING_METRIC, Candidate, register, study_candidate
from stages.lib.tracking import Tracker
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


def source(tracker, cand) -> str:
    return f"{tracker.client.get_run(cand.run_id).info.artifact_uri}/model"


def decide(tracker, cfg, cand):
    return register(tracker.client, cfg, cand, source(tracker, cand))


def candidate(tracker, tmp_path, name, val_ade, test_ade=None):
    return Candidate(variant="fvs-mlp", val_ade=val_ade, run_id=trained_run(tracker, tmp_path, name),
                     val_scores={"fvs-mlp": val_ade, "fvs-transformer": val_ade + 0.1},
                     test_scores={} if test_ade is None else {"fvs-mlp": test_ade})


def champion_version(tracker, cfg) -> str:
    return str(tracker.client.get_model_version_by_alias(cfg.model_name, cfg.alias).version)


def test_a_worse_model_does_not_move_the_champion_and_a_better_one_does(tracker, tmp_path, request):
    cfg = RegistryConfig(model_name=f"fvs-{request.node.name}"[:60], alias="champion")
    first = decide(tracker, cfg, candidate(tracker, tmp_path, "first", 3.0))
    assert first.promoted and first.champion_version is None
    assert champion_version(tracker, cfg) == first.version

    worse = decide(tracker, cfg, candidate(tracker, tmp_path, "worse", 3.2))
    assert not worse.promoted
    assert champion_version(tracker, cfg) == first.version
    assert "3.2000" in worse.message() and "3.0000" in worse.message() and "kept" in worse.message()

    better = decide(tracker, cfg, candidate(tracker, tmp_path, "better", 2.5))
    assert better.promoted and better.champion_version == first.version and better.champion_val_ade == 3.0
    assert champion_version(tracker, cfg) == better.version
    assert "2.5000" in better.message() and "3.0000" in better.message() and "moved" in better.message()

    # Every version is registered with its score, and the decision is on the version.
    versions = tracker.client.search_model_versions(f"name='{cfg.model_name}'")
    assert len(versions) == 3
    decided = tracker.client.get_model_version(cfg.model_name, worse.version)
    assert decided.tags["val_ade_6.4s"] == "3.200000" and decided.tags["champion.decision"] == worse.message()
    assert decided.tags["decided_on"] == DECIDING_METRIC
    assert decided.source.endswith("/model") and decided.run_id == worse.candidate.run_id


def test_an_equal_score_keeps_the_champion_and_test_figures_never_decide(tracker, tmp_path, request):
    cfg = RegistryConfig(model_name=f"fvs-{request.node.name}"[:60], alias="best")
    first = decide(tracker, cfg, candidate(tracker, tmp_path, "first", 2.0, test_ade=5.0))
    equal = decide(tracker, cfg, candidate(tracker, tmp_path, "equal", 2.0, test_ade=1.0))
    assert first.promoted and not equal.promoted  # a far better test figure does not move the alias
    worse_val = decide(tracker, cfg, candidate(tracker, tmp_path, "worse", 2.1, test_ade=0.5))
    assert not worse_val.promoted
    assert champion_version(tracker, cfg) == first.version
    # Both figures are logged: the deciding validation one and the test one, for information.
    tags = tracker.client.get_model_version(cfg.model_name, worse_val.version).tags
    assert (tags["val_ade_6.4s"], tags["test_ade_6.4s"]) == ("2.100000", "0.500000")
    assert "val/ade@6.4s 2.1000 m; test 0.5000 m, for information" in worse_val.message()


def write_model(root, variant, val_ade, run_id):
    d = root / "data/models" / variant
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps({"val": {"ade@6.4s": val_ade}, "mlflow_run_id": run_id}))


def write_eval(root, test_ades):
    methods = {v: {"k1": {"ade@6.4s": {"mean": ade, "std": 0.1}}} for v, ade in test_ades.items()}
    (root / "data/eval").mkdir(parents=True)
    (root / "data/eval/metrics.json").write_text(json.dumps({"protocol": {}, "methods": methods}))


def test_the_validation_winner_is_chosen_even_when_it_is_worse_on_test(tmp_path):
    write_model(tmp_path, "fvs-mlp", 3.0, "run-mlp")  # better on validation ...
    write_model(tmp_path, "fvs-transformer", 3.5, "run-tf")
    write_eval(tmp_path, {"fvs-mlp": 2.9, "fvs-transformer": 2.7, "base": 1.0})  # ... worse on test
    chosen = study_candidate(tmp_path)
    assert (chosen.variant, chosen.val_ade, chosen.run_id) == ("fvs-mlp", 3.0, "run-mlp")
    assert chosen.val_scores == {"fvs-mlp": 3.0, "fvs-transformer": 3.5}
    assert chosen.test_scores == {"fvs-mlp": 2.9, "fvs-transformer": 2.7}  # only FVS variants; information
    assert chosen.test_ade == 2.9


def test_the_choice_is_the_same_with_or_without_eval(tmp_path):
    write_model(tmp_path, "fvs-mlp", 3.6, "run-mlp")
    write_model(tmp_path, "fvs-transformer", 3.5, "run-tf")
    before = study_candidate(tmp_path)
    write_eval(tmp_path, {"fvs-mlp": 1.0, "fvs-transformer": 9.0})
    after = study_candidate(tmp_path)
    assert before.variant == after.variant == "fvs-transformer" and before.test_ade is None
    assert after.test_ade == 9.0


def test_a_model_without_a_validation_figure_is_refused_naming_the_file(tmp_path):
    d = tmp_path / "data/models/fvs-mlp"
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps({"mlflow_run_id": "r"}))
    with pytest.raises(ValueError, match=r"fvs-mlp/metrics.json: no val.ade@6.4s .*dvc repro fvs"):
        study_candidate(tmp_path)
