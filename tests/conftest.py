"""Shared fixtures. Creating a fresh MLflow sqlite store takes seconds, so the session shares one."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def mlflow_store(tmp_path_factory) -> str:
    """A tracking URI (sqlite at an absolute path) shared by every test of the session; tests use their
    own experiment names so they never see each other's runs."""
    from stages.tracking import Tracker

    root = tmp_path_factory.mktemp("mlflow")
    uri = f"sqlite:///{root.resolve()}/mlflow.db"
    Tracker("smoke", uri=uri, experiment="session-warmup")  # creates the tables once
    return uri


SMOKE_SFT_EXPERIMENT = "test-sft-stage"  # the MLflow experiment of the shared workspace's base + sft runs


@pytest.fixture(scope="session")
def smoke_data_workspace(tmp_path_factory):
    """A stage working directory holding the smoke profile's windows, splits and context cache, made
    once per session by the real stages in-process (synth -> ingest -> split -> embed). Tests that
    change files work on copies."""
    from pathlib import Path

    import yaml

    import stages.embed
    import stages.ingest
    import stages.split
    import stages.synth

    repo = Path(__file__).resolve().parents[1]
    root = tmp_path_factory.mktemp("smoke")
    raw = yaml.safe_load((repo / "params.yaml").read_text())
    raw["profile"] = "smoke"
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        for stage in (stages.synth, stages.ingest, stages.split, stages.embed):
            stage.main()
    return root


@pytest.fixture(scope="session")
def smoke_sft_workspace(smoke_data_workspace, mlflow_store):
    """The smoke data workspace with Base and the three SFT experts trained by the base and sft stages
    (once per session; MLflow runs in the session store, experiment SMOKE_SFT_EXPERIMENT)."""
    import time

    import stages.base
    import stages.sft

    root = smoke_data_workspace
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        mp.setenv("MLFLOW_TRACKING_URI", mlflow_store)
        mp.setenv("MLFLOW_EXPERIMENT_NAME", SMOKE_SFT_EXPERIMENT)
        start = time.perf_counter()
        stages.base.main()
        stages.sft.main()
        print(f"base + sft on the smoke profile: {time.perf_counter() - start:.1f} s")
    return root
