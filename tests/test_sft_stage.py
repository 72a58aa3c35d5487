"""Stages base and sft on the smoke profile: Base from the car corpus, then the three truck SFT runs.

The workspace is the session's smoke study (tests/conftest.py): the real stages made its data (synth:
world + cameras -> MCAP, ingest, split, embed: the frozen EfficientNet-Lite0 backbone -> context cache)
and trained its models. Every training run is tracked in the study's MLflow store, which a test reads
back with MlflowClient.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from pipeline_helpers import study_runs

import stages.base
import stages.lib.runs
import stages.sft
from stages.lib.catalog import BASE, made_by
from stages.lib.common import StageError
from truckvla.config import load_params

REPO = Path(__file__).resolve().parents[1]
EXPERIMENT = "test-sft-stage"  # the runs of this file's own stage calls
MODELS = (BASE.name, *(m.name for m in made_by("sft")))  # every model the base and sft stages train


@pytest.fixture(scope="module")
def trained(smoke_workspace):
    """Base and the SFT models, trained in the smoke study by the real base and sft stages."""
    root = smoke_workspace
    return {name: json.loads((root / "data/models" / name / "metrics.json").read_text()) for name in MODELS}


@pytest.fixture
def in_workspace(smoke_workspace, monkeypatch, mlflow_store):
    monkeypatch.chdir(smoke_workspace)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_store)
    monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", EXPERIMENT + "-bad-input")
    return smoke_workspace


def test_sft_lowers_validation_ade_on_truck_windows_below_base_and_the_fm_loss_decreases(trained):
    base, sft = trained["base"], trained["sft-targeted"]
    base_truck = base["truck_val"]["ade@6.4s"]
    # sft-targeted starts from Base: its step-0 validation is Base on the same truck windows and noise
    assert sft["init_val"]["ade@6.4s"] == pytest.approx(base_truck)
    assert sft["best_step"] > 0 and sft["val"]["ade@6.4s"] < base_truck
    assert sft["final_val"]["ade@6.4s"] < base_truck  # the trained weights, not only a lucky selection
    assert sft["val"]["ade@6.4s"] < 0.8 * base_truck
    for name, m in trained.items():
        losses = m["losses"]
        n = max(len(losses) // 10, 1)
        assert np.mean(losses[-n:]) < np.mean(losses[:n]), name
    assert trained["sft-general-targeted"]["init"].startswith("sft-general:")
    assert trained["sft-general"]["init"].startswith("base:")
    # the same update budget for every SFT run
    steps = {trained[n]["steps"] for n in ("sft-targeted", "sft-general", "sft-general-targeted")}
    assert steps == {load_params(REPO / "params.yaml", profile="smoke").sft.train.steps}


def test_each_model_is_a_safetensors_checkpoint_with_its_config(trained, smoke_workspace):
    root = smoke_workspace
    for name in trained:
        directory = root / "data/models" / name
        assert sorted(p.name for p in directory.iterdir()) == [
            "config.json",
            "metrics.json",
            "model.safetensors",
        ]
    assert not (root / "data/models/.work/base").exists()  # resumable checkpoints are cleaned up


def test_every_model_is_an_mlflow_run_with_params_metrics_tags_and_its_checkpoint(trained, smoke_workspace):
    found, client = study_runs(smoke_workspace, "base", "sft")
    runs = {r.info.run_name: r for r in found}
    assert set(runs) == set(trained) and len(found) == len(trained)
    for name, run in runs.items():
        assert run.info.status == "FINISHED" and run.info.run_id == trained[name]["mlflow_run_id"]
        assert run.data.params["model"] == name and run.data.params["train.steps"] == str(
            trained[name]["steps"]
        )
        assert {"git.commit", "data.hash", "data.splits_md5", "data.cache_index_md5"} <= set(run.data.tags)
        history = client.get_metric_history(run.info.run_id, "train/fm_loss")
        assert len(history) == trained[name]["steps"]
        assert run.data.metrics["val/ade_6.4s"] == pytest.approx(trained[name]["final_val"]["ade@6.4s"])
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id, "model")}
        assert "model/model.safetensors" in artifacts and "model/config.json" in artifacts
    assert "truck_val/ade_6.4s" in runs["base"].data.metrics


def test_missing_inputs_name_the_stage_to_run(in_workspace, tmp_path, monkeypatch):
    root = in_workspace
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(root / "params.yaml", empty / "params.yaml")
    monkeypatch.chdir(empty)
    with pytest.raises(
        StageError, match=r"windows.parquet not found: run the ingest stage first \(dvc repro ingest\)"
    ):
        stages.base.main()
    (empty / "data/windows").mkdir(parents=True)
    shutil.copy(root / "data/windows/windows.parquet", empty / "data/windows/windows.parquet")
    with pytest.raises(
        StageError, match=r"manifest.json not found: run the split stage first \(dvc repro split\)"
    ):
        stages.sft.main()
    shutil.copytree(root / "data/splits", empty / "data/splits")
    with pytest.raises(
        StageError, match=r"context cache not found .*run the embed stage first \(dvc repro embed\)"
    ):
        stages.base.main()


def test_sft_without_base_names_the_base_stage(in_workspace, tmp_path, monkeypatch):
    root = in_workspace
    work = tmp_path / "nobase"
    for sub in ("data/windows", "data/splits", "data/cache"):
        shutil.copytree(root / sub, work / sub)
    shutil.copy(root / "params.yaml", work / "params.yaml")
    monkeypatch.chdir(work)
    with pytest.raises(StageError, match=r"data/models/base/model.safetensors not found: run the base stage"):
        stages.sft.main()


def test_a_base_checkpoint_of_another_expert_size_is_refused_naming_both_shapes(
    in_workspace, trained, tmp_path, monkeypatch
):
    root = in_workspace
    work = tmp_path / "mismatch"
    for sub in ("data/windows", "data/splits", "data/cache", "data/models/base"):
        shutil.copytree(root / sub, work / sub)
    raw = yaml.safe_load((root / "params.yaml").read_text())
    raw["profiles"]["smoke"]["expert"]["d_model"] = 96
    (work / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    monkeypatch.chdir(work)
    with pytest.raises(
        StageError, match=r"has shape \[64, 64\] in the checkpoint but \[64, 96\] in the expert"
    ):
        stages.sft.main()
