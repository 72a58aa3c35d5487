"""The study's trained models as the test stages run them (eval, closed_loop): each built from its own
checkpoint with the inference settings saved in its config.json, never today's params."""

from __future__ import annotations

from stages.catalog import STEERED_BASE, of_kind
from stages.common import StageError
from stages.runs import load_trained_expert
from truckvla.evaluation import ExpertMethods
from truckvla.expert import CheckpointError
from truckvla.steering import load_steering

EXPERTS = of_kind("expert")
STEERING = of_kind("far", "fvs")


def load_methods(context_dim: int) -> tuple[list[ExpertMethods], dict[str, dict]]:
    """Every learned method grouped by the frozen expert whose rollout it uses, each built from its own
    checkpoint with the inference settings saved in its config.json; and those settings per model.
    StageError naming the stage that makes a missing, unfit or inconsistent model."""
    experts, settings = {}, {}
    for m in EXPERTS:
        experts[m.name], settings[m.name] = load_trained_expert(m.directory, context_dim, m.hint)
    steering = {}
    for m in STEERING:
        try:
            steering[m.name], config = load_steering(m.directory, stage_hint=m.hint)
        except CheckpointError as e:
            raise StageError(str(e)) from None
        if "inference" not in config:
            raise StageError(f"{m.directory}/config.json has no 'inference' settings (written before they "
                             f"were saved with each model): re-run {m.hint}")
        settings[m.name] = config["inference"]
        base = settings[m.init]["sample_steps"]
        if settings[m.name]["sample_steps"] != base:
            raise StageError(f"{m.directory} was trained on {settings[m.name]['sample_steps']} sampler "
                             f"steps of {m.init}, whose checkpoint samples {base}: re-run {m.hint}")
    groups = [ExpertMethods(experts[m.name], plain=m.name, blind=m.blind)
              for m in EXPERTS if m != STEERED_BASE]
    groups.append(
        ExpertMethods(
            experts[STEERED_BASE.name],
            plain=STEERED_BASE.name,
            residuals={m.name: steering[m.name] for m in STEERING if m.kind == "far"},
            steered={m.name: steering[m.name] for m in STEERING if m.kind == "fvs"},
            alphas={m.name: settings[m.name]["alpha"] for m in STEERING if m.kind == "fvs"},
        )
    )
    return groups, settings
