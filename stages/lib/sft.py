"""The work of the `sft` stage (Stage I truck SFT of the action expert, backbone frozen (only the expert
trains)).

Its entry module, stages/sft.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

from stages.lib.catalog import SFT_TARGETED

TRUCK_VAL = SFT_TARGETED.corpus


STAGE = "sft"

