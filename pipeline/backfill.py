"""`python -m pipeline.backfill [--root DIR]`: log the `selected/*` and `test/*` scores
(stages/lib/mlflow_scores.py)
of a study onto its MLflow runs, from its files, for a study whose stages ran before those names
existed (today's base, sft, fvs, sweep and eval stages log them themselves). Safe to repeat: the runs
are updated, and CTRV's and the blind variant's eval-only runs are found again by their tags.
"""

from __future__ import annotations

import argparse
import json
import os

from stages.lib import paths
from stages.lib.catalog import CATALOG
from stages.lib.common import params
from stages.lib.mlflow_scores import log_test_scores, metrics_on_test, model_run_id, selected_metrics
from stages.lib.report import read_sweep
from stages.lib.runs import load_inputs
from stages.lib.tracking import TrackedRun, Tracker


def backfill() -> dict[str, int]:
    """The study in the working directory; returns how many runs got which scores."""
    tracker = Tracker(params().profile)
    selected = 0
    for m in CATALOG:
        run_id = model_run_id(m)
        if run_id is not None:
            summary = json.loads((m.directory / "metrics.json").read_text())
            run = TrackedRun(tracker.client, run_id)
            run.log_metrics(selected_metrics(summary["best_step"], summary["val"]), summary["steps"])
            run.flush()
            selected += 1
    methods = json.loads(paths.EVAL_METRICS.read_text())["methods"]
    tested = log_test_scores(tracker, methods, load_inputs().data_tags)
    members = read_sweep()
    for member in members:
        run = TrackedRun(tracker.client, member["mlflow_run_id"])
        run.log_metrics(metrics_on_test({"k1": member["test"]}), member["steps"])
        run.flush()
    return {"selected": selected, "test": len(tested), "sweep members": len(members)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.backfill", description=__doc__.split("\n")[0])
    parser.add_argument("--root", default=".", help="the study's repository (default: the current directory)")
    os.chdir(parser.parse_args(argv).root)
    print(", ".join(f"{what}: {n} runs" for what, n in backfill().items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
