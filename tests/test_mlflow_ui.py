"""The MLflow UI over the study's sqlite store: a real `mlflow ui` on a free loopback port serves the
study's runs, their metrics, the registered champion and the report artifact through its REST API."""

import os
import sys
import time
import urllib.parse
import urllib.request

import pytest
from pipeline_helpers import free_port, get_json, post_json, spawn, stop, wait_for_http

from stages.lib.tracking import experiment_name, tracking_uri
from truckvla.config import load_params


@pytest.mark.slow
def test_the_mlflow_ui_serves_the_study_runs_metrics_champion_and_report(smoke_study, tmp_path):
    root = smoke_study.root
    params = load_params(root / "params.yaml")
    port = free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    start = time.perf_counter()
    ui = spawn([sys.executable, "-m", "mlflow", "ui", "--workers", "1", "--backend-store-uri",
                tracking_uri(root), "--host", "127.0.0.1", "--port", str(port)], tmp_path / "mlflow-ui.log",
               env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for_http(f"{base}/health", 90, ui)
        api = f"{base}/api/2.0/mlflow"
        experiment = get_json(f"{api}/experiments/get-by-name",
                              experiment_name=experiment_name(params.profile))
        experiment_id = experiment["experiment"]["experiment_id"]
        search = {"experiment_ids": [experiment_id], "max_results": 1000}
        runs = post_json(f"{api}/runs/search", search)["runs"]
        by_name = {run["info"]["run_name"]: run for run in reversed(runs)}  # newest first: the newest wins
        assert {"study-flow", "base", "sft-targeted", "fvs-mlp", "fvs-transformer"} <= set(by_name)

        # A training run's loss curve: a metric with one value per logged step.
        fvs = by_name["fvs-mlp"]
        assert "train/loss" in {m["key"] for m in fvs["data"]["metrics"]}
        history = get_json(f"{api}/metrics/get-history", run_id=fvs["info"]["run_id"],
                      metric_key="train/loss")["metrics"]
        assert len(history) > 1 and len({m["step"] for m in history}) == len(history)

        # The study run: its stage timings, the registry decision, and the report as artifacts.
        study = by_name["study-flow"]
        study_metrics = {m["key"]: m["value"] for m in study["data"]["metrics"]}
        assert study_metrics["study_s"] > 0 and any(k.startswith("stage_s/") for k in study_metrics)
        tags = {t["key"]: t["value"] for t in study["data"]["tags"]}
        assert tags["champion.decision"] == smoke_study.result["decision"]
        listed = get_json(f"{api}/artifacts/list", run_id=study["info"]["run_id"])
        assert "dvc.lock" in {f["path"] for f in listed["files"]}
        if (root / "data/report/report.md").is_file():
            report = get_json(f"{api}/artifacts/list", run_id=study["info"]["run_id"], path="report")
            assert "report/report.md" in {f["path"] for f in report["files"]}
            query = urllib.parse.urlencode({"path": "report/report.md", "run_uuid": study["info"]["run_id"]})
            with urllib.request.urlopen(f"{base}/get-artifact?{query}", timeout=30) as response:
                assert response.read() == (root / "data/report/report.md").read_bytes()

        # The registry: the champion alias points at a version of the study's FVS model.
        registry = params.orchestration.registry
        champion = get_json(f"{api}/registered-models/alias", name=registry.model_name, alias=registry.alias)
        fvs_runs = {r["info"]["run_id"] for r in runs
                    if r["info"]["run_name"] in ("fvs-mlp", "fvs-transformer")}
        assert champion["model_version"]["run_id"] in fvs_runs
    finally:
        stop(ui)
    print(f"mlflow ui start + queries: {time.perf_counter() - start:.1f} s")
