"""DVC stage `sft`: Stage I truck SFT of the action expert, backbone frozen (only the expert trains).

  sft-targeted          Base -> targeted corpus (long-tail: accident + construction)
  sft-general           Base -> general truck driving corpus
  sft-general-targeted  sft-general -> targeted corpus

Every run has the same update budget (`sft.train`, which the data-efficiency sweep reuses
unchanged), selects its checkpoint on its training corpus's validation split, and reports the
targeted validation ADE (truck windows) of the selected weights. The frozen backbone's contexts
come from the embed cache, so no backbone weight is touched. One MLflow run per model; each model
writes data/models/<name>/ (truckvla.expert checkpoint + metrics.json).
"""

from __future__ import annotations

from stages.common import params, run
from stages.runs import MODELS, init_from, load_inputs, split_windows, train_model
from stages.tracking import Tracker
from truckvla.training import VAL_METRIC

BASE = MODELS / "base"
TRUCK_VAL = "targeted"
# model name -> (training corpus, initialization)
RUNS = {
    "sft-targeted": ("targeted", "base"),
    "sft-general": ("general", "base"),
    "sft-general-targeted": ("targeted", "sft-general"),
}


def main() -> None:
    p = params()
    cfg = p.sft.train
    inputs = load_inputs()
    tracker = Tracker(p.profile)
    truck_val = split_windows(inputs, TRUCK_VAL, "val")
    summaries = {}
    for name, (corpus, init) in RUNS.items():
        hint = (
            "the base stage (dvc repro base)" if init == "base" else f"{init} (the sft stage trains it first)"
        )
        expert, init_id = init_from(MODELS / init, p.expert, inputs.cache.dim, hint)
        extra = {"truck_val": truck_val} if corpus != TRUCK_VAL else {}
        summaries[name] = train_model(
            name,
            stage="sft",
            params=p,
            train_cfg=cfg,
            expert=expert,
            init=init_id,
            train=split_windows(inputs, corpus, "train"),
            val=split_windows(inputs, corpus, "val"),
            inputs=inputs,
            tracker=tracker,
            extra_val=extra,
        )
    for name, s in summaries.items():
        truck = s.get("truck_val", s["val"])[VAL_METRIC]
        print(f"{name}: truck val {VAL_METRIC} {truck:.3f} m, {s['wall_s']} s")


if __name__ == "__main__":
    run(main)
