"""MLflow tracking helpers: store location, experiment per study, runs with params/metrics/tags/artifacts."""

from __future__ import annotations

import subprocess
from pathlib import Path

from mlflow.tracking import MlflowClient

from stages.lib.tracking import (
    Tracker,
    data_hashes,
    experiment_name,
    flatten,
    git_commit,
    metric_name,
    tracking_uri,
)

REPO = Path(__file__).resolve().parents[1]


def test_default_store_is_sqlite_at_an_absolute_path_and_the_env_overrides_it(monkeypatch, tmp_path):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    assert tracking_uri() == f"sqlite:////{str(tmp_path.resolve()).lstrip('/')}/mlflow.db"
    assert tracking_uri("rel") == f"sqlite:///{(tmp_path / 'rel').resolve()}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://tracking:5000")
    assert tracking_uri() == "http://tracking:5000"
    monkeypatch.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
    assert experiment_name("smoke") == "truckvla-smoke"
    monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", "mine")
    assert experiment_name("smoke") == "mine"


def test_names_params_and_hashes():
    assert metric_name("val/ade@6.4s") == "val/ade_6.4s"
    assert flatten({"train": {"lr": 0.001, "steps": 3}, "model": "base"}) == {
        "train.lr": "0.001",
        "train.steps": "3",
        "model": "base",
    }
    tags = git_commit(REPO)
    sha = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True
    ).stdout.strip()
    assert tags["git.commit"] == sha and tags["git.dirty"] in ("true", "false")


def test_data_hashes_follow_the_content(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "a.bin").write_bytes(b"abc")
    (tmp_path / "m.json").write_text("{}")
    first = data_hashes({"cache": tmp_path / "d", "splits": tmp_path / "m.json"})
    assert set(first) == {"data.cache_md5", "data.splits_md5", "data.hash"}
    assert first == data_hashes({"cache": tmp_path / "d", "splits": tmp_path / "m.json"})
    (tmp_path / "d" / "a.bin").write_bytes(b"abd")
    second = data_hashes({"cache": tmp_path / "d", "splits": tmp_path / "m.json"})
    assert second["data.cache_md5"] != first["data.cache_md5"] and second["data.hash"] != first["data.hash"]
    assert second["data.splits_md5"] == first["data.splits_md5"]


def test_runs_params_metrics_tags_artifacts_and_explicit_parents(mlflow_store, tmp_path):
    tracker = Tracker("smoke", uri=mlflow_store, experiment="test-tracking")
    db_dir = Path(mlflow_store[len("sqlite:///") :]).parent
    assert (
        tracker.client.get_experiment(tracker.experiment_id).artifact_location == (db_dir / "mlruns").as_uri()
    )
    assert (
        Tracker("smoke", uri=mlflow_store, experiment="test-tracking").experiment_id == tracker.experiment_id
    )
    parent = tracker.start_run("sweep", tags={"stage": "sweep"})
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "model.safetensors").write_bytes(b"weights")
    with tracker.start_run(
        "member", params={"train": {"lr": 0.001}}, tags={"data.hash": "abc"}, parent_run_id=parent.run_id
    ) as run:
        for step in range(1, 701):  # more than one batch of buffered values
            run({"train/fm_loss": 1.0 / step}, step)
        run.log_metrics({"val/ade@6.4s": 2.5}, 700)
        run.log_artifacts(tmp_path / "ckpt", "model")
    parent.end()

    client = MlflowClient(tracking_uri=mlflow_store)
    runs = {r.info.run_name: r for r in client.search_runs([tracker.experiment_id])}
    assert set(runs) == {"sweep", "member"}
    member = runs["member"]
    assert member.info.status == "FINISHED" and member.data.params["train.lr"] == "0.001"
    assert member.data.tags["mlflow.parentRunId"] == parent.run_id and member.data.tags["data.hash"] == "abc"
    history = client.get_metric_history(member.info.run_id, "train/fm_loss")
    assert len(history) == 700 and sorted(m.step for m in history) == list(range(1, 701))
    assert member.data.metrics["val/ade_6.4s"] == 2.5
    assert [a.path for a in client.list_artifacts(member.info.run_id, "model")] == ["model/model.safetensors"]


def test_a_failing_block_marks_the_run_failed(mlflow_store):
    tracker = Tracker("smoke", uri=mlflow_store, experiment="test-tracking-failed")
    try:
        with tracker.start_run("broken"):
            raise RuntimeError("boom")
    except RuntimeError:
        pass
    (run,) = MlflowClient(tracking_uri=mlflow_store).search_runs([tracker.experiment_id])
    assert run.info.status == "FAILED"
