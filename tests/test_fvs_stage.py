"""Stage fvs on the smoke profile: the four Stage II models on the frozen sft-targeted expert.

The workspace is the session's smoke study (tests/conftest.py): the real stages, synth to fvs, made its
data and models, and the fvs stage's output is the flow's log of it; its runs are in the study's MLflow
store. Tests that run the stage themselves do so in-process on a copy of its inputs.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from pipeline_helpers import study_runs

import stages.fvs
import stages.lib.runs
from pipeline.dvc import log_path
from stages.lib.common import StageError
from truckvla.config import ParamsError, load_params
from truckvla.contexts import TensorContexts
from truckvla.expert import load_expert
from truckvla.steer_training import validate_steering
from truckvla.steering import PARITY_TOLERANCE, load_steering
from truckvla.training import validate

REPO = Path(__file__).resolve().parents[1]
FVS, FAR = ("fvs-mlp", "fvs-transformer"), ("far-mlp", "far-transformer")
INPUTS = ("data/windows", "data/splits", "data/cache", "data/models/sft-targeted", "params.yaml")


def _copy_inputs(src, dst, parts=INPUTS):
    for part in parts:
        (shutil.copytree if (src / part).is_dir() else shutil.copy)(src / part, dst / part)


@pytest.fixture(scope="module")
def fvs_workspace(smoke_workspace):
    root = smoke_workspace
    stdout = log_path(root, load_params(root / "params.yaml").orchestration.log_dir, "fvs").read_text()
    metrics = {n: json.loads((root / "data/models" / n / "metrics.json").read_text()) for n in FVS + FAR}
    return root, metrics, stdout


def test_the_step_0_validation_is_an_independent_validation_of_the_frozen_sft(fvs_workspace):
    """The stage's recorded baseline (sft_val, and history step 0 of every model) equals the SFT
    training loop's own validation (truckvla.training.validate, not the steering code) of the
    sft-targeted checkpoint on disk, with the fvs stage's validation windows, seed and samples."""
    root, metrics, _ = fvs_workspace
    p = load_params(root / "params.yaml")
    expert, _ = load_expert(root / "data/models/sft-targeted")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        inputs = stages.lib.runs.load_inputs()
        val = stages.lib.runs.split_windows(inputs, "targeted", "val").spread(p.fvs.train.val_max_windows)
        independent = validate(expert, val, inputs.cache, p.fvs.train.val_seed, p.fvs.train.val_samples)
    for name, m in metrics.items():
        assert m["n_val_windows"] == len(val), name
        assert m["sft_val"]["ade@6.4s"] == pytest.approx(independent["ade@6.4s"], rel=1e-5), name
        assert m["history"][0]["ade@6.4s"] == pytest.approx(independent["ade@6.4s"], rel=1e-5), name


def test_training_lowers_the_objective_and_some_steered_model_beats_the_frozen_sft(fvs_workspace):
    _, metrics, _ = fvs_workspace
    for name in FVS:
        m = metrics[name]
        # the objective and the steered ADE on a fixed batch of training windows and noise
        assert m["history"][-1]["probe/loss"] < m["history"][0]["probe/loss"], name
        assert m["history"][-1]["probe/ade@6.4s"] < m["history"][0]["probe/ade@6.4s"], name
        # (the per-step minibatch losses are too noisy over smoke's 24 steps to compare thirds of them;
        # the probe above is the objective on one fixed batch and noise)
        assert all(np.isfinite(m["losses"])), name
    # the refinement is not vacuous: some Stage II model trained past step 0 and beats the frozen SFT
    improved = {n for n, m in metrics.items() if m["val"]["ade@6.4s"] < m["sft_val"]["ade@6.4s"]}
    assert improved and all(metrics[n]["best_step"] > 0 for n in improved)


def test_all_four_share_data_optimizer_budget_and_parameter_count_per_architecture(fvs_workspace):
    root, metrics, out = fvs_workspace
    smoke = load_params(root / "params.yaml")
    assert smoke.profile == "smoke"
    budget = {(m["steps"], m["batch_size"], m["n_train_windows"], m["n_val_windows"], m["eta_reference"])
              for m in metrics.values()}
    assert len(budget) == 1 and next(iter(budget))[0] == smoke.fvs.train.steps
    assert {len(m["losses"]) for m in metrics.values()} == {smoke.fvs.train.steps}
    for arch in ("mlp", "transformer"):
        a, b = metrics[f"fvs-{arch}"]["n_params"], metrics[f"far-{arch}"]["n_params"]
        assert abs(a - b) <= PARITY_TOLERANCE * a
        assert f"fvs-{arch} {a} vs far-{arch} {b} trainable parameters" in out


def test_each_model_is_a_safetensors_checkpoint_that_reproduces_its_validation(fvs_workspace):
    root, metrics, _ = fvs_workspace
    p = load_params(root / "params.yaml")
    expert, _ = load_expert(root / "data/models/sft-targeted")
    for name in FVS + FAR:
        directory = root / "data/models" / name
        assert sorted(f.name for f in directory.iterdir()) == ["config.json", "metrics.json",
                                                               "model.safetensors"]
        module, meta = load_steering(directory)
        assert module.spec.name == name and meta["best_step"] == metrics[name]["best_step"]
    # the saved fvs-transformer, re-validated with the same seeded noise, gives the recorded ADE
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        inputs = stages.lib.runs.load_inputs()
        val = stages.lib.runs.split_windows(inputs, "targeted", "val").spread(p.fvs.train.val_max_windows)
        ctx = TensorContexts(list(val.window_ids), inputs.cache.get(list(val.window_ids)))
    module, meta = load_steering(root / "data/models/fvs-transformer")
    assert meta["inference"] == {"alpha": p.fvs.alpha, "sample_steps": p.expert.sample_steps}
    got = validate_steering(expert, module, val, ctx, p.fvs.train.val_seed, p.fvs.train.val_samples,
                            meta["inference"]["alpha"])
    assert got["ade@6.4s"] == pytest.approx(metrics["fvs-transformer"]["val"]["ade@6.4s"], rel=1e-5)


def test_every_model_is_an_mlflow_run_with_params_metrics_and_its_checkpoint(fvs_workspace):
    root, metrics, _ = fvs_workspace
    found, client = study_runs(root, "fvs")
    runs = {r.info.run_name: r for r in found}
    assert set(runs) == set(FVS + FAR) and len(found) == len(runs)
    for name, run in runs.items():
        assert run.info.status == "FINISHED" and run.info.run_id == metrics[name]["mlflow_run_id"]
        assert run.data.params["model"] == name and run.data.params["init"] == "sft-targeted"
        assert run.data.params["n_params"] == str(metrics[name]["n_params"])
        assert run.data.params["fvs.lambda_b"] == str(load_params(REPO / "params.yaml").fvs.lambda_b)
        assert {"git.commit", "data.hash", "stage", "sft.init"} <= set(run.data.tags)
        assert len(client.get_metric_history(run.info.run_id, "train/loss")) == metrics[name]["steps"]
        assert run.data.metrics["selected/val_ade_6.4s"] == pytest.approx(metrics[name]["val"]["ade@6.4s"])
        assert run.data.metrics["selected/step"] == metrics[name]["best_step"]
        assert "sft/ade_6.4s" in run.data.metrics and "train/bridge" in run.data.metrics
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id, "model")}
        assert "model/model.safetensors" in artifacts and "model/config.json" in artifacts


def test_a_missing_sft_checkpoint_names_the_stage_to_run(smoke_workspace, tmp_path, monkeypatch):
    _copy_inputs(smoke_workspace, tmp_path, ("data/windows", "data/splits", "data/cache", "params.yaml"))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(StageError, match=r"sft-targeted/model.safetensors not found: .*\(dvc repro sft\)"):
        stages.fvs.main()


@pytest.mark.parametrize(("key", "value"), [("lambda_b", -1.0), ("lambda_t", -0.1), ("lambda_nr", -2.0),
                                            ("R_min", 0.0), ("R_min", -0.5), ("alpha", -0.1), ("beta", -1.0),
                                            ("regularization", -1e-3)])
def test_out_of_range_weights_are_refused_at_load_naming_the_key(key, value, tmp_path, monkeypatch):
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["fvs"][key] = value
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ParamsError, match=rf"params.yaml: fvs\.{key}: must be"):
        stages.fvs.main()
