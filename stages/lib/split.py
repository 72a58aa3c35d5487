"""The `split` stage's work (its entry module, stages/split.py, holds only main).

DVC stage `split`: scenario-disjoint train/val per training corpus, the held-out test corpus, and
the budget subsets of the data-efficiency sweep -> data/splits/manifest.json."""

from __future__ import annotations

from stages.lib import paths

WINDOWS = paths.WINDOWS


OUT = paths.SPLITS

