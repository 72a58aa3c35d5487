"""The work of the `sweep` stage (one data-efficiency member per (source, budget, draw)).

Its entry module, stages/sweep.py, holds main and says what the stage reads and writes.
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

