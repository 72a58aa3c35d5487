"""DVC stage `eval`: every model on the test corpus with the paper's protocol (truckvla.evaluation).

Methods: every model of stages/lib/catalog.py (CTRV, Base, the SFT experts, both final-action residuals
and both FVS variants), each built from its own checkpoint and sampled with the inference settings
saved in its config.json (sampler steps, FVS alpha); where params.yaml differs from a model's
setting the difference is printed and listed under protocol.params_differ, never applied. Each test
scenario contributes `eval.windows_per_scenario` windows (scenarios with fewer are left out and
listed in metrics.json under protocol.short_scenarios); every seed of `eval.seeds` draws one noise
tensor shared by all methods; K_cand = 1 is candidate 0 of the `eval.candidates` best-of set.

Writes data/eval/:
  metrics.json          {"protocol": {...}, "methods": {method: {"k1": {metric: {"mean", "std"}},
                        "k16": {...}}}} (DVC metrics; std is the sample std over seeds)
  per_window.parquet    one row per (method, seed, window) with every metric
  per_scenario.parquet  one row per (method, seed, scenario): the scenario means
  trajectories.safetensors  candidate 0 (K_cand = 1) trajectory of every method per window: "<method>"
                        for the first seed (the report's qualitative figure) and "<method>@seed<s>" for
                        every seed (the score stage's rollouts); window ids in its metadata
Every model's run carries its test scores (stages.lib.mlflow_scores: `test/k1/ade_6.4s/mean`, ...; CTRV and
the blind
variant get a run of their own); one MLflow run `eval` holds the protocol and these files.
"""

from __future__ import annotations

from stages.lib.common import params, run
from stages.lib.eval import evaluate
from truckvla.device import torch_threads


def main() -> None:
    p = params()
    with torch_threads(1):  # every rollout runs on one thread: the numbers do not depend on the workers
        evaluate(p)


if __name__ == "__main__":
    run(main)

