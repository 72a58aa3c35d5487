"""DVC stage `report`: the paper's tables, the data-sweep figure and the claims, from eval and sweep.

Writes data/report/:
  table1.md/.csv    K_cand = 1 ADE@1/3/6.4s, FDE@6.4s and the oracle best-of-16 minADE/minFDE
  table2.md/.csv    lateral and longitudinal ADE@6.4s, final heading error
  table3.md/.csv    Truck-PDMS and its sub-scores (data/score), with the ADE-vs-PDMS rank correlation
                    and the paper's claims on Truck-PDMS in report.md
  footprints.png    the score stage's simulated tractor and trailer footprints over a few test scenes
  table4.md/.csv    closed-loop Truck-PDMS and events per method (data/closed_loop), the expert first
  table4_family.md/.csv  the same per scenario family
  closed_loop.json  the rank agreement of open-loop ADE, non-reactive and closed-loop Truck-PDMS, each
                    method's worst closed-loop drive, the stated comparisons' paired Truck-PDMS
                    differences with 95 % intervals, and what ended each method's failed drives
  closed_loop.png   each method's worst closed-loop drive, drawn from its MCAP log
  data_sweep.png    test ADE@6.4s vs training scenarios (targeted, general; +-1 std over draws)
  data_sweep.md/.csv  its table (both also logged on the sweep's parent MLflow run)
  qualitative.png   front camera frame and bird's-eye trajectories of a few test windows
  consistency.json  per-scenario wins (SFT vs Base, FVS vs SFT) and mean reduction per family
  claims.json       the paper-vs-this-run claims
  provenance.json   the git commit, profile and params hash the report was made at
  report.md         all of it in one page
Every number comes from data/eval/metrics.json, data/eval/per_scenario.parquet,
data/sweep/*/metrics.json, data/score/metrics.json and per_window.parquet, and data/closed_loop; none
is typed by hand (the paper's are params
`report.paper`). The report is logged to the MLflow run `study`.
"""

from __future__ import annotations

import json
import shutil

import pyarrow.parquet as pq

from stages.lib.catalog import REFERENCE_PLANNER
from stages.lib.common import params, run, write_json
from stages.lib.report import (
    ADE,
    EVAL,
    FDE,
    MANIFEST,
    MIN_ADE,
    OUT,
    TABLE1,
    TABLE2,
    claims,
    params_hash,
    read_eval,
    read_sweep,
    report_markdown,
    scenario_consistency,
    seed_values,
    sweep_curves,
    sweep_draws,
    sweep_table,
    table,
    write_table,
)
from stages.lib.report_closed_loop import (
    agreement,
    closed_loop_figure,
    closed_loop_markdown,
    comparisons,
    failure_causes,
    read_closed_loop,
    table4,
    table4_family,
    unavoidable_drives,
    worst_drives,
    worst_record,
)
from stages.lib.report_figures import write_figures
from stages.lib.report_score import SCORE, read_score, score_markdown, table3
from stages.lib.tracking import TrackedRun, Tracker, git_commit


def main() -> None:
    p = params()
    metrics = read_eval()
    score = read_score()
    closed_metrics, closed_rows = read_closed_loop()
    members = read_sweep()
    manifest = json.loads(MANIFEST.read_text())
    corpus_sizes = {c: len(manifest["corpora"][c]["train"]) for c in ("targeted", "general")}
    OUT.mkdir(parents=True, exist_ok=True)
    t1, t2 = table(metrics, TABLE1), table(metrics, TABLE2)
    write_table("table1", *t1)
    write_table("table2", *t2)
    t3 = table3(score)
    write_table("table3", *t3)
    shutil.copyfile(SCORE / "footprints.png", OUT / "footprints.png")
    curves = sweep_curves(members)
    write_table("data_sweep", *sweep_table(curves))
    per_scenario = pq.read_table(EVAL / "per_scenario.parquet").to_pylist()
    per_seed = seed_values(per_scenario, (ADE, FDE, MIN_ADE))
    claim_rows = claims(metrics, curves, corpus_sizes, p.report.paper, per_seed, sweep_draws(members))
    write_json(OUT / "claims.json", {"claims": claim_rows})
    cons = scenario_consistency(EVAL / "per_scenario.parquet")
    write_json(OUT / "consistency.json", cons)
    write_figures(OUT, metrics, curves, corpus_sizes, p.report.qualitative_windows)
    t4, t4_family = table4(closed_metrics), table4_family(closed_metrics)
    write_table("table4", *t4)
    write_table("table4_family", *t4_family)
    score_windows = pq.read_table(SCORE / "per_window.parquet",
                                  columns=["method", "seed", "scenario_id", "pdms"]).to_pylist()
    agreed = agreement(closed_metrics, closed_rows, score_windows, per_scenario)
    worst = worst_drives(closed_rows)
    compared, causes = comparisons(closed_rows), failure_causes(closed_rows)
    # drives no driver without foresight could save: only when the reference planner drove
    unavoidable = (unavoidable_drives(closed_rows) if REFERENCE_PLANNER in closed_metrics["methods"]
                   else None)
    write_json(OUT / "closed_loop.json", {"agreement": agreed, "worst_drives": worst_record(worst),
                                          "comparisons": compared, "failure_causes": causes,
                                          "unavoidable_at_take_over": unavoidable})
    closed_loop_figure(worst, OUT / "closed_loop.png")
    (OUT / "report.md").write_text(
        report_markdown(p.profile, metrics, t1[0], t2[0], claim_rows, cons, curves)
        + score_markdown(score, t3[0])
        + closed_loop_markdown(closed_metrics, t4[0], t4_family[0], agreed, compared, causes, unavoidable)
    )
    write_json(OUT / "provenance.json", {"profile": p.profile, "params_hash": params_hash(p), **git_commit()})
    tracker = Tracker(p.profile)
    with tracker.start_run(
        "study", params={"stage": "report", "profile": p.profile}, tags={"stage": "report", **git_commit()}
    ) as tracked:
        tracked.log_metrics({f"claim/{i}": r["this_run"] for i, r in enumerate(claim_rows)}, 0)
        tracked.log_artifacts(OUT, "report")
    from mlflow.exceptions import MlflowException

    for parent in sorted({m["parent_run_id"] for m in members}):  # the sweep's figure on the sweep's run
        try:
            tracker.client.get_run(parent)
        except MlflowException:
            print(f"note: the sweep's parent run {parent} is not in {tracker.uri}: its figure is only here")
            continue
        for name in ("data_sweep.png", "data_sweep.md", "data_sweep.csv"):
            TrackedRun(tracker.client, parent).log_artifacts(OUT / name, "report")
    print(f"report: {OUT / 'report.md'}")


if __name__ == "__main__":
    run(main)

