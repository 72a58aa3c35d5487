"""Throughput of the embedded world, one core: simulate() per family and ego vehicle, then the synth
stage's whole per-scenario work (simulate + render 4 cameras + JPEG + MCAP write).

The `default` study synthesizes ~700 scenarios inside a synth budget of 6 minutes on 2 cores, so
one scenario must simulate in well under 0.1 s. bench/render.py breaks rendering down further.

`--short` simulates 1 scenario per cell of 4 s drives and synthesizes 1 per family (the same code, figures
from a single sample each).

Run: .venv/bin/python bench/world.py [n_per_cell] [duration_s] [--short]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

from stages.lib.synth import synth_one
from truckvla.config import load_params
from truckvla.world.scenarios import make_scenario, scenario_specs
from truckvla.world.simulate import simulate_scenario
from truckvla.world.types import FAMILIES, VEHICLES

BUDGET_S = 0.1  # per scenario


def main() -> None:
    short = "--short" in sys.argv[1:]
    argv = [a for a in sys.argv[1:] if a != "--short"]
    n = int(argv[0]) if argv else 1 if short else 30
    duration = float(argv[1]) if len(argv) > 1 else 4.0 if short else 12.0
    print(f"simulate(), {n} scenarios per cell, {duration:.0f} s drives at 10 Hz (layout time separate)")
    print(f"{'vehicle':8s} {'family':13s} {'layout ms':>10s} {'sim ms':>8s} {'scen/s':>8s}")
    worst = 0.0
    for vehicle in VEHICLES:
        for family in FAMILIES:
            specs = scenario_specs("bench", {family: n}, vehicle, duration, base_seed=7)
            t0 = time.perf_counter()
            scns = [make_scenario(s) for s in specs]
            t1 = time.perf_counter()
            for scn in scns:
                simulate_scenario(scn)
            t2 = time.perf_counter()
            per = (t2 - t0) / n
            worst = max(worst, per)
            layout_ms, sim_ms = 1e3 * (t1 - t0) / n, 1e3 * (t2 - t1) / n
            print(f"{vehicle:8s} {family:13s} {layout_ms:10.1f} {sim_ms:8.1f} {1 / per:8.1f}")
    verdict = "ok" if worst < BUDGET_S else "TOO SLOW"
    print(
        f"slowest cell: {1e3 * worst:.1f} ms per scenario (layout + simulation), "
        f"budget {1e3 * BUDGET_S:.0f} ms: {verdict}"
    )
    synth_throughput(n, duration)


def synth_throughput(n: int, duration: float) -> None:
    cfg = load_params(Path(__file__).resolve().parents[1] / "params.yaml", profile="default").synth
    counts = {family: max(n // 3, 1) for family in FAMILIES}
    specs = scenario_specs("bench", counts, "truck", duration, base_seed=8)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        results = [synth_one((spec, f"{tmp}/{spec.scenario_id}.mcap", cfg)) for spec in specs]
        seconds = time.perf_counter() - start
    images = sum(r[1] for r in results)
    kb = sum(r[0] for r in results) / len(results) / 1e3
    print(f"synth per scenario (simulate + render + JPEG + MCAP): {len(specs) / seconds:.2f} scenarios/s, "
          f"{images / seconds:.0f} rendered images/s, {kb:.0f} kB per {duration:.0f} s log (one core)")


if __name__ == "__main__":
    main()
