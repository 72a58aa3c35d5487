"""DVC stage `closed_loop`: every method drives every test scenario in the embedded world, the traffic
reacting to it (truckvla.closed_loop), and each drive is scored (truckvla.scoring.closed_loop).

Methods: the expert driver (the world's own, as a policy: the closed loop's reference), every model
of stages/lib/catalog.py, each built from its own checkpoint with its own inference settings, as eval
builds them, then every external driver of params closed_loop.drivers, driven over alpasim's egodriver
gRPC contract (truckvla/egodriver.py; a drive such a driver fails is scored Truck-PDMS 0 with the reason,
listed under "failures", and has no MCAP). The frozen backbone runs online on the rendered frames
(nothing from the embed cache); it must be the one the models were trained on. A test log is driven
when the world can rebuild its scenario from its metadata and its camera rig is the one synth renders
with (`synth` image size and JPEG quality); other logs (recorded drives) are listed under "not_driven"
with the reason.

Writes data/closed_loop/:
  metrics.json          {"protocol", "methods": {method: {"all", "per_family"}}, "timing", "not_driven",
                         "failures"}
                        (DVC metrics; mean +- std over seeds of the scenario means)
  per_scenario.parquet  one row per (method, seed, scenario): Truck-PDMS, its terms, the events, timings
  drives/<method>/seed<s>/<scenario>.mcap   every drive as a log in the world's format
"""

from __future__ import annotations

import shutil
import time

import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from stages.lib.closed_loop import (
    DRIVES,
    OUT,
    check_backbone,
    drivable_logs,
    drive_task,
    init_worker,
    method_names,
    planners,
    summarize,
)
from stages.lib.common import StageError, params, run, write_json
from stages.lib.pool import map_tasks, worker_count
from truckvla.numerics import applied as numerics_applied


def main() -> None:
    p = params()
    cfg = p.closed_loop
    start = time.perf_counter()
    check_backbone(p)
    planners(p)  # fail here, naming the stage of a missing model, before any worker starts
    seeds = list(p.eval.seeds[: cfg.seeds])
    logs, not_driven = drivable_logs(p)
    for item in not_driven:
        print(f"warning: {item['file']}: not driven: {item['reason']}")
    if not logs:
        raise StageError(f"no test log under {p.ingest.sources['test']} can be driven (see the warnings): "
                         "the closed loop needs logs of the embedded world (synth)")
    shutil.rmtree(DRIVES, ignore_errors=True)
    jobs = [(path, spec, seed) for seed in seeds for path, spec in logs]
    methods = method_names(p)
    print(f"closed loop: {len(logs)} scenarios x {len(methods)} methods x {len(seeds)} seeds, replanning at "
          f"{cfg.replan_hz:g} Hz")
    n_workers = min(worker_count(cfg.workers), len(jobs))
    rows: list[dict] = []
    for found in tqdm(map_tasks(drive_task, jobs, n_workers, init_worker, workers_key="closed_loop.workers"),
                      total=len(jobs), desc="closed loop", unit="scenario"):
        rows += found
    wall = time.perf_counter() - start
    rows.sort(key=lambda r: (methods.index(r["method"]), r["seed"], r["scenario_id"]))
    OUT.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), OUT / "per_scenario.parquet")
    payload = summarize(rows, logs, seeds, not_driven, wall, n_workers, p)
    payload["protocol"]["numerics"] = numerics_applied()
    write_json(OUT / "metrics.json", payload)
    print(f"closed loop: {len(rows)} drives in {wall:.1f} s ({payload['timing']['ticks_per_s']:.1f} ticks/s)")
    for failed in payload["failures"]:
        print(f"warning: {failed['method']} failed its drive of {failed['scenario_id']} (seed "
              f"{failed['seed']}): {failed['failure']}: {failed['reason']}")
    for method, cells in payload["methods"].items():
        c = cells["all"]
        print(f"{method:26s} Truck-PDMS {c['pdms']['mean']:.3f}  collision {c['collision']['mean']:.2f}  "
              f"device strikes {c['device_strikes']['mean']:.2f}  "
              f"closed-region intrusion {c['closed_intrusion_m2']['mean']:.1f} m2")


if __name__ == "__main__":
    run(main)

