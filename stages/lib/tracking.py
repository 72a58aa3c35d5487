"""MLflow tracking for the stages: one experiment per study, one run per trained model.

* Store: ``$MLFLOW_TRACKING_URI`` if set, else a sqlite database at an absolute path,
  ``sqlite:////<repo>/mlflow.db`` (the repository root is the stage's working directory). Artifacts
  of experiments created here go to ``<dir of the db>/mlruns`` (git-ignored).
* Experiment: ``$MLFLOW_EXPERIMENT_NAME`` if set, else ``truckvla-<profile>``: one per study.
* A run per trained model with its flattened params, per-step losses and validation metrics (names
  sanitized for MLflow: ``val/ade@6.4s`` is logged as ``val/ade_6.4s``), the checkpoint directory as
  artifacts, and tags: ``git.commit`` (+ ``git.dirty``), ``data.hash`` and one ``data.<name>_md5``
  per input, ``stage`` and ``model``. Nested runs (the sweep) pass ``parent_run_id`` explicitly:
  MLflow's active run is thread-local, so nothing here relies on ``mlflow.start_run``.

`pipeline/` may import this module too (the layering is pipeline -> stages -> truckvla).
"""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

DB_FILE = "mlflow.db"
ARTIFACT_DIR = "mlruns"
_FLUSH_EVERY = 500  # buffered metric values per log_batch call (MLflow allows 1000)

__all__ = [
    "TrackedRun",
    "Tracker",
    "data_hashes",
    "experiment_name",
    "flatten",
    "git_commit",
    "metric_name",
    "tracking_uri",
]


def tracking_uri(root: str | Path | None = None) -> str:
    """``$MLFLOW_TRACKING_URI`` or ``sqlite:////<abs root>/mlflow.db`` (root defaults to the cwd)."""
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    path = (Path(root) if root is not None else Path.cwd()).resolve() / DB_FILE
    return f"sqlite:///{path}"  # path is absolute, so this reads sqlite:////abs/path/mlflow.db


def experiment_name(profile: str) -> str:
    return os.environ.get("MLFLOW_EXPERIMENT_NAME") or f"truckvla-{profile}"


def metric_name(key: str) -> str:
    """MLflow allows letters, digits, _ - . space : / in names; '@' and the rest become '_'."""
    return re.sub(r"[^\w\-. :/]", "_", key)


def flatten(params: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """{"train": {"lr": 1e-3}} -> {"train.lr": "0.001"} (lists/tuples as their repr)."""
    out: dict[str, str] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = str(value)
    return out


def git_commit(root: str | Path | None = None) -> dict[str, str]:
    """{"git.commit": sha or "unknown", "git.dirty": "true"/"false"/"unknown"}."""
    cwd = Path(root) if root is not None else Path.cwd()
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"git.commit": "unknown", "git.dirty": "unknown"}
    return {"git.commit": sha, "git.dirty": "true" if dirty else "false"}


def _md5_paths(paths: str | Path | Sequence[str | Path]) -> str:
    """_md5_path of one path; of several, the md5 of their md5s (one path's list: that path's md5)."""
    if isinstance(paths, str | Path):
        return _md5_path(Path(paths))
    if len(paths) == 1:
        return _md5_path(Path(paths[0]))
    return hashlib.md5("".join(_md5_path(Path(p)) for p in paths).encode()).hexdigest()


def _md5_path(path: Path) -> str:
    """md5 of a file, or of a directory's sorted (relative path, md5) listing (like DVC's .dir hash)."""
    if path.is_file():
        h = hashlib.md5()
        with path.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        return h.hexdigest()
    h = hashlib.md5()
    for child in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(f"{child.relative_to(path).as_posix()}:{_md5_path(child)}\n".encode())
    return h.hexdigest()


def data_hashes(inputs: Mapping[str, str | Path | Sequence[str | Path]]) -> dict[str, str]:
    """{"data.<name>_md5": md5 per input file/dir (or list of them: each embed shard's), "data.hash": md5
    of them all} for run tags."""
    tags = {f"data.{name}_md5": _md5_paths(p) for name, p in sorted(inputs.items())}
    tags["data.hash"] = hashlib.md5(
        "".join(f"{k}={v};" for k, v in sorted(tags.items())).encode()
    ).hexdigest()
    return tags


class TrackedRun:
    """One MLflow run, addressed by id (no thread-local active run). Metrics are buffered and sent in
    batches; use as a context manager to end the run FINISHED, or FAILED on an exception."""

    def __init__(self, client, run_id: str):
        self.client, self.run_id = client, run_id
        self._buffer: list = []

    def log_params(self, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        items = [Param(k, v[:6000]) for k, v in flatten(params).items()]
        for i in range(0, len(items), 100):
            self.client.log_batch(self.run_id, params=items[i : i + 100])

    def set_tags(self, tags: Mapping[str, str]) -> None:
        from mlflow.entities import RunTag

        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        self._buffer += [Metric(metric_name(k), float(v), now, int(step)) for k, v in metrics.items()]
        if len(self._buffer) >= _FLUSH_EVERY:
            self.flush()

    __call__ = log_metrics  # a truckvla.training MetricSink

    def flush(self) -> None:
        while self._buffer:
            batch, self._buffer = self._buffer[:_FLUSH_EVERY], self._buffer[_FLUSH_EVERY:]
            self.client.log_batch(self.run_id, metrics=batch)

    def log_artifacts(self, path: str | Path, artifact_path: str | None = None) -> None:
        path = Path(path)
        if path.is_dir():
            self.client.log_artifacts(self.run_id, str(path), artifact_path)
        else:
            self.client.log_artifact(self.run_id, str(path), artifact_path)

    def end(self, status: str = "FINISHED") -> None:
        self.flush()
        self.client.set_terminated(self.run_id, status=status)

    def __enter__(self) -> TrackedRun:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is not None:  # the run says why it failed
            self.set_tags({"error": str(exc)[:5000] or exc_type.__name__})
        self.end("FAILED" if exc_type else "FINISHED")


class Tracker:
    """The study's experiment in the tracking store."""

    def __init__(self, profile: str, uri: str | None = None, experiment: str | None = None):
        from mlflow.tracking import MlflowClient

        self.uri = uri or tracking_uri()
        self.client = MlflowClient(tracking_uri=self.uri)
        self.experiment_name = experiment or experiment_name(profile)
        self.experiment_id = self._experiment()

    def _artifact_location(self) -> str | None:
        if not self.uri.startswith("sqlite:///"):
            return None
        db = Path(self.uri[len("sqlite:///") :])
        return (db.parent / ARTIFACT_DIR).resolve().as_uri()

    def _experiment(self) -> str:
        from mlflow.exceptions import MlflowException

        found = self.client.get_experiment_by_name(self.experiment_name)
        if found is not None:
            return found.experiment_id
        try:
            return self.client.create_experiment(
                self.experiment_name, artifact_location=self._artifact_location()
            )
        except MlflowException:  # created concurrently by a parallel stage
            found = self.client.get_experiment_by_name(self.experiment_name)
            if found is None:
                raise
            return found.experiment_id

    def start_run(
        self,
        name: str,
        *,
        params: Mapping[str, Any] | None = None,
        tags: Mapping[str, str] | None = None,
        parent_run_id: str | None = None,
    ) -> TrackedRun:
        all_tags = dict(tags or {})
        if parent_run_id:
            all_tags["mlflow.parentRunId"] = parent_run_id
        run = self.client.create_run(self.experiment_id, run_name=name, tags=all_tags)
        tracked = TrackedRun(self.client, run.info.run_id)
        if params:
            tracked.log_params(params)
        return tracked

    def run_with_tags(self, name: str, tags: Mapping[str, str], extra_tags: Mapping[str, str] | None = None,
                      params: Mapping[str, Any] | None = None) -> str:
        """The id of the newest run of this experiment carrying every one of `tags`, else of a new
        FINISHED run `name` with `tags`, `extra_tags` and `params` (later calls update it, not repeat it)."""
        query = " and ".join(f"tags.`{k}` = '{v}'" for k, v in tags.items())
        found = self.client.search_runs([self.experiment_id], filter_string=query, max_results=1,
                                        order_by=["attributes.start_time DESC"])
        if found:
            return found[0].info.run_id
        run = self.start_run(name, tags={**(extra_tags or {}), **tags}, params=params)
        self.client.set_terminated(run.run_id, status="FINISHED")
        return run.run_id

    def runs(self, filter_string: str = "") -> Iterable:
        return self.client.search_runs([self.experiment_id], filter_string=filter_string)
