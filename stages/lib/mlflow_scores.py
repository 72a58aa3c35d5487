"""The scores a model's MLflow run carries, so that the run-comparison view shows every model's own
numbers (the table of names is docs/models.md, "MLflow metrics"):

  selected/step, selected/val_<metric>   the validation of the checkpoint training selected and saved
                                          (data/models/<name>/metrics.json "best_step", "val")
  test/<k>/<metric>/<stat>               data/eval/metrics.json methods[<name>][<k>][<metric>][<stat>]
                                          (k1, k16; stat mean or std over seeds); sweep members: k1

Metric names go through stages.lib.tracking.metric_name ("ade@6.4s" -> "ade_6.4s"), so the UI and run
search accept them. The eval stage logs every model's test scores on the run that trained it (its
metrics.json "mlflow_run_id"); models eval computes without a training run of their own (CTRV, the
blind variant of sft-targeted's weights) get one run per data version, found again by its tags, so
re-running eval updates the same runs (the newest value of a metric is the run's value).
(`python -m pipeline.backfill` logs both onto the runs of a study tracked before these names existed.)
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from stages.lib.catalog import CATALOG, Model, model
from stages.lib.tracking import TrackedRun, Tracker, metric_name

EVAL_ONLY_STAGE = "eval-only"  # the `stage` tag of the runs of models without a training run

__all__ = ["EVAL_ONLY_STAGE", "log_test_scores", "metrics_on_test", "model_run_id", "selected_metrics"]


def selected_metrics(step: int, val: Mapping[str, float]) -> dict[str, float]:
    """{"selected/step", "selected/val_<metric>"} of the selected checkpoint's validation."""
    out = {"selected/step": float(step)}
    out.update({f"selected/val_{metric_name(k)}": float(v) for k, v in val.items() if k != "step"})
    return out


def metrics_on_test(cells: Mapping[str, Mapping]) -> dict[str, float]:
    """{"test/<k>/<metric>/<stat>"} of one model's eval cells {k: {metric: {"mean", "std"}}} (cells that
    are not metric tables, e.g. CTRV's "deterministic" flag, are not metrics)."""
    return {f"test/{k}/{metric_name(m)}/{stat}": float(value)
            for k, metrics in cells.items() if isinstance(metrics, Mapping)
            for m, stats in metrics.items() for stat, value in stats.items()}


def model_run_id(m: Model, root: Path = Path(".")) -> str | None:
    """The MLflow run that trained `m` (its metrics.json "mlflow_run_id"); None for a model without a
    training run (CTRV, evaluation-only variants)."""
    if m.stage is None:
        return None
    path = root / m.directory / "metrics.json"
    return json.loads(path.read_text()).get("mlflow_run_id") if path.is_file() else None


def _eval_only_run(tracker: Tracker, m: Model, data_tags: Mapping[str, str], root: Path) -> str:
    tags = {"stage": EVAL_ONLY_STAGE, "model": m.name, "data.hash": data_tags["data.hash"]}
    if m.weights_of is not None:
        tags["weights_of"] = m.weights_of
        tags["weights.run_id"] = model_run_id(model(m.weights_of), root) or "none"
    return tracker.run_with_tags(m.name, tags, extra_tags=data_tags, params={"model": m.name})


def log_test_scores(tracker: Tracker, methods: Mapping[str, Mapping], data_tags: Mapping[str, str],
                    root: Path = Path(".")) -> dict[str, str]:
    """Log each model's eval cells on its run; returns {model: run id}. A training run missing from this
    store (the model was trained against another one) is reported and left out."""
    from mlflow.exceptions import MlflowException

    runs = {}
    for m in CATALOG:
        if m.name not in methods:
            continue
        run_id = model_run_id(m, root)
        if run_id is None:
            run_id = _eval_only_run(tracker, m, data_tags, root)
        else:
            try:
                tracker.client.get_run(run_id)
            except MlflowException:
                print(f"note: {m.name}'s training run {run_id} is not in {tracker.uri}: its test scores "
                      "are only in data/eval/metrics.json")
                continue
        tracked = TrackedRun(tracker.client, run_id)
        tracked.log_metrics(metrics_on_test(methods[m.name]), 0)
        tracked.flush()
        runs[m.name] = run_id
    return runs

