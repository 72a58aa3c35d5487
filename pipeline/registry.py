"""The MLflow model registry of the study's FVS policy and its `champion` alias.

The study registers its better FVS variant (fvs-mlp or fvs-transformer) as a new version of
`orchestration.registry.model_name`, scored on the test ADE@6.4s of `data/eval/metrics.json`. The alias
moves to the new version only when its score is lower than the champion's. Until the eval stage has
run, a version is scored on its validation ADE@6.4s (the model's metrics.json) instead; scores are
only compared on the same metric, except that a test-scored version replaces a val-scored champion.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from truckvla.config import RegistryConfig

FVS_VARIANTS = ("fvs-mlp", "fvs-transformer")
TEST_METRIC = "test/ade@6.4s"
VAL_METRIC = "val/ade@6.4s"


@dataclass(frozen=True)
class Candidate:
    variant: str  # fvs-mlp or fvs-transformer
    metric: str  # TEST_METRIC or VAL_METRIC
    ade: float  # ADE@6.4s in metres (lower is better)
    run_id: str  # the MLflow run that trained it (its checkpoint is the run's `model` artifact)
    scores: dict[str, float]  # every variant's ADE@6.4s on `metric`


@dataclass(frozen=True)
class Decision:
    model: str
    version: str  # the version just registered
    candidate: Candidate
    champion_version: str | None  # the champion before this decision (None: there was none)
    champion_ade: float | None
    champion_metric: str | None
    promoted: bool  # the alias now points at `version`

    def message(self) -> str:
        new = f"{self.model} v{self.version} ({self.candidate.variant}, {self.candidate.metric} " \
              f"{self.candidate.ade:.4f} m)"
        if self.champion_version is None:
            return f"champion: {new} is the first version: alias set"
        old = f"v{self.champion_version} ({self.champion_metric} {self.champion_ade:.4f} m)"
        verdict = "beats" if self.promoted else "does not beat"
        action = "alias moved" if self.promoted else "alias kept"
        return f"champion: {new} {verdict} {old}: {action}"


def study_candidate(root: str | Path) -> Candidate:
    """The better FVS variant of the study in `root`, on the test ADE@6.4s (eval) or else on val."""
    root = Path(root)
    run_ids = {}
    for variant in FVS_VARIANTS:
        metrics_file = root / "data/models" / variant / "metrics.json"
        if metrics_file.is_file():
            run_ids[variant] = json.loads(metrics_file.read_text()).get("mlflow_run_id")
    if not run_ids:
        raise FileNotFoundError(f"no FVS model under {root / 'data/models'}: run the fvs stage first")
    eval_file = root / "data/eval/metrics.json"
    if eval_file.is_file():
        methods = json.loads(eval_file.read_text())["methods"]
        metric = TEST_METRIC
        scores = {v: float(methods[v]["k1"]["ade@6.4s"]["mean"]) for v in run_ids if v in methods}
    else:
        metric = VAL_METRIC
        scores = {}
        for v in run_ids:
            metrics = json.loads((root / "data/models" / v / "metrics.json").read_text())
            scores[v] = float(metrics["val"]["ade@6.4s"])
    best = min(scores, key=scores.__getitem__)
    if not run_ids[best]:
        raise ValueError(f"{root / 'data/models' / best / 'metrics.json'} has no mlflow_run_id")
    return Candidate(variant=best, metric=metric, ade=scores[best], run_id=run_ids[best], scores=scores)


def _beats(candidate: Candidate, champion_metric: str, champion_ade: float) -> bool:
    if candidate.metric == champion_metric:
        return candidate.ade < champion_ade
    return candidate.metric == TEST_METRIC  # a test score supersedes a validation-only champion


def register(client, cfg: RegistryConfig, candidate: Candidate,
             tags: dict[str, str] | None = None) -> Decision:
    """Register `candidate` as a new version and move the alias if it beats the champion."""
    from mlflow.exceptions import MlflowException

    name = cfg.model_name
    try:
        client.get_registered_model(name)
    except MlflowException:
        client.create_registered_model(name, description="The study's FVS policy (Targeted SFT + FVS)")
    source = f"{client.get_run(candidate.run_id).info.artifact_uri}/model"
    version_tags = {"variant": candidate.variant, "metric": candidate.metric,
                    "ade_6.4s": f"{candidate.ade:.6f}",
                    **{f"ade_6.4s.{v}": f"{s:.6f}" for v, s in candidate.scores.items()}, **(tags or {})}
    version = client.create_model_version(name, source, run_id=candidate.run_id, tags=version_tags).version
    try:
        champion = client.get_model_version_by_alias(name, cfg.alias)
    except MlflowException:
        champion = None
    if champion is None:
        decision = Decision(name, str(version), candidate, None, None, None, promoted=True)
    else:
        champion_ade, champion_metric = float(champion.tags["ade_6.4s"]), champion.tags["metric"]
        decision = Decision(name, str(version), candidate, str(champion.version), champion_ade,
                            champion_metric, promoted=_beats(candidate, champion_metric, champion_ade))
    if decision.promoted:
        client.set_registered_model_alias(name, cfg.alias, version)
    client.set_model_version_tag(name, version, "champion.decision", decision.message())
    return decision
