"""The report's Truck-PDMS part, from data/score/metrics.json: Table III, the rank correlation of ADE
with Truck-PDMS, and the paper's claims on Truck-PDMS."""

from __future__ import annotations

import json

from stages.lib import paths
from stages.lib.catalog import model
from stages.lib.common import StageError

SCORE = paths.SCORE
LOGGED = "logged"  # the score stage's name for the logged future (truckvla.scoring.windows)
# (metrics key, column label, higher is better)
TABLE3 = [
    ("nc", "NC", True),
    ("dac", "DAC", True),
    ("ttc", "TTC", True),
    ("ep", "EP", True),
    ("comfort", "C", True),
    ("pdms", "Truck-PDMS", True),
    ("device_strikes", "device strikes", False),
    ("device_clearance_m", "device clearance (m)", True),
    ("offroad_area_m2", "envelope off drivable (m²)", False),
    ("trailer_offroad_area_m2", "trailer off drivable (m²)", False),
    ("max_lat_accel", "peak lateral accel (m/s²)", False),
]


def read_score() -> dict:
    path = SCORE / "metrics.json"
    if not path.is_file():
        raise StageError(f"{path} not found: run the score stage first (dvc repro score)")
    return json.loads(path.read_text())


def _label(method: str) -> str:
    return "Logged expert (reference)" if method == LOGGED else model(method).label


def _cell(stat: dict) -> str:
    if stat["mean"] is None:
        return "—"
    return f"{stat['mean']:.3f}" if stat["std"] is None else f"{stat['mean']:.3f} ± {stat['std']:.3f}"


def table3(score: dict) -> tuple[str, list[list[str]]]:
    """(Markdown, CSV rows): every method's sub-scores and measures, the best model's mean in bold (the
    logged reference row is not ranked), then Truck-PDMS per family."""
    methods = score["methods"]
    families = sorted({f for cells in methods.values() for f in cells["per_family"]})
    models = [m for m in methods if m != LOGGED]
    best = {}
    for key, _, higher in TABLE3:
        values = [v for m in models if (v := methods[m]["all"][key]["mean"]) is not None]
        best[key] = (max if higher else min)(values) if values else None
    header = ["Method", *(label for _, label, _ in TABLE3), *(f"Truck-PDMS {f}" for f in families)]
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    rows = [["method", *(f"{k}_{p}" for k, *_ in TABLE3 for p in ("mean", "std")),
             *(f"pdms_{f}_{p}" for f in families for p in ("mean", "std"))]]
    for method, cells in methods.items():
        texts = []
        for key, _, _ in TABLE3:
            stat = cells["all"][key]
            text = _cell(stat)
            bold = method != LOGGED and stat["mean"] is not None and stat["mean"] == best[key]
            texts.append(f"**{text}**" if bold else text)
        family = cells["per_family"]
        texts += [_cell(family[f]["pdms"]) if f in family else "—" for f in families]
        md.append(f"| {_label(method)} | " + " | ".join(texts) + " |")
        stats = [cells["all"][k] for k, *_ in TABLE3]
        stats += [cells["per_family"].get(f, {}).get("pdms", {"mean": None, "std": None}) for f in families]
        rows.append([method, *("" if v is None else f"{v}" for s in stats for v in (s["mean"], s["std"]))])
    return "\n".join(md) + "\n", rows


def _rho(c: dict) -> str:
    if c["rho"] is None:
        return "— (too few or constant values)"
    return f"{c['rho']:+.3f} [{c['ci95'][0]:+.3f}, {c['ci95'][1]:+.3f}] (n = {c['n']})"


def correlation_markdown(score: dict) -> str:
    c = score["correlation"]
    return (
        "| rank correlation of ADE@6.4s with Truck-PDMS | Spearman rho, 95 % interval |\n|---|---|\n"
        f"| over windows (every method, seed {score['protocol']['seeds'][0]}; interval: resampled scenarios) "
        f"| {_rho(c['spearman_ade_pdms_windows'])} |\n"
        "| over the methods' means (interval: resampled methods) "
        f"| {_rho(c['spearman_ade_pdms_methods'])} |\n"
    )


def claims_markdown(score: dict) -> str:
    md = ["| claim on Truck-PDMS | difference of mean PDMS | 95 % interval | holds | interval excludes 0 |",
          "|---|---|---|---|---|"]
    for r in score["claims"]:
        low, high = r["ci95"]
        md.append(f"| {r['claim']} | {r['difference']:+.3f} | [{low:+.3f}, {high:+.3f}] "
                  f"(windows {r['windows']}, scenarios {r['scenarios']}, seeds {r['seeds']}) "
                  f"| {'yes' if r['holds'] else 'no'} | {'yes' if r['significant'] else 'no'} |")
    return "\n".join(md) + "\n"


def score_markdown(score: dict, table: str) -> str:
    proto, sanity = score["protocol"], score["sanity"]
    unscorable = score["unscorable"]
    skipped = (
        "Not scored (no scene ground truth or an unreadable log): "
        + "; ".join(f"{u['file']} ({u['windows']} windows): {u['reason']}" for u in unscorable)
        + ".\n"
        if unscorable
        else ""
    )
    incomplete = score.get("incomplete", [])  # logs lacking a map or tracks (older metrics have none)
    if incomplete:
        skipped += ("Scored in part, without Truck-PDMS: "
                    + "; ".join(f"{u['file']} ({u['windows']} windows): {', '.join(u['missing'])}"
                                for u in incomplete) + ".\n")
    return f"""## Table III: Truck-PDMS (non-reactive, tractor and trailer footprints)

{proto["definition"]}. {proto["windows_scored"]} test windows; mean over windows, ± sample std over the
seeds {proto["seeds"]} where there are several ({proto["seeds_note"]}). The logged expert, tracked the
same way, scores NC = DAC = 1 on {sanity["logged_nc_dac_rate"]:.1%} of {sanity["logged_windows"]} test
windows. {skipped}

{table}
### Does lower ADE mean a better Truck-PDMS?

{correlation_markdown(score)}
### The paper's claims on Truck-PDMS (paired over windows, interval from resampled scenarios)

{claims_markdown(score)}
![footprints](footprints.png)
"""
