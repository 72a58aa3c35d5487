"""DVC stage `sft`: Stage I truck SFT of the action expert, backbone frozen (only the expert trains).

trains the SFT models of stages/lib/catalog.py (Targeted, General and General->Targeted Truck-SFT: each
model's training corpus and initialization are written there), in catalog order.

Every run has the same update budget (`sft.train`, which the data-efficiency sweep reuses
unchanged), selects its checkpoint on its training corpus's validation split, and reports the
targeted validation ADE (truck windows) of the selected weights. The frozen backbone's contexts
come from the embed cache, so no backbone weight is touched. One MLflow run per model; each model
writes data/models/<name>/ (truckvla.expert checkpoint + metrics.json).
"""

from __future__ import annotations

from dataclasses import replace

from stages.lib.catalog import made_by, model
from stages.lib.common import params, run
from stages.lib.runs import init_from, load_inputs, split_windows, train_model
from stages.lib.sft import STAGE, TRUCK_VAL
from stages.lib.tracking import Tracker
from truckvla.contexts import WithoutImages
from truckvla.loop import VAL_METRIC
from truckvla.timebase import N_HISTORY


def main() -> None:
    p = params()
    cfg = p.sft.train
    inputs = load_inputs()
    tracker = Tracker(p.profile)
    truck_val = split_windows(inputs, TRUCK_VAL, "val")
    summaries = {}
    for m in made_by(STAGE):  # catalog order: a model's init comes before it
        init = model(m.init)
        hint = init.hint if init.stage != STAGE else f"{init.name} (the sft stage trains it first)"
        expert, init_id = init_from(init.directory, p.expert, inputs.cache.dim, hint)
        corpus, name = m.corpus, m.name
        extra = {"truck_val": truck_val} if corpus != TRUCK_VAL else {}
        # A blind model trains and validates on contexts whose image tokens are zeroed.
        seen = replace(inputs, cache=WithoutImages(inputs.cache, N_HISTORY)) if m.blind else inputs
        summaries[name] = train_model(
            name,
            stage=STAGE,
            params=p,
            train_cfg=cfg,
            expert=expert,
            init=init_id,
            train=split_windows(inputs, corpus, "train"),
            val=split_windows(inputs, corpus, "val"),
            inputs=seen,
            tracker=tracker,
            extra_val=extra,
        )
    for name, s in summaries.items():
        truck = s.get("truck_val", s["val"])[VAL_METRIC]
        print(f"{name}: truck val {VAL_METRIC} {truck:.3f} m, {s['wall_s']} s")


if __name__ == "__main__":
    run(main)

