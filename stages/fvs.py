"""DVC stage `fvs`: Stage II refinement of the frozen Targeted Truck-SFT expert.

Trains four small residual networks on the targeted corpus's train split, every one with the same
data order, noise, optimizer and update budget (`fvs.train`), the expert frozen throughout:

  FVS (MLP, Transformer)      Flow Velocity Steering: a velocity correction at every Euler step
  FAR (MLP, Transformer)      the final-action residual: one bounded correction of the finished action

(the steered models of stages/lib/catalog.py). Within an architecture both have the same
trainable-parameter count (within 2 %, printed). Each is selected on the targeted val split by
seeded-noise ADE@6.4s, the same noise the frozen SFT expert is validated with here, and written to
data/models/<name>/ (model.safetensors + config.json, see truckvla.steering, with the inference
settings it was trained with (alpha, sampler steps), and metrics.json with the SFT baseline, the
loss curve and the timings). One MLflow run per model.

Inputs: the frozen expert's directory (stage sft), plus the windows, splits and context cache every
training stage reads (stages.lib.runs.load_inputs).
"""

from __future__ import annotations

import time

from stages.lib.common import params, run
from stages.lib.fvs import require_sft, train_steering_models
from truckvla.config import FVSConfig
from truckvla.device import torch_threads
from truckvla.loop import VAL_METRIC


def main() -> None:
    p = params()
    cfg: FVSConfig = p.fvs
    require_sft()  # before reading anything else
    start = time.perf_counter()
    with torch_threads(cfg.train.threads):
        summaries = train_steering_models(p, cfg)
    wall = time.perf_counter() - start
    sft_ade = next(iter(summaries.values()))["sft_val"][VAL_METRIC]
    print(f"fvs stage: {wall:.1f} s; val {VAL_METRIC}: sft-targeted {sft_ade:.3f} m, " + ", ".join(
        f"{n} {s['val'][VAL_METRIC]:.3f} m" for n, s in summaries.items()))


if __name__ == "__main__":
    run(main)

