"""The work of the `score` stage (Truck-PDMS (truckvla.scoring) of every evaluated rollout in its logged test
scene).

Its entry module, stages/score.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

import json
import math
import resource
from collections import defaultdict

import numpy as np
from safetensors.numpy import load_file

from stages.lib import paths
from stages.lib.catalog import BASE, CATALOG, FAR_MLP, FAR_TRANSFORMER, FVS_MLP, FVS_TRANSFORMER, SFT_TARGETED
from stages.lib.common import StageError
from truckvla.scoring.planning_score import MEASURES, SUBSCORES
from truckvla.scoring.summary import method_summary, paired_difference, rank_correlation
from truckvla.scoring.windows import LOGGED

OUT = paths.SCORE


WINDOWS = paths.WINDOWS


EVAL = paths.EVAL


TEST_CORPUS = "test"


ADE = "ade@6.4s"


KEYS = (*SUBSCORES, *MEASURES)


FIGURE_METHODS = (BASE, SFT_TARGETED, FVS_TRANSFORMER)


# (claim, method, reference): "method scores a higher Truck-PDMS than reference" (the paper's claims)
CLAIMS = [
    ("Targeted SFT > Base", SFT_TARGETED, BASE),
    ("FVS (Transformer) > Targeted SFT", FVS_TRANSFORMER, SFT_TARGETED),
    ("FVS (MLP) > Targeted SFT", FVS_MLP, SFT_TARGETED),
    ("FVS > final-action residual, Transformer", FVS_TRANSFORMER, FAR_TRANSFORMER),
    ("FVS > final-action residual, MLP", FVS_MLP, FAR_MLP),
]


def read_plans(seeds: list[int]) -> tuple[dict[tuple[str, int], np.ndarray], list[str], list[int], str]:
    """{(method, seed): [W, 64, 3]}, the window ids, the seeds found and a note on them."""
    path = EVAL / "trajectories.safetensors"
    if not path.is_file():
        raise StageError(f"{path} is missing: run the eval stage (dvc repro eval)")
    with open(path, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    window_ids = json.loads(header.get("__metadata__", {}).get("window_ids", "null") or "null")
    if not window_ids:
        raise StageError(f"{path} has no window_ids metadata: re-run the eval stage")
    tensors = load_file(str(path))
    names = {m.name for m in CATALOG}
    plans = {}
    for key, value in tensors.items():
        method, _, seed = key.partition("@seed")
        if method not in names:
            raise StageError(f"{path}: key {key!r} names no model of stages/lib/catalog.py")
        if seed:
            plans[(method, int(seed))] = value
    if plans:
        note = "every eval seed's K_cand = 1 trajectory"
    else:  # eval's examples: seed 0, candidate 0 of every method
        plans = {(k, seeds[0]): v for k, v in tensors.items()}
        note = (f"{path} holds only the first eval seed's trajectories (seed {seeds[0]}), so the std over "
                "seeds is undefined; an eval stage that saves every seed's (keys '<model>@seed<s>') fills it")
    found = sorted({s for _, s in plans})
    return plans, window_ids, found, note


def summarize(rows, unscorable, seeds, seeds_note, n_test_windows, wall) -> dict:
    by_method: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_method[r["method"]].append(r)
    order = [LOGGED] + [m.name for m in CATALOG if m.name in by_method]
    logged = by_method.get(LOGGED, [])
    scored_windows = {r["window_id"] for r in rows if r["method"] != LOGGED}
    learned = [r for r in rows if r["method"] != LOGGED and r["seed"] == seeds[0] and math.isfinite(r[ADE])
               and math.isfinite(r["pdms"])]  # a log without a map or tracks has no Truck-PDMS
    correlation = {
        "spearman_ade_pdms_windows": rank_correlation([r[ADE] for r in learned], [r["pdms"] for r in learned],
                                                      [r["scenario_id"] for r in learned]),
        "spearman_ade_pdms_methods": _method_level(by_method, seeds[0]),
        "what": f"Spearman rank correlation of ADE@6.4s with Truck-PDMS: over every (method, window) of seed "
                f"{seeds[0]} (CTRV and every model), 95 % interval from resampling scenarios; and over the "
                "methods' means. Lower ADE is better, higher Truck-PDMS is: agreement is a negative rho",
    }
    return {
        "protocol": {
            "windows_scored": len(scored_windows),
            "logged_windows_scored": len(logged),
            "test_windows": n_test_windows,
            "seeds": seeds,
            "seeds_note": seeds_note,
            "definition": "Truck-PDMS = NC x DAC x (5 TTC + 5 EP + 2 C) / 12 on the tractor and trailer "
                          "footprints (truckvla/scoring/planning_score.py)",
        },
        "sanity": {
            "logged_nc_dac_rate": float(np.mean([r["nc"] == 1.0 and r["dac"] == 1.0 for r in logged]))
            if logged else math.nan,
            "logged_windows": len(logged),
        },
        "methods": {m: method_summary(by_method[m], KEYS) for m in order if m in by_method},
        "correlation": correlation,
        "claims": _claims(by_method, seeds),
        "unscorable": unscorable,
        "wall_s": round(wall, 1),
        "windows_per_s": round(len(logged) / wall, 2) if wall > 0 else None,
        "rollouts_per_s": round(len(rows) / wall, 1) if wall > 0 else None,
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def _method_level(by_method, seed) -> dict:
    names = [m.name for m in CATALOG if m.name in by_method]
    ade = [np.nanmean([r[ADE] for r in by_method[n] if r["seed"] == seed]) for n in names]
    pdms = [np.nanmean([r["pdms"] for r in by_method[n] if r["seed"] == seed]) for n in names]
    out = rank_correlation(ade, pdms, names)  # resampling methods: each is its own cluster
    return {**out, "methods": names}


def _claims(by_method, seeds) -> list[dict]:
    out = []
    for claim, new, ref in CLAIMS:
        if new.name not in by_method or ref.name not in by_method:
            continue
        a = {(r["seed"], r["window_id"]): r for r in by_method[new.name]}
        b = {(r["seed"], r["window_id"]): r for r in by_method[ref.name]}
        common = sorted((k for k in set(a) & set(b) if math.isfinite(a[k]["pdms"] + b[k]["pdms"])), key=str)
        diff = paired_difference([a[k]["pdms"] for k in common], [b[k]["pdms"] for k in common],
                                 [a[k]["scenario_id"] for k in common])
        out.append({"claim": claim, "method": new.name, "reference": ref.name, **diff,
                    "holds": diff["difference"] > 0,
                    "significant": diff["ci95"][0] > 0 or diff["ci95"][1] < 0,
                    "seeds": len({k[0] for k in common})})
    return out

