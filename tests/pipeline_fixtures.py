"""Fixtures of the orchestration tests (a pytest plugin: test modules load it with
`pytest_plugins = ["pipeline_fixtures"]`, so its session fixtures exist once per session; helpers are
in pipeline_helpers).

* `prefect_harness`: Prefect's test harness (a temporary ephemeral API and database), once per session.
* `smoke_study`: the smoke study made twice in fresh copies of the repository — by `dvc repro` and by the
  study flow on a real 2-worker Dask LocalCluster — with their wall times.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from pipeline_helpers import dvc, repo_copy


@pytest.fixture(scope="session")
def prefect_harness(tmp_path_factory):
    from prefect.testing.utilities import prefect_test_harness

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PREFECT_HOME", str(tmp_path_factory.mktemp("prefect-home")))
        mp.setenv("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
        mp.setenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
        with prefect_test_harness(server_startup_timeout=120):
            yield


@dataclass(frozen=True)
class SmokeStudy:
    by_dvc: Path  # made by `dvc repro`
    by_flow: Path  # made by the study flow on a 2-worker Dask LocalCluster
    dvc_s: float
    flow_s: float
    flow_result: dict


@pytest.fixture(scope="session")
def smoke_study(tmp_path_factory, prefect_harness) -> SmokeStudy:
    from pipeline.flows import study, study_params, task_runner

    by_dvc = repo_copy(tmp_path_factory.mktemp("study-by-dvc"))
    by_flow = repo_copy(tmp_path_factory.mktemp("study-by-flow"))
    with pytest.MonkeyPatch.context() as mp:
        # Each copy's stages log to its own sqlite store, <copy>/mlflow.db.
        mp.delenv("MLFLOW_TRACKING_URI", raising=False)
        mp.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
        start = time.perf_counter()
        dvc("repro", cwd=by_dvc)
        dvc_s = time.perf_counter() - start
        cfg = study_params(by_flow).orchestration
        runner = task_runner(cfg, "dask")  # a real LocalCluster of dask.n_workers (2) processes
        assert cfg.dask.n_workers == 2 and not cfg.dask.address
        start = time.perf_counter()
        result = study.with_options(task_runner=runner)(root=str(by_flow))
        flow_s = time.perf_counter() - start
    print(f"smoke study: dvc repro {dvc_s:.1f} s, study flow (Dask, 2 workers) {flow_s:.1f} s")
    return SmokeStudy(by_dvc, by_flow, dvc_s, flow_s, result)
