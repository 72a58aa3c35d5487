"""The `sft` stage's work (its entry module, stages/sft.py, holds only main).

DVC stage `sft`: Stage I truck SFT of the action expert, backbone frozen (only the expert trains).

trains the SFT models of stages/lib/catalog.py (Targeted, General and General->Targeted Truck-SFT: each
model's training corpus and initialization are written there), in catalog order.

Every run has the same update budget (`sft.train`, which the data-efficiency sweep reuses
unchanged), selects its checkpoint on its training corpus's validation split, and reports the
targeted validation ADE (truck windows) of the selected weights. The frozen backbone's contexts
come from the embed cache, so no backbone weight is touched. One MLflow run per model; each model
writes data/models/<name>/ (truckvla.expert checkpoint + metrics.json).
"""

from __future__ import annotations

from stages.lib.catalog import SFT_TARGETED

TRUCK_VAL = SFT_TARGETED.corpus


STAGE = "sft"

