"""The work of the `split` stage (scenario-disjoint train/val per training corpus, the held-out test corpus,
and the budget subsets of the data-efficiency sweep -> data/splits/manifest.json).

Its entry module, stages/split.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

from stages.lib import paths

WINDOWS = paths.WINDOWS


OUT = paths.SPLITS

