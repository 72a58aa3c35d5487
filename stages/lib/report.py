"""The work of the `report` stage (the paper's tables, the data-sweep figure and the claims, from eval and
sweep).

Its entry module, stages/report.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
from pathlib import Path

import pyarrow.parquet as pq

from stages.lib import paths
from stages.lib.catalog import (
    BASE,
    FAR_MLP,
    FAR_TRANSFORMER,
    FVS_MLP,
    FVS_TRANSFORMER,
    SFT_GENERAL,
    SFT_HISTORY_ONLY,
    SFT_TARGETED,
    SFT_TARGETED_BLIND,
    model,
)
from stages.lib.common import StageError
from truckvla.config import PaperClaims
from truckvla.evaluation import consistency
from truckvla.metrics import ci95

OUT = paths.REPORT


EVAL = paths.EVAL


SWEEP = paths.SWEEP


MANIFEST = paths.MANIFEST


TABLE1 = [
    ("k1", "ade@1s", "ADE@1s"),
    ("k1", "ade@3s", "ADE@3s"),
    ("k1", "ade@6.4s", "ADE@6.4s"),
    ("k1", "fde@6.4s", "FDE@6.4s"),
    ("oracle", "min_ade@1s", "minADE@1s"),
    ("oracle", "min_ade@3s", "minADE@3s"),
    ("oracle", "min_ade@6.4s", "minADE@6.4s"),
    ("oracle", "min_fde@6.4s", "minFDE@6.4s"),
]


TABLE2 = [
    ("k1", "lat_ade@6.4s", "Lateral ADE@6.4s (m)"),
    ("k1", "lon_ade@6.4s", "Longitudinal ADE@6.4s (m)"),
    ("k1", "heading_err_deg", "Heading error (deg)"),
]


ADE, FDE, MIN_ADE = "ade@6.4s", "fde@6.4s", "min_ade@6.4s"


def read_eval() -> dict:
    path = EVAL / "metrics.json"
    if not path.is_file():
        raise StageError(f"{path} not found: run the eval stage first (dvc repro eval)")
    return json.loads(path.read_text())


def read_sweep(root: Path = SWEEP) -> list[dict]:
    """The sweep members that trained (skipped ones only say why)."""
    files = sorted(root.glob("*/metrics.json"))
    if not files:
        raise StageError(f"no {root}/*/metrics.json: run the sweep stage first (dvc repro sweep)")
    members = [json.loads(f.read_text()) for f in files]
    return [m for m in members if "skipped" not in m]


def sweep_curves(members: list[dict]) -> dict[str, list[tuple[int, float, float, int]]]:
    """{source: [(budget, mean over draws, sample std over draws, draws)]} of test ADE@6.4s."""
    by: dict[tuple[str, int], list[float]] = {}
    for m in members:
        by.setdefault((m["source"], m["budget"]), []).append(m["test"][ADE]["mean"])
    curves: dict[str, list] = {}
    for (source, budget), values in sorted(by.items()):
        mean = sum(values) / len(values)
        std = (
            math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
            if len(values) > 1
            else math.nan
        )
        curves.setdefault(source, []).append((budget, mean, std, len(values)))
    return curves


def sweep_table(curves: dict) -> tuple[str, list[list]]:
    """(Markdown, CSV rows) of the data-sweep curves: data_sweep.md/.csv, the report's sweep table."""
    md = ["| source | budget (scenarios) | test ADE@6.4s, mean over draws | std over draws | draws |",
          "|---|---|---|---|---|"]
    rows = [["source", "budget", "ade@6.4s_mean", "ade@6.4s_std", "draws"]]
    for source, points in curves.items():
        md += [f"| {source} | {b} | {m:.4f} | {s:.4f} | {n} |" for b, m, s, n in points]
        rows += [[source, b, m, s, n] for b, m, s, n in points]
    return "\n".join(md) + "\n", rows


def sweep_draws(members: list[dict]) -> dict[str, dict[int, list[float]]]:
    """{source: {budget: [test ADE@6.4s of each draw, in draw order]}}."""
    out: dict[str, dict[int, list[float]]] = {}
    for m in sorted(members, key=lambda m: (m["source"], m["budget"], m["draw"])):
        out.setdefault(m["source"], {}).setdefault(m["budget"], []).append(m["test"][ADE]["mean"])
    return out


def _cell(stat: dict | None, deterministic: bool) -> str:
    if stat is None:
        return "—"
    return f"{stat['mean']:.4f}" if deterministic else f"{stat['mean']:.4f} ± {stat['std']:.4f}"


def table(metrics: dict, columns: list[tuple[str, str, str]]) -> tuple[str, list[list[str]]]:
    """(Markdown with the lowest mean per column in bold, CSV rows) for the methods of metrics.json.
    CTRV is deterministic: one value, and no oracle column (as in the paper)."""
    oracle = f"k{metrics['protocol']['candidates']}"
    methods = metrics["methods"]
    stats = {}
    for method, cells in methods.items():
        det = bool(cells.get("deterministic"))
        stats[method] = [
            None if (group == "oracle" and det) else cells["k1" if group == "k1" else oracle][key]
            for group, key, _ in columns
        ]
    best = [
        min((s[i]["mean"] for s in stats.values() if s[i] is not None), default=None)
        for i in range(len(columns))
    ]
    header = ["Method", *(label for *_, label in columns)]
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    rows = [["method", *(f"{key}_{part}" for _, key, _ in columns for part in ("mean", "std"))]]
    for method, row in stats.items():
        det = bool(methods[method].get("deterministic"))
        cells = []
        for i, stat in enumerate(row):
            text = _cell(stat, det)
            cells.append(f"**{text}**" if stat is not None and stat["mean"] == best[i] else text)
        md.append(f"| {model(method).label} | " + " | ".join(cells) + " |")
        rows.append(
            [
                method,
                *(
                    f"{v}"
                    for stat in row
                    for v in ((stat["mean"], stat["std"]) if stat is not None else ("", ""))
                ),
            ]
        )
    return "\n".join(md) + "\n", rows


def write_table(name: str, md: str, rows: list[list[str]]) -> None:
    (OUT / f"{name}.md").write_text(md)
    with (OUT / f"{name}.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)


def reduction(new: float, reference: float) -> float:
    """% by which `new` lowers `reference` (negative: it is higher)."""
    return 100.0 * (reference - new) / reference


# (claim, PaperClaims field or None, method, reference method, metric): "method lowers reference's metric"
PAIR_CLAIMS = [
    ("Targeted SFT vs Base: ADE@6.4s reduction (%)", "sft_vs_base_ade_pct", SFT_TARGETED, BASE, ADE),
    ("Targeted SFT vs Base: FDE@6.4s reduction (%)", "sft_vs_base_fde_pct", SFT_TARGETED, BASE, FDE),
    ("FVS (Transformer) vs Targeted SFT: ADE@6.4s reduction (%)", "fvs_vs_sft_ade_pct", FVS_TRANSFORMER,
     SFT_TARGETED, ADE),
    ("FVS (Transformer) vs Targeted SFT: FDE@6.4s reduction (%)", "fvs_vs_sft_fde_pct", FVS_TRANSFORMER,
     SFT_TARGETED, FDE),
    ("FVS (Transformer) vs Targeted SFT: minADE@6.4s (best of K) reduction (%)", "fvs_vs_sft_min_ade_pct",
     FVS_TRANSFORMER, SFT_TARGETED, MIN_ADE),
    ("FVS (MLP) vs Targeted SFT: ADE@6.4s reduction (%)", None, FVS_MLP, SFT_TARGETED, ADE),
    ("FVS (MLP) vs Targeted SFT: minADE@6.4s (best of K) reduction (%)", None, FVS_MLP, SFT_TARGETED,
     MIN_ADE),
    ("FVS vs final-action residual, MLP: ADE@6.4s reduction (%)", "fvs_vs_far_mlp_ade_pct", FVS_MLP,
     FAR_MLP, ADE),
    ("FVS vs final-action residual, Transformer: ADE@6.4s reduction (%)", "fvs_vs_far_transformer_ade_pct",
     FVS_TRANSFORMER, FAR_TRANSFORMER, ADE),
    ("Vision: Targeted SFT vs the same model with its image tokens zeroed: ADE@6.4s reduction (%)", None,
     SFT_TARGETED, SFT_TARGETED_BLIND, ADE),
    ("Vision: Targeted SFT vs a history-only Targeted SFT (trained blind): ADE@6.4s reduction (%)", None,
     SFT_TARGETED, SFT_HISTORY_ONLY, ADE),
]


# (compared model, reference model) of the per-scenario consistency table
CONSISTENCY_PAIRS = [(SFT_TARGETED, BASE), (FVS_MLP, SFT_TARGETED), (FVS_TRANSFORMER, SFT_TARGETED)]


def seed_values(per_scenario: list[dict], metrics: tuple[str, ...]) -> dict[str, dict[str, list[float]]]:
    """{method: {metric: [scenario-equal mean of each seed, in seed order]}} from per_scenario rows."""
    sums: dict[tuple[str, int, str], list[float]] = {}
    for r in per_scenario:
        for k in metrics:
            sums.setdefault((r["method"], r["seed"], k), []).append(r[k])
    out: dict[str, dict[str, list[float]]] = {}
    for (method, _seed, k), values in sorted(sums.items()):
        out.setdefault(method, {}).setdefault(k, []).append(sum(values) / len(values))
    return out


def claims(metrics: dict, curves: dict, corpus_sizes: dict[str, int], paper: PaperClaims,
           per_seed: dict[str, dict[str, list[float]]],
           draws: dict[str, dict[int, list[float]]]) -> list[dict]:
    """The paper's headline claims, each with this run's value (the reduction of the seed means), its 95 %
    interval (over the per-seed reductions; the sweep's over draws) and whether its direction agrees."""
    oracle = f"k{metrics['protocol']['candidates']}"
    means = {m: {k: v["mean"] for k, v in (*cells["k1"].items(), *cells[oracle].items())}
             for m, cells in metrics["methods"].items()}

    def row(claim: str, paper_value: float | str, value: float, replicates: list[float], note: str = "",
            agrees: bool | None = None):
        value = round(value, 2)  # a tie at the shown precision is not an improvement
        _, low, high = ci95(replicates)
        return {
            "claim": claim,
            "paper": paper_value,
            "this_run": value,
            "ci95": [round(low, 2), round(high, 2)],
            "replicates": len(replicates),
            "agrees": bool(value > 0) if agrees is None else agrees,
            "note": note,
        }

    out = [
        row(claim, getattr(paper, ref_key) if ref_key else "—",
            reduction(means[new.name][metric], means[ref.name][metric]),
            [reduction(a, b)
             for a, b in zip(per_seed[new.name][metric], per_seed[ref.name][metric], strict=True)])
        for claim, ref_key, new, ref, metric in PAIR_CLAIMS
    ]
    targeted = {b: m for b, m, *_ in curves.get("targeted", [])}
    general = {b: m for b, m, *_ in curves.get("general", [])}
    matched = sorted(set(targeted) & set(general))
    if matched:
        per_budget = {b: reduction(targeted[b], general[b]) for b in matched}
        paired = [reduction(t, g) for b in matched
                  for t, g in zip(draws["targeted"][b], draws["general"][b], strict=False)]
        low, high = paper.targeted_vs_general_pct
        out.append(
            row(
                "Targeted vs general supervision at matched budgets: ADE@6.4s reduction (%, mean)",
                f"{low:g}–{high:g}",
                sum(per_budget.values()) / len(per_budget),
                paired,
                note="per budget: " + ", ".join(f"{b} scenarios {v:+.1f} %" for b, v in per_budget.items())
                + "; interval over draws (draw i of each source paired)",
                agrees=all(v > 0 for v in per_budget.values()),
            )
        )
    ratio = corpus_sizes["general"] / corpus_sizes["targeted"]
    out.append(
        row(
            "Targeted SFT vs General SFT on a larger general corpus: ADE@6.4s reduction (%)",
            paper.targeted_vs_large_general_pct,
            reduction(means[SFT_TARGETED.name][ADE], means[SFT_GENERAL.name][ADE]),
            [reduction(a, b)
             for a, b in zip(per_seed[SFT_TARGETED.name][ADE], per_seed[SFT_GENERAL.name][ADE], strict=True)],
            note=f"the general corpus is {ratio:.1f}x the targeted one here "
            f"(paper: {paper.general_corpus_ratio:g}x)",
        )
    )
    return out


def claims_markdown(rows: list[dict]) -> str:
    md = ["| claim | paper | this run | 95 % interval | direction agrees | note |",
          "|---|---|---|---|---|---|"]
    for r in rows:
        low, high = r["ci95"]
        interval = "—" if math.isnan(low) else f"[{low:+.2f}, {high:+.2f}] (n = {r['replicates']})"
        md.append(
            f"| {r['claim']} | {r['paper']} | {r['this_run']:+.2f} | {interval} "
            f"| {'yes' if r['agrees'] else 'no'} "
            f"| {r['note']} |"
        )
    return "\n".join(md) + "\n"


def scenario_consistency(per_scenario_path: Path) -> dict:
    """SFT vs Base and each FVS vs SFT on seed-averaged scenario-mean ADE@6.4s."""
    rows = pq.read_table(per_scenario_path, columns=["method", "scenario_id", "family", ADE]).to_pylist()
    sums: dict[tuple[str, str], list[float]] = {}
    families = {}
    for r in rows:
        sums.setdefault((r["method"], r["scenario_id"]), []).append(r[ADE])
        families[r["scenario_id"]] = r["family"]
    means: dict[str, dict[str, float]] = {}
    for (method, scenario), values in sums.items():
        means.setdefault(method, {})[scenario] = sum(values) / len(values)
    return {f"{a.name} vs {b.name}": consistency(means[a.name], means[b.name], families)
            for a, b in CONSISTENCY_PAIRS}


def consistency_markdown(result: dict) -> str:
    md = [
        "| comparison | scenarios won | mean reduction | per family (won / scenarios, mean reduction) |",
        "|---|---|---|---|",
    ]
    for name, c in result.items():
        fams = "; ".join(
            f"{f}: {v['wins']}/{v['scenarios']}, {v['mean_reduction_pct']:+.1f} %"
            for f, v in c["by_family"].items()
        )
        md.append(f"| {name} | {c['wins']}/{c['scenarios']} | {c['mean_reduction_pct']:+.1f} % | {fams} |")
    return "\n".join(md) + "\n"


def inference_markdown(proto: dict) -> str:
    """Each model's own inference settings (from its config.json, as eval used them) and every place
    where params.yaml differs from them."""
    settings = proto["inference"]
    md = ["| model | sampler steps | FVS alpha |", "|---|---|---|"]
    for name, own in settings.items():
        alpha = "—" if own.get("alpha") is None else f"{own['alpha']:g}"
        md.append(f"| {model(name).label} | {own['sample_steps']} | {alpha} |")
    notes = [f"- **params differ:** {d['note']}" for d in proto["params_differ"]]
    return "\n".join(md + ([""] + notes if notes else [])) + "\n"


def params_hash(p) -> str:
    """md5 (12 hex) of the resolved, validated parameters of the active profile."""
    return hashlib.md5(json.dumps(dataclasses.asdict(p), sort_keys=True).encode()).hexdigest()[:12]


def report_markdown(profile, metrics, t1, t2, claim_rows, cons, curves) -> str:
    proto = metrics["protocol"]
    sweep_md = sweep_table(curves)[0]
    short = proto["short_scenarios"]
    short_note = (
        "Left out for having fewer windows than the per-scenario count: "
        + ", ".join(f"{s} ({n})" for s, n in short.items())
        + ".\n"
        if short
        else ""
    )
    return f"""# truckvla study report (profile `{profile}`)

Test protocol: {proto["test_scenarios"]} test scenarios × {proto["windows_per_scenario"]} windows
({proto["windows"]} windows), inference-noise seeds {proto["seeds"]} shared by every method; mean ± sample
std over seeds; K_cand = 1 and oracle best-of-{proto["candidates"]}. {short_note}
## Paper vs this run

{claims_markdown(claim_rows)}
## Inference settings (each model's own, from its config.json)

{inference_markdown(proto)}
## Table I: trajectory error (m)

{t1}
## Table II: geometry (K_cand = 1, 6.4 s)

{t2}
## Data efficiency

![data sweep](data_sweep.png)

{sweep_md}

## Per-scenario consistency (seed-averaged scenario-mean ADE@6.4s)

{consistency_markdown(cons)}
## Qualitative examples

![qualitative](qualitative.png)
"""

