"""The `base` stage's work (its entry module, stages/base.py, holds only main).

DVC stage `base`: the passenger-car pretrained expert -> data/models/base/.

Trains the expert from a seeded initialization on the car corpus (car ego, car camera rig, car
dynamics) for `base.train.steps` updates, selects on the car validation split, and also reports
its validation ADE on truck windows (the targeted corpus's val split) for the Base-vs-SFT
comparison. One MLflow run (model `base`).
"""

from __future__ import annotations

from stages.lib.catalog import SFT_TARGETED

TRUCK_VAL = SFT_TARGETED.corpus  # Base is also validated on the truck windows SFT is selected on

