"""The one catalog of the study's models: every fact about a model is written here and only here.

A model has a name, the DVC stage that makes it (None: computed by eval itself, CTRV), its directory
under data/models/, its label and colour in the report, its role (baseline, SFT or steered), what it
is (an expert, an FVS or a final-action residual (FAR) module, or the CTRV rule), the corpus it is
trained on and the model it starts from. Stages, the report and the registry read it; a test checks
that dvc.yaml's outputs are these directories.

  ctrv                  baseline  constant turn rate and velocity (no learning)
  base                  baseline  car-trained expert, seeded initialization, car corpus
  sft-targeted          SFT       Base -> targeted corpus (long-tail: accident + construction)
  sft-general           SFT       Base -> general truck driving corpus
  sft-general-targeted  SFT       sft-general -> targeted corpus
  far-mlp/-transformer  steered   final-action residual on the frozen sft-targeted expert
  fvs-mlp/-transformer  steered   Flow Velocity Steering on the frozen sft-targeted expert
  sft-targeted-blind    ablation  sft-targeted evaluated with its image tokens zeroed (what vision adds)
  sft-targeted-history-only  ablation  Base -> targeted corpus with the image tokens zeroed in training
                                     and evaluation (a model that never sees the cameras)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from stages.lib import paths

MODELS_DIR = paths.MODELS

Role = Literal["baseline", "sft", "steered", "ablation"]
Kind = Literal["ctrv", "expert", "fvs", "far"]


@dataclass(frozen=True)
class Model:
    name: str
    stage: str | None  # the DVC stage that writes its directory; None: eval computes it (CTRV)
    role: Role
    kind: Kind
    label: str  # the report's tables
    short_label: str  # the report's figures
    colour: str  # matplotlib colour in the report's figures
    corpus: str | None = None  # the training corpus (split manifest name)
    init: str | None = None  # the model it starts from (a catalog name); None: seeded init or untrained
    arch: str | None = None  # steering modules: "mlp" or "transformer"
    blind: bool = False  # sees only the history span of its context: the image tokens are zeroed
    weights_of: str | None = None  # an evaluation-only variant of this model's weights (no stage of its own)

    @property
    def directory(self) -> Path | None:
        if self.weights_of is not None:
            return model(self.weights_of).directory
        return None if self.stage is None else MODELS_DIR / self.name

    @property
    def hint(self) -> str:
        """What to run when the model's directory is missing."""
        return f"the {self.stage} stage (dvc repro {self.stage})"


CTRV = Model("ctrv", None, "baseline", "ctrv", "CTRV", "CTRV", "tab:gray")
BASE = Model("base", "base", "baseline", "expert", "Base", "Base", "tab:red", corpus="car")
SFT_TARGETED = Model("sft-targeted", "sft", "sft", "expert", "Targeted Truck-SFT", "Targeted SFT", "tab:blue",
                     corpus="targeted", init="base")
SFT_GENERAL = Model("sft-general", "sft", "sft", "expert", "General Truck-SFT", "General SFT", "tab:orange",
                    corpus="general", init="base")
SFT_GENERAL_TARGETED = Model("sft-general-targeted", "sft", "sft", "expert", "General→Targeted Truck-SFT",
                             "General→Targeted SFT", "tab:purple", corpus="targeted", init="sft-general")
FAR_MLP = Model("far-mlp", "fvs", "steered", "far", "Final-Action Residual (MLP)", "FAR (MLP)", "tab:olive",
                corpus="targeted", init="sft-targeted", arch="mlp")
FAR_TRANSFORMER = Model("far-transformer", "fvs", "steered", "far", "Final-Action Residual (Transformer)",
                        "FAR (Transformer)", "tab:brown", corpus="targeted", init="sft-targeted",
                        arch="transformer")
FVS_MLP = Model("fvs-mlp", "fvs", "steered", "fvs", "FVS (MLP)", "FVS (MLP)", "tab:green",
                corpus="targeted", init="sft-targeted", arch="mlp")
FVS_TRANSFORMER = Model("fvs-transformer", "fvs", "steered", "fvs", "FVS (Transformer)", "FVS (Transformer)",
                        "tab:cyan", corpus="targeted", init="sft-targeted", arch="transformer")
SFT_TARGETED_BLIND = Model("sft-targeted-blind", None, "ablation", "expert",
                           "Targeted Truck-SFT, images zeroed", "Targeted SFT, no images", "tab:pink",
                           corpus="targeted", init="sft-targeted", blind=True, weights_of="sft-targeted")
SFT_HISTORY_ONLY = Model("sft-targeted-history-only", "sft", "ablation", "expert",
                         "Targeted Truck-SFT, history only (trained blind)", "History-only SFT",
                         "darkgoldenrod", corpus="targeted", init="base", blind=True)

# Report order: baselines, SFT, steered, ablations.
CATALOG: tuple[Model, ...] = (CTRV, BASE, SFT_TARGETED, SFT_GENERAL, SFT_GENERAL_TARGETED, FAR_MLP,
                              FAR_TRANSFORMER, FVS_MLP, FVS_TRANSFORMER, SFT_TARGETED_BLIND, SFT_HISTORY_ONLY)
BY_NAME: dict[str, Model] = {m.name: m for m in CATALOG}
STEERED_BASE = SFT_TARGETED  # the frozen expert Stage II refines
EXPERT_DRIVER = "expert"  # the world's own driver as a policy: the closed loop's reference row (not a model)
# the PDM-Closed-style planner without foresight (truckvla/reference_planner.py; closed_loop.reference)
REFERENCE_PLANNER = "pdm-reference"


def model(name: str) -> Model:
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"{name!r} is not a model of stages/lib/catalog.py (known: {sorted(BY_NAME)})"
                       ) from None


def made_by(stage: str) -> tuple[Model, ...]:
    """The models a stage writes, in catalog order."""
    return tuple(m for m in CATALOG if m.stage == stage)


def of_kind(*kinds: Kind) -> tuple[Model, ...]:
    return tuple(m for m in CATALOG if m.kind in kinds)


def trajectory_style(key: str) -> tuple[str, str]:
    """(label, colour) of a model in the figures; "logged" is the logged future."""
    if key == "logged":
        return "logged", "black"
    m = model(key)
    return m.short_label, m.colour
