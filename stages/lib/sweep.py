"""The `sweep` stage's work (its entry module, stages/sweep.py, holds only main).

DVC stage `sweep` (a matrix): one data-efficiency member per (source, budget, draw).

  python -m stages.sweep SOURCE BUDGET DRAW

trains SFT from Base on draw DRAW of the BUDGET-scenario subset of SOURCE's train split (the split
manifest's budgets), with the profile's common update budget `sft.train` unchanged and selection on
SOURCE's val split, then scores the selected weights on the test corpus with the eval protocol's
windows and seeds at K_cand = 1. Writes data/sweep/SOURCE-BUDGET-DRAW/ (model + metrics.json with the
training summary and "test": {metric: {"mean", "std"}}). One MLflow run per member, nested under the
sweep's parent run (explicit parent id, created once by whichever member comes first).

dvc.yaml builds the matrix from the base split.sources and split.budgets; a profile may sweep a subset
of those budgets, and a member outside the active profile only records that it was skipped. Members
are independent: `make study` and the Prefect study flow run them side by side, one torch thread each.
"""

from __future__ import annotations

from stages.lib import paths
from stages.lib.common import StageError
from truckvla.config import Params

OUT = paths.SWEEP


def member_name(source: str, budget: int, draw: int) -> str:
    return f"{source}-{budget}-{draw}"


def skip_reason(p: Params, source: str, budget: int, draw: int) -> str | None:
    """Why this member is not part of the active profile's sweep, or None if it is."""
    if source not in p.split.sources:
        raise StageError(f"sweep source {source!r} is not in split.sources {list(p.split.sources)}")
    if budget not in p.split.budgets:
        return f"budget {budget} is not in split.budgets {list(p.split.budgets)} of profile {p.profile}"
    if not 0 <= draw < p.split.draws:
        return f"draw {draw} is outside split.draws = {p.split.draws} of profile {p.profile}"
    return None

