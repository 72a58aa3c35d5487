"""The study's trained models as the test stages run them (eval, closed_loop): each built from its own
checkpoint with the inference settings saved in its config.json, never today's params."""

from __future__ import annotations

from stages.lib.catalog import STEERED_BASE, of_kind
from stages.lib.common import StageError
from stages.lib.runs import load_trained_expert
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
            module, config = load_steering(m.directory, stage_hint=m.hint)
        except CheckpointError as e:
            raise StageError(str(e)) from None
        if "inference" not in config:
            raise StageError(f"{m.directory}/config.json has no 'inference' settings (written before they "
                             f"were saved with each model): re-run {m.hint}")
        settings[m.name] = config["inference"]
        steering[m.name] = (module, settings[m.name])
    groups = [ExpertMethods(experts[m.name], plain=m.name, blind=m.blind)
              for m in EXPERTS if m != STEERED_BASE]
    try:
        groups.append(ExpertMethods.from_checkpoints(
            experts[STEERED_BASE.name], settings[STEERED_BASE.name]["sample_steps"], steering,
            plain=STEERED_BASE.name, where=f"{STEERED_BASE.directory.parent}/"))
    except CheckpointError as e:
        raise StageError(f"{e}: re-run {STEERING[0].hint}") from None
    return groups, settings
