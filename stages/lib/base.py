"""The work of the `base` stage (the passenger-car pretrained expert -> data/models/base/).

Its entry module, stages/base.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

from stages.lib.catalog import SFT_TARGETED

TRUCK_VAL = SFT_TARGETED.corpus  # Base is also validated on the truck windows SFT is selected on

