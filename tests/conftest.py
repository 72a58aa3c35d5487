"""Shared fixtures, each made once per session.

* `mlflow_store`: a sqlite MLflow store (creating one takes seconds) for tests that track their own runs.
* `prefect_harness`: Prefect's test harness (a temporary ephemeral API and database).
* `smoke_study`: the smoke study, made once in a fresh copy of the repository by the study flow on a
  real 2-worker Dask LocalCluster (each stage a `dvc repro --single-item`, so the tree is the one
  `dvc repro` leaves). Every end-to-end test (DVC pipeline, study flow, MLflow UI, retraining) asserts
  its own behaviour on it; a test that changes anything works on `smoke_study.copy(...)`.
* `smoke_workspace`: one such copy for the stage tests, which run stages in-process in it (or in
  copies of it) and read the study's MLflow runs from its store (experiment SMOKE_EXPERIMENT).

`make test` runs the suite on pytest-xdist workers (`-n 2 --dist loadgroup`): the study is built once
for all of them (the first worker to need it builds it under a file lock, the others wait and reuse
it). `pytest_collection_modifyitems` orders the work so that the build starts first, on its own worker,
with the retraining test (which reruns the study) right after it in the group `study-chain`, while the
other worker runs the tests that need no study; every other test is grouped by module, so a module's
own fixtures are made once.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from filelock import FileLock
from pipeline_helpers import repo_copy

STUDY_CHAIN = "study-chain"  # the xdist group of the study's build and the retraining rerun
STUDY_FIXTURES = ("smoke_study", "smoke_workspace")


def pytest_collection_modifyitems(config, items):
    """The study chain first, then the tests that need no study, then the other study tests; every test
    outside the chain grouped with its module's tests of the same kind (see the module docstring)."""
    def kind(item) -> int:
        if any(STUDY_CHAIN in (*m.args, m.kwargs.get("name")) for m in item.iter_markers("xdist_group")):
            return 0
        return 2 if any(f in item.fixturenames for f in STUDY_FIXTURES) else 1

    items.sort(key=kind)  # stable: the collection order within each kind
    for item in items:
        if kind(item) != 0:
            item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}:{kind(item)}"))


def shared_tmp(tmp_path_factory) -> Path:
    """The session's temporary directory that every xdist worker sees (each worker's own is below it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def mlflow_store(tmp_path_factory) -> str:
    """A tracking URI (sqlite at an absolute path) shared by every test of the session; tests use their
    own experiment names so they never see each other's runs."""
    from stages.lib.tracking import Tracker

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
    root: Path  # the study's repository; no test changes it (they change copies)
    seconds: float  # the flow's wall time
    result: dict  # what the flow returned: {"stages", "seconds", "decision"}

    def copy(self, dest: Path) -> Path:
        """The study at `dest`: the repository, its DVC cache and its MLflow store, whose runs' and
        models' artifact locations are moved to the copy's own mlruns (so the copy never writes into
        the shared study)."""
        shutil.copytree(self.root, dest, symlinks=True)
        _move_mlflow_paths(dest / "mlflow.db", str(self.root), str(dest))
        return dest


def _move_mlflow_paths(db: Path, old: str, new: str) -> None:
    """Rewrite every text value of the sqlite store that names a path under `old` to `new`."""
    with sqlite3.connect(db) as con:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        for table in tables:
            for _, column, kind, *_ in con.execute(f'PRAGMA table_info("{table}")').fetchall():
                if any(t in kind.upper() for t in ("CHAR", "TEXT", "CLOB")):
                    con.execute(f'UPDATE "{table}" SET "{column}" = REPLACE("{column}", ?, ?) '
                                f'WHERE "{column}" LIKE ?', (old, new, f"%{old}%"))


@pytest.fixture(scope="session")
def smoke_study(tmp_path_factory, prefect_harness) -> SmokeStudy:
    shared = shared_tmp(tmp_path_factory) / "smoke-study"
    record = shared / "study.json"  # what the build left: {"seconds", "result"} or {"error"}
    with FileLock(f"{shared}.lock"):
        if not record.is_file():
            shared.mkdir()
            try:
                record.write_text(json.dumps(_build_smoke_study(shared / "repo")))
            except BaseException as e:
                record.write_text(json.dumps({"error": f"{type(e).__name__}: {e}"}))
                raise
    built = json.loads(record.read_text())
    if "error" in built:
        pytest.fail(f"the smoke study failed to build in another worker: {built['error']}")
    return SmokeStudy(shared / "repo", built["seconds"], built["result"])


def _build_smoke_study(root: Path) -> dict:
    from pipeline.flows import study, study_params, task_runner

    repo_copy(root)
    with pytest.MonkeyPatch.context() as mp:
        # The stages log to the study's own sqlite store, <root>/mlflow.db.
        mp.delenv("MLFLOW_TRACKING_URI", raising=False)
        mp.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
        cfg = study_params(root).orchestration
        runner = task_runner(cfg, "dask")  # a real LocalCluster of dask.n_workers (2) processes
        assert cfg.dask.n_workers == 2 and not cfg.dask.address
        start = time.perf_counter()
        result = study.with_options(task_runner=runner)(root=str(root))
        seconds = time.perf_counter() - start
    print(f"smoke study: study flow (Dask, 2 workers) {seconds:.1f} s")
    return {"seconds": seconds, "result": result}


@pytest.fixture(scope="session")
def smoke_workspace(smoke_study, tmp_path_factory) -> Path:
    """A copy of the smoke study for the stage tests: params.yaml, data/ (raw logs, windows, splits,
    context cache, every model, eval, sweep, report, the flow's stage logs in data/logs) and the MLflow
    store with the stages' runs. Tests that change files work on copies of it."""
    return smoke_study.copy(tmp_path_factory.mktemp("smoke-workspace") / "repo")
