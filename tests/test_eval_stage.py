"""The eval, sweep and report stages on the smoke profile's real models: their outputs and MLflow runs in
the session's smoke study (tests/conftest.py), and the stages run in-process in copies of it: every
metrics cell, the balanced test set, the sweep members' MLflow nesting, and a report whose numbers
follow metrics.json."""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
import sys

import pyarrow.parquet as pq
import pytest
import yaml
from mlflow.tracking import MlflowClient
from pipeline_helpers import SMOKE_EXPERIMENT, study_runs, study_store

import stages.eval
import stages.fvs
import stages.lib.eval
import stages.lib.report
import stages.lib.runs
import stages.report
import stages.score
from pipeline.dvc import log_path
from stages.lib.catalog import model
from stages.lib.common import StageError
from stages.lib.mlflow_scores import EVAL_ONLY_STAGE, metrics_on_test
from truckvla.config import load_params
from truckvla.device import torch_threads
from truckvla.metrics import ORACLE_METRIC_KEYS, WINDOW_METRIC_KEYS, ci95

EXPERIMENT = "test-eval-stage"  # the runs of this file's own stage calls
PARTS = ("data/raw", "data/windows", "data/splits", "data/cache", "data/models", "params.yaml")


def copy_workspace(src, dst, skip=()):
    for part in PARTS:
        if (src / part).is_dir():
            shutil.copytree(src / part, dst / part, ignore=shutil.ignore_patterns(*skip))
        else:
            shutil.copy(src / part, dst / part)


def set_params(root, **sections):
    raw = yaml.safe_load((root / "params.yaml").read_text())
    for section, values in sections.items():
        raw["profiles"]["smoke"].setdefault(section, {}).update(values)
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))


def run_stage(root, monkeypatch, mlflow_store, main, argv=("stage",)):
    monkeypatch.chdir(root)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_store)
    monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", EXPERIMENT)
    monkeypatch.setattr(sys, "argv", list(argv))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        main()
    return out.getvalue()


@pytest.fixture(scope="module")
def study(smoke_workspace):
    """The smoke study: its eval, its 24 sweep members (those of budgets 100 and 200 and of draw 2 skipped:
    not in the smoke profile) its score and its report, with the flow's log of each stage."""
    root = smoke_workspace
    log_dir = load_params(root / "params.yaml").orchestration.log_dir
    logs = {stage: log_path(root, log_dir, stage).read_text() for stage in ("eval", "score", "report")}
    return root, logs


def test_metrics_json_holds_every_method_metric_and_k_cand_cell_with_finite_values(study):
    root, _ = study
    metrics = json.loads((root / "data/eval/metrics.json").read_text())
    assert set(metrics["methods"]) == set(stages.lib.eval.METHODS)
    for method, cells in metrics["methods"].items():
        assert set(cells["k1"]) == set(WINDOW_METRIC_KEYS) and set(cells["k16"]) == set(ORACLE_METRIC_KEYS)
        for key, stat in {**cells["k1"], **cells["k16"]}.items():
            assert math.isfinite(stat["mean"]) and math.isfinite(stat["std"]) and stat["std"] >= 0, (
                method,
                key,
            )
        if method != "ctrv":
            assert cells["k1"]["ade@6.4s"]["std"] > 0  # the seeds really change the noise
        # the oracle best-of-16 cannot be worse than its own candidate 0
        assert cells["k16"]["min_ade@6.4s"]["mean"] <= cells["k1"]["ade@6.4s"]["mean"] + 1e-9
    proto = metrics["protocol"]
    assert proto["short_scenarios"] == {} and proto["windows"] == proto["test_scenarios"] * 3


def test_per_window_and_per_scenario_tables_cover_every_method_seed_and_window(study):
    root, _ = study
    metrics = json.loads((root / "data/eval/metrics.json").read_text())
    proto, n_methods = metrics["protocol"], len(stages.lib.eval.METHODS)
    windows = pq.read_table(root / "data/eval/per_window.parquet")
    assert windows.num_rows == n_methods * len(proto["seeds"]) * proto["windows"]
    scenarios = pq.read_table(root / "data/eval/per_scenario.parquet")
    assert scenarios.num_rows == n_methods * len(proto["seeds"]) * proto["test_scenarios"]
    assert set(WINDOW_METRIC_KEYS) <= set(windows.column_names)


def test_the_score_stage_simulates_every_eval_seed_of_every_method(study):
    """eval saves each seed's K_cand = 1 trajectories; the score stage scores all of them, in the smoke
    test scenes (real logs of the smoke study), and the report renders them as Table III."""
    root, _ = study
    proto = json.loads((root / "data/eval/metrics.json").read_text())["protocol"]
    score = json.loads((root / "data/score/metrics.json").read_text())
    assert score["protocol"]["seeds"] == proto["seeds"] and not score["unscorable"]
    assert score["protocol"]["windows_scored"] == proto["windows"]
    assert set(score["methods"]) == {"logged", *stages.lib.eval.METHODS}
    for method in stages.lib.eval.METHODS:
        assert score["methods"][method]["all"]["pdms"]["seeds"] == len(proto["seeds"]), method
    rows = pq.read_table(root / "data/score/per_window.parquet").num_rows
    logged = score["sanity"]["logged_windows"]
    assert rows == proto["windows"] * len(stages.lib.eval.METHODS) * len(proto["seeds"]) + logged
    report = (root / "data/report/report.md").read_text()
    assert "## Table III: Truck-PDMS" in report and (root / "data/report/footprints.png").is_file()


def test_a_short_test_scenario_is_reported_and_left_out(study, tmp_path, monkeypatch, mlflow_store):
    root, _ = study
    copy_workspace(root, tmp_path)
    table = pq.read_table(tmp_path / "data/windows/windows.parquet")
    ids = table.column("window_id").to_pylist()
    victim = next(i for i in ids if i.startswith("test-"))
    scenario = victim.rpartition("@")[0]
    keep = [i != victim for i in ids]
    pq.write_table(table.filter(keep), tmp_path / "data/windows/windows.parquet")
    out = run_stage(tmp_path, monkeypatch, mlflow_store, stages.eval.main)
    proto = json.loads((tmp_path / "data/eval/metrics.json").read_text())["protocol"]
    assert proto["short_scenarios"] == {scenario: 2}
    assert f"test scenario {scenario} has 2 windows" in out
    assert (
        proto["test_scenarios"]
        == json.loads((root / "data/eval/metrics.json").read_text())["protocol"]["test_scenarios"] - 1
    )


def test_each_model_run_carries_its_test_scores_and_a_rerun_on_one_worker_updates_them_alike(
        smoke_study, tmp_path, monkeypatch):
    """The study's eval logged every method's test scores on that model's own run (CTRV and the blind
    variant on eval-only runs); eval re-run in a copy of the study, on the copy's store and on one
    worker process instead of the study's two, gives the same numbers and updates those same runs
    instead of making new ones."""
    root = smoke_study.copy(tmp_path / "repo")
    client = MlflowClient(tracking_uri=study_store(root))
    experiment = client.get_experiment_by_name(SMOKE_EXPERIMENT).experiment_id
    methods = json.loads((root / "data/eval/metrics.json").read_text())["methods"]
    trained = {m: json.loads((root / model(m).directory / "metrics.json").read_text())["mlflow_run_id"]
               for m in methods if model(m).stage is not None}
    data_hash = client.get_run(trained["base"]).data.tags["data.hash"]

    def model_runs() -> dict[str, str]:
        eval_only = client.search_runs(
            [experiment], f"tags.stage = '{EVAL_ONLY_STAGE}' and tags.`data.hash` = '{data_hash}'")
        assert sorted(r.data.tags["model"] for r in eval_only) == ["ctrv", "sft-targeted-blind"]
        return {**trained, **{r.data.tags["model"]: r.info.run_id for r in eval_only}}

    def history(runs) -> dict[str, list[float]]:
        return {m: [x.value for x in client.get_metric_history(r, "test/k1/ade_6.4s/mean")]
                for m, r in runs.items()}

    before = model_runs()
    assert set(before) == set(methods)
    first = history(before)
    for name, run_id in before.items():
        logged = client.get_run(run_id).data.metrics
        assert logged == {**logged, **metrics_on_test(methods[name])}, name
    monkeypatch.chdir(root)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", study_store(root))
    monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", SMOKE_EXPERIMENT)
    monkeypatch.setattr(sys, "argv", ["eval"])
    set_params(root, eval={"workers": 1})
    stages.eval.main()
    # The worker count does not change the numbers.
    assert json.loads((root / "data/eval/metrics.json").read_text())["methods"] == methods
    assert model_runs() == before  # no new run: the same runs, updated
    for name, values in history(before).items():
        assert values[:-1] == first[name] and len(values) == len(first[name]) + 1, name
    for name, run_id in before.items():
        logged = client.get_run(run_id).data.metrics
        assert logged == {**logged, **metrics_on_test(methods[name])}, name


@pytest.mark.parametrize(
    ("missing", "stage"),
    [("fvs-mlp", "dvc repro fvs"), ("sft-general", "dvc repro sft"), ("efficientnet_lite0-*", "repro embed")],
)
def test_a_missing_model_or_cache_names_the_stage(study, tmp_path, monkeypatch, mlflow_store, missing, stage):
    copy_workspace(study[0], tmp_path, skip=(missing,))
    with pytest.raises(StageError, match=stage):
        run_stage(tmp_path, monkeypatch, mlflow_store, stages.eval.main)


def test_sweep_members_are_mlflow_runs_nested_under_one_parent(study):
    root, _ = study
    p = load_params(root / "params.yaml")
    runs, _ = study_runs(root, "sweep")
    parents, client = study_runs(root, "sweep-parent")
    trained = len(p.split.sources) * len(p.split.budgets) * p.split.draws
    assert len(parents) == 1 and len(runs) == trained == 8  # 2 sources x 2 budgets x 2 draws
    assert {r.data.tags["mlflow.parentRunId"] for r in runs} == {parents[0].info.run_id}
    for r in runs:
        assert "test/k1/ade_6.4s/mean" in r.data.metrics and r.data.tags["sweep.budget"] in ("2", "10")
    # the report puts the data-sweep figure and table on the sweep's parent run
    artifacts = {a.path for a in client.list_artifacts(parents[0].info.run_id, "report")}
    assert {"report/data_sweep.png", "report/data_sweep.csv", "report/data_sweep.md"} <= artifacts
    skipped = json.loads((root / "data/sweep/general-100-1/metrics.json").read_text())
    assert (
        "not in split.budgets" in skipped["skipped"]
        and not (root / "data/sweep/general-100-1/model.safetensors").exists()
    )
    draw = json.loads((root / "data/sweep/targeted-2-2/metrics.json").read_text())["skipped"]
    assert f"draw 2 is outside split.draws = {p.split.draws} of profile smoke" == draw


def test_a_sweep_member_scores_the_same_test_windows_and_noise_as_eval(study):
    """Budget 10 is the whole smoke targeted train split: same data, budget and seed as sft-targeted,
    so its K_cand = 1 test score equals the eval stage's for that model."""
    root, _ = study
    member = json.loads((root / "data/sweep/targeted-10-0/metrics.json").read_text())
    metrics = json.loads((root / "data/eval/metrics.json").read_text())
    manifest = json.loads((root / "data/splits/manifest.json").read_text())
    assert sorted(member["scenarios"]) == sorted(manifest["corpora"]["targeted"]["train"])
    assert math.isclose(
        member["test"]["ade@6.4s"]["mean"],
        metrics["methods"]["sft-targeted"]["k1"]["ade@6.4s"]["mean"],
        rel_tol=1e-6,
    )


def test_the_claims_table_is_computed_from_metrics_json(study, tmp_path, monkeypatch, mlflow_store):
    root, _ = study
    p = load_params(root / "params.yaml")
    metrics = json.loads((root / "data/eval/metrics.json").read_text())
    curves = stages.lib.report.sweep_curves(stages.lib.report.read_sweep(root / "data/sweep"))
    sizes = {"targeted": 10, "general": 10}
    rows = pq.read_table(root / "data/eval/per_scenario.parquet").to_pylist()
    per_seed = stages.lib.report.seed_values(rows, ("ade@6.4s", "fde@6.4s", "min_ade@6.4s"))
    draws = stages.lib.report.sweep_draws(stages.lib.report.read_sweep(root / "data/sweep"))

    def claims(m):
        rows = stages.lib.report.claims(m, curves, sizes, p.report.paper, per_seed, draws)
        return {r["claim"]: r for r in rows}

    before = claims(metrics)
    sft = metrics["methods"]["sft-targeted"]["k1"]["ade@6.4s"]["mean"]
    metrics["methods"]["fvs-transformer"]["k1"]["ade@6.4s"]["mean"] = sft * 1.25  # FVS made worse
    after = claims(metrics)
    key = "FVS (Transformer) vs Targeted SFT: ADE@6.4s reduction (%)"
    assert after[key]["this_run"] == -25.0 and after[key]["agrees"] is False
    assert before[key]["this_run"] != after[key]["this_run"]
    # the interval is over the per-seed reductions of per_scenario.parquet, recomputed by hand here
    fvs, ref = per_seed["fvs-transformer"]["ade@6.4s"], per_seed["sft-targeted"]["ade@6.4s"]
    assert len(fvs) == len(p.eval.seeds) == before[key]["replicates"]
    low, high = ci95([100 * (b - a) / b for a, b in zip(fvs, ref, strict=True)])[1:]
    assert before[key]["ci95"] == [round(low, 2), round(high, 2)] and low < high
    unchanged = "Targeted SFT vs Base: ADE@6.4s reduction (%)"
    assert before[unchanged] == after[unchanged]

    # and end to end: the stage's report.md follows an edited metrics.json
    copy_workspace(root, tmp_path)
    shutil.copytree(root / "data/eval", tmp_path / "data/eval")
    shutil.copytree(root / "data/sweep", tmp_path / "data/sweep")
    shutil.copytree(root / "data/score", tmp_path / "data/score")
    shutil.copytree(root / "data/closed_loop", tmp_path / "data/closed_loop")
    (tmp_path / "data/eval/metrics.json").write_text(json.dumps(metrics))
    run_stage(tmp_path, monkeypatch, mlflow_store, stages.report.main)
    report = (tmp_path / "data/report/report.md").read_text()
    line = next(x for x in report.splitlines() if x.startswith(f"| {key} | 13.9 | -25.00 | ["))
    assert "| no |" in line
    assert f"| {key} | 13.9 | -25.00 |" not in (root / "data/report/report.md").read_text()


def test_tables_bold_the_lowest_mean_per_column(study):
    root, _ = study
    metrics = json.loads((root / "data/eval/metrics.json").read_text())
    md, rows = stages.lib.report.table(metrics, stages.lib.report.TABLE1)
    ade = {m: c["k1"]["ade@6.4s"]["mean"] for m, c in metrics["methods"].items()}
    best = min(ade, key=ade.get)
    line = next(x for x in md.splitlines() if x.startswith(f"| {model(best).label} |"))
    assert line.split(" | ")[3].startswith("**")
    body = [x.split(" | ") for x in md.splitlines()[2:]]
    for c, (group, key, _) in enumerate(stages.lib.report.TABLE1, start=1):
        oracle = group == "oracle"
        means = {
            m: v["k16" if oracle else "k1"][key]["mean"]
            for m, v in metrics["methods"].items()
            if not (oracle and v.get("deterministic"))
        }
        lowest = {model(m).label for m, v in means.items() if v == min(means.values())}
        bold = {row[0].strip("| ") for row in body if row[c].strip(" |").startswith("**")}
        assert bold == lowest, key  # ties are all bold
    assert len(rows) == 1 + len(metrics["methods"])
    ctrv = next(x for x in md.splitlines() if x.startswith("| CTRV |"))
    assert ctrv.count("—") == 4  # deterministic: no oracle columns, as in the paper


def test_a_model_is_evaluated_with_its_own_alpha_and_the_report_says_params_differ(
    study, tmp_path, monkeypatch, mlflow_store
):
    """FVS trained with alpha 0.5 (the fvs stage, for real) is evaluated with 0.5 while params say 1.0;
    metrics.json, the console and report.md say so, and the rollouts are alpha 0.5's, not 1.0's."""
    import torch

    from truckvla.evaluation import ExpertMethods, candidate_noise
    from truckvla.steering import load_steering

    root, _ = study
    copy_workspace(root, tmp_path)
    shutil.copytree(root / "data/sweep", tmp_path / "data/sweep")
    set_params(tmp_path, fvs={"alpha": 0.5})
    run_stage(tmp_path, monkeypatch, mlflow_store, stages.fvs.main)
    set_params(tmp_path, fvs={"alpha": 1.0}, eval={"workers": 1})
    out = run_stage(tmp_path, monkeypatch, mlflow_store, stages.eval.main)
    run_stage(tmp_path, monkeypatch, mlflow_store, stages.score.main)
    # the study's closed loop (of the alpha-1.0 models): the report needs it, this test reads none of it
    shutil.copytree(root / "data/closed_loop", tmp_path / "data/closed_loop")
    run_stage(tmp_path, monkeypatch, mlflow_store, stages.report.main)
    proto = json.loads((tmp_path / "data/eval/metrics.json").read_text())["protocol"]
    steps = load_params(tmp_path / "params.yaml").expert.sample_steps
    for name in ("fvs-mlp", "fvs-transformer"):
        assert proto["inference"][name] == {"alpha": 0.5, "sample_steps": steps}
        note = next(d for d in proto["params_differ"] if d["model"] == name)
        assert (note["setting"], note["checkpoint"], note["params"]) == ("alpha", 0.5, 1.0)
        assert f"note: {note['note']}" in out
    assert {d["model"] for d in proto["params_differ"]} == {"fvs-mlp", "fvs-transformer"}
    report = (tmp_path / "data/report/report.md").read_text()
    assert f"| FVS (MLP) | {steps} | 0.5 |" in report
    assert "params differ:** fvs-mlp is evaluated with its own alpha 0.5 (params fvs.alpha is 1" in report
    # the eval trajectories are the alpha-0.5 rollouts of the checkpoint, not alpha 1.0's (told apart on
    # a model whose selected weights are past step 0: an untrained FVS corrects nothing at any alpha)
    from safetensors.torch import load_file

    trained = [n for n in ("fvs-mlp", "fvs-transformer")
               if json.loads((tmp_path / "data/models" / n / "metrics.json").read_text())["best_step"] > 0]
    assert trained, "no FVS model trained with alpha 0.5 was selected past step 0"
    monkeypatch.chdir(tmp_path)
    inputs = stages.lib.runs.load_inputs()
    test, _ = stages.lib.eval.test_windows(load_params(tmp_path / "params.yaml"), inputs)
    sft, _ = stages.lib.runs.load_trained_expert(tmp_path / "data/models/sft-targeted", inputs.cache.dim,
                                                 "sft")
    noise = candidate_noise(len(test), 16, 0)  # eval's seed 0; its trajectories file is candidate 0
    written = load_file(str(tmp_path / "data/eval/trajectories.safetensors"))
    for name in trained:
        fvs, _ = load_steering(tmp_path / "data/models" / name)
        with torch_threads(1):
            half, one = (ExpertMethods(sft, steered={name: fvs}, alphas={name: a}).predict(
                test, inputs.cache, noise)[name][:, 0] for a in (0.5, 1.0))
        assert torch.allclose(written[name], half, atol=1e-5), name
        assert float((written[name] - one).abs().max()) > 1e-4, name
        assert torch.equal(written[f"{name}@seed0"], written[name])  # the score stage's rollouts of seed 0


def test_the_report_is_logged_to_the_study_run(study):
    root, logs = study
    (run,), client = study_runs(root, "report")
    names = {a.path for a in client.list_artifacts(run.info.run_id, "report")}
    assert {"report/report.md", "report/table1.md", "report/data_sweep.png"} <= names
    assert "report: data/report/report.md" in logs["report"]
