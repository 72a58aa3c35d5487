"""The MLflow model registry of the study's FVS policy and its `champion` alias.

No choice here sees test data. The study registers the FVS variant (the catalog's FVS models) with the
lower *validation* ADE@6.4s recorded with each model by the fvs stage (`data/models/<variant>/
metrics.json` "val": the seeded-noise validation every model is selected on) as a new version of
`orchestration.registry.model_name`; the alias moves to it only when that validation figure is lower
than the champion's. The test ADE@6.4s of `data/eval/metrics.json` is logged beside it, for
information only. The version's source is the variant's policy as an MLflow Model (pipeline/policy.py,
logged on the variant's run as `policy`), so `mlflow.pyfunc.load_model("models:/<name>@<alias>")` drives.
Validation figures are compared across versions as recorded: a retraining that changed the validation
split changes what they measure (the version tags name both figures).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

from stages.lib import paths
from stages.lib.catalog import of_kind
from truckvla.config import RegistryConfig

FVS_VARIANTS = tuple(m.name for m in of_kind("fvs"))
DECIDING_METRIC = "val/ade@6.4s"  # the figure that picks the variant and decides promotion
INFO_METRIC = "test/ade@6.4s"  # logged for information, never compared


@dataclass(frozen=True)
class Candidate:
    variant: str  # the FVS model chosen, on validation
    val_ade: float  # its validation ADE@6.4s in metres (lower is better): the deciding figure
    run_id: str  # the MLflow run that trained it (its checkpoint is the run's `model` artifact)
    val_scores: dict[str, float]  # every variant's validation ADE@6.4s
    test_scores: dict[str, float]  # every variant's test ADE@6.4s where eval has run (information only)

    @property
    def test_ade(self) -> float | None:
        return self.test_scores.get(self.variant)


@dataclass(frozen=True)
class Decision:
    model: str
    version: str  # the version just registered
    candidate: Candidate
    champion_version: str | None  # the champion before this decision (None: there was none)
    champion_val_ade: float | None
    promoted: bool  # the alias now points at `version`

    def message(self) -> str:
        test = self.candidate.test_ade
        info = f"; test {test:.4f} m, for information" if test is not None else ""
        new = (f"{self.model} v{self.version} ({self.candidate.variant}, {DECIDING_METRIC} "
               f"{self.candidate.val_ade:.4f} m{info})")
        if self.champion_version is None:
            return f"champion: {new} is the first version: alias set"
        old = f"v{self.champion_version} ({DECIDING_METRIC} {self.champion_val_ade:.4f} m)"
        verdict = "beats" if self.promoted else "does not beat"
        action = "alias moved" if self.promoted else "alias kept"
        return f"champion: {new} {verdict} {old}: {action}"


def _read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise FileNotFoundError(f"{path}: {what} unreadable ({e}): run the fvs stage (dvc repro fvs)"
                                ) from None


def study_candidate(root: str | Path) -> Candidate:
    """The FVS variant of the study in `root` with the lower validation ADE@6.4s (ties: catalog order)."""
    root = Path(root)
    val_scores, run_ids = {}, {}
    for variant in FVS_VARIANTS:
        path = root / paths.MODELS / variant / "metrics.json"
        if not path.is_file():
            continue
        metrics = _read_json(path, "model metrics")
        try:
            val_scores[variant] = float(metrics["val"]["ade@6.4s"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}: no val.ade@6.4s (the validation figure the fvs stage records): "
                             "re-run the fvs stage (dvc repro fvs)") from None
        run_ids[variant] = metrics.get("mlflow_run_id")
    if not val_scores:
        raise FileNotFoundError(f"no FVS model under {root / 'data/models'}: run the fvs stage first")
    best = min(val_scores, key=val_scores.__getitem__)
    if not run_ids[best]:
        raise ValueError(f"{root / 'data/models' / best / 'metrics.json'} has no mlflow_run_id")
    test_scores = {}
    eval_file = root / paths.EVAL_METRICS
    if eval_file.is_file():
        methods = json.loads(eval_file.read_text())["methods"]
        test_scores = {v: float(methods[v]["k1"]["ade@6.4s"]["mean"]) for v in val_scores if v in methods}
    return Candidate(variant=best, val_ade=val_scores[best], run_id=run_ids[best], val_scores=val_scores,
                     test_scores=test_scores)


def register(client, cfg: RegistryConfig, candidate: Candidate, source: str,
             tags: dict[str, str] | None = None) -> Decision:
    """Register `source` (the candidate's MLflow Model: publish logs it) as a new version and move the
    alias if its validation ADE beats the champion's."""
    from mlflow.exceptions import MlflowException

    name = cfg.model_name
    try:
        client.get_registered_model(name)
    except MlflowException:
        client.create_registered_model(name, description="The study's FVS policy (Targeted SFT + FVS)")
    version_tags = {"variant": candidate.variant, "decided_on": DECIDING_METRIC,
                    "val_ade_6.4s": f"{candidate.val_ade:.6f}",
                    **{f"val_ade_6.4s.{v}": f"{s:.6f}" for v, s in candidate.val_scores.items()},
                    **{f"test_ade_6.4s.{v}": f"{s:.6f}" for v, s in candidate.test_scores.items()},
                    **(tags or {})}
    if candidate.test_ade is not None:
        version_tags["test_ade_6.4s"] = f"{candidate.test_ade:.6f}"
    version = client.create_model_version(name, source, run_id=candidate.run_id, tags=version_tags).version
    try:
        champion = client.get_model_version_by_alias(name, cfg.alias)
    except MlflowException:
        champion = None
    if champion is None:
        decision = Decision(name, str(version), candidate, None, None, promoted=True)
    else:
        if "val_ade_6.4s" not in champion.tags:
            raise ValueError(f"registered model {name} v{champion.version} (alias {cfg.alias}) has no "
                             "val_ade_6.4s tag: it was registered on another metric; move the alias to a "
                             "version registered on validation or delete it")
        champion_ade = float(champion.tags["val_ade_6.4s"])
        decision = Decision(name, str(version), candidate, str(champion.version), champion_ade,
                            promoted=candidate.val_ade < champion_ade)
    if decision.promoted:
        client.set_registered_model_alias(name, cfg.alias, version)
    client.set_model_version_tag(name, version, "champion.decision", decision.message())
    return decision


def publish(root: str | Path, client, cfg: RegistryConfig, candidate: Candidate,
            tags: dict[str, str] | None = None) -> Decision:
    """Log the candidate's policy as an MLflow Model on its run (pipeline/policy.py) and register it."""
    from pipeline.policy import log_policy_model

    source = log_policy_model(client, candidate.run_id, root, candidate.variant)
    return register(client, cfg, candidate, source, tags)


def main(argv: list[str] | None = None) -> int:
    """`python -m pipeline.registry [--root DIR]`: register the study's FVS policy after `dvc repro` (the
    study flow does this itself)."""
    import argparse

    from stages.lib.tracking import Tracker, git_commit, tracking_uri
    from truckvla.config import load_params

    parser = argparse.ArgumentParser(prog="python -m pipeline.registry", description=main.__doc__)
    parser.add_argument("--root", default=".", help="the study's repository (default: the current directory)")
    root = Path(parser.parse_args(argv).root).resolve()
    params = load_params(root / "params.yaml")
    try:
        candidate = study_candidate(root)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    tracker = Tracker(params.profile, uri=tracking_uri(root))
    decision = publish(root, tracker.client, params.orchestration.registry, candidate,
                       tags={"profile": params.profile, **git_commit(root)})
    print(decision.message())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
