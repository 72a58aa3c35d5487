"""Aggregates of per-window Truck-PDMS rows: per method (mean +- std over seeds, per family), the rank
correlation of ADE with Truck-PDMS, and paired method differences with a 95 % interval.

Intervals resample scenarios (a cluster bootstrap: a scenario's windows share its scene and are not
independent), paired: both methods are scored on the same resampled scenarios."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.stats import spearmanr

from truckvla.metrics import mean_std

BOOTSTRAP = 2000  # resamples
BOOTSTRAP_SEED = 0


def _clean(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def method_summary(rows: Sequence[dict], keys: Sequence[str]) -> dict:
    """{"all": {key: {"mean", "std", "seeds"}}, "per_family": {family: {...}}} of one method's rows:
    each seed's mean over its windows (NaN entries, e.g. no device in sight, skipped), then the mean and
    the sample std of those over seeds (std None for one seed)."""

    def cells(subset):
        out = {}
        for k in keys:
            per_seed = {}
            for r in subset:
                if r[k] is not None and math.isfinite(r[k]):
                    per_seed.setdefault(r["seed"], []).append(r[k])
            values = [float(np.mean(v)) for _, v in sorted(per_seed.items(), key=lambda kv: str(kv[0]))]
            mean, std = mean_std(values) if values else (math.nan, math.nan)
            out[k] = {"mean": _clean(mean), "std": _clean(std), "seeds": len(values)}
        return out

    families = sorted({r["family"] for r in rows})
    per_family = {f: cells([r for r in rows if r["family"] == f]) for f in families}
    return {"all": cells(rows), "per_family": per_family}


def _scenario_resamples(scenarios: Sequence[str], n: int = BOOTSTRAP):
    names = sorted(set(scenarios))
    index = {s: i for i, s in enumerate(names)}
    ids = np.array([index[s] for s in scenarios])
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    members = [np.flatnonzero(ids == i) for i in range(len(names))]
    for _ in range(n):
        yield np.concatenate([members[i] for i in rng.integers(len(names), size=len(names))])


def rank_correlation(x: Sequence[float], y: Sequence[float], scenarios: Sequence[str]) -> dict:
    """Spearman's rho of x and y over windows (ties share their mean rank), with a 95 % interval from
    resampling scenarios."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return {"rho": None, "ci95": [None, None], "n": int(len(x))}
    rho = float(spearmanr(x, y).statistic)
    boot = []
    for idx in _scenario_resamples(scenarios):
        if np.ptp(x[idx]) > 0 and np.ptp(y[idx]) > 0:
            boot.append(spearmanr(x[idx], y[idx]).statistic)
    low, high = np.percentile(boot, [2.5, 97.5])
    return {"rho": rho, "ci95": [float(low), float(high)], "n": int(len(x)),
            "scenarios": len(set(scenarios))}


def paired_difference(a: Sequence[float], b: Sequence[float], scenarios: Sequence[str]) -> dict:
    """mean(a - b) over paired windows and its 95 % scenario-bootstrap interval."""
    d = np.asarray(a, float) - np.asarray(b, float)
    boot = [d[idx].mean() for idx in _scenario_resamples(scenarios)]
    low, high = np.percentile(boot, [2.5, 97.5])
    return {"difference": float(d.mean()), "ci95": [float(low), float(high)], "windows": int(len(d)),
            "scenarios": len(set(scenarios))}
