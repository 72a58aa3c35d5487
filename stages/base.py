"""DVC stage `base`: the passenger-car pretrained expert -> data/models/base/.

Trains the expert from a seeded initialization on the car corpus (car ego, car camera rig, car
dynamics) for `base.train.steps` updates, selects on the car validation split, and also reports
its validation ADE on truck windows (the targeted corpus's val split) for the Base-vs-SFT
comparison. One MLflow run (model `base`).
"""

from __future__ import annotations

from stages.catalog import BASE, SFT_TARGETED
from stages.common import StageError, params, run
from stages.runs import load_inputs, new_expert, split_windows, train_model
from stages.tracking import Tracker

TRUCK_VAL = SFT_TARGETED.corpus  # Base is also validated on the truck windows SFT is selected on


def main() -> None:
    p = params()
    cfg = p.base
    inputs = load_inputs()
    if cfg.corpus not in inputs.manifest["corpora"]:
        raise StageError(
            f"base.corpus: {cfg.corpus!r} is not a corpus of the split manifest "
            f"({sorted(inputs.manifest['corpora'])})"
        )
    train = split_windows(inputs, cfg.corpus, "train")
    val = split_windows(inputs, cfg.corpus, "val")
    extra = {"truck_val": split_windows(inputs, TRUCK_VAL, "val")} if cfg.corpus != TRUCK_VAL else {}
    expert = new_expert(p.expert, inputs.cache.dim, cfg.train.seed)
    if p.expert.flow_scale == "fitted":  # the flow space of Base and of every model fine-tuned from it
        expert.fit_flow_scale(train.actions, inputs.cache.get(list(train.window_ids)))
    train_model(
        BASE.name,
        stage=BASE.stage,
        params=p,
        train_cfg=cfg.train,
        expert=expert,
        init=f"seed:{cfg.train.seed}",
        train=train,
        val=val,
        inputs=inputs,
        tracker=Tracker(p.profile),
        extra_val=extra,
    )


if __name__ == "__main__":
    run(main)
