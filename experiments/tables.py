"""experiments/results/*.json -> the markdown table of every experiment run (docs/experiments.md
quotes it): selected val ADE@6.4s next to CTRV on the same windows, the selected step, the curve.

    python experiments/tables.py [NAME_PREFIX ...]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def rows(prefixes: list[str]) -> list[dict]:
    out = []
    for path in sorted(RESULTS.glob("*.json")):
        r = json.loads(path.read_text())
        if prefixes and not any(r["name"].startswith(p) for p in prefixes):
            continue
        out.append(r)
    return out


def table(results: list[dict]) -> str:
    md = ["| run | corpus | steps | selected val ADE (m) | CTRV (m) | vs CTRV | selected step "
          "| targeted val (m) | curve (step: val ADE) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        val, ctrv = r["best_val"]["ade@6.4s"], r["ctrv_val"]
        curve = ", ".join(f"{h['step']}: {h['ade@6.4s']:.2f}" for h in r["history"])
        md.append(f"| {r['name']} | {r['corpus']} | {r['train']['steps']} | {val:.3f} | {ctrv:.3f} | "
                  f"{100 * (val - ctrv) / ctrv:+.1f} % | {r['best_step']} | {r['truck_val']['ade@6.4s']:.3f} "
                  f"| {curve} |")
    return "\n".join(md) + "\n"


if __name__ == "__main__":
    print(table(rows(sys.argv[1:])))
