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


@pytest.fixture
def one_torch_thread():
    """Tiny models: one torch thread is fastest, and robust when the two cores are shared."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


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


SMOKE_FVS_EXPERIMENT = "test-fvs-stage"  # the MLflow experiment of the shared workspace's four fvs runs


@pytest.fixture(scope="session")
def smoke_fvs_workspace(smoke_sft_workspace, mlflow_store):
    """The smoke SFT workspace plus the fvs stage's four models (once per session): every model the
    eval stage reads. Returns (root, the fvs stage's stdout)."""
    import contextlib
    import io
    import time

    import stages.fvs

    root = smoke_sft_workspace
    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.chdir(root)
        mp.setenv("MLFLOW_TRACKING_URI", mlflow_store)
        mp.setenv("MLFLOW_EXPERIMENT_NAME", SMOKE_FVS_EXPERIMENT)
        start = time.perf_counter()
        stages.fvs.main()
    print(out.getvalue(), f"fvs stage on the smoke profile: {time.perf_counter() - start:.1f} s")
    return root, out.getvalue()
