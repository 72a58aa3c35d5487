"""DVC stage `base`: the passenger-car pretrained expert -> data/models/base/.

Trains the expert from a seeded initialization on the car corpus (car ego, car camera rig, car
dynamics) for `base.train.steps` updates, selects on the car validation split, and also reports
its validation ADE on truck windows (the targeted corpus's val split) for the Base-vs-SFT
comparison. One MLflow run (model `base`).
"""

from __future__ import annotations

from stages.lib.base import TRUCK_VAL
from stages.lib.catalog import BASE
from stages.lib.common import StageError, params, run
from stages.lib.runs import load_inputs, new_expert, split_windows, train_model
from stages.lib.tracking import Tracker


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

