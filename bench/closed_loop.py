"""Closed-loop throughput (truckvla.closed_loop): ticks/s per policy and where a drive's time goes.

Drives test scenarios of the `default` profile (one per family unless --scenarios) on one torch thread,
as one worker of the closed_loop stage does, with:
  expert     the world's expert driver as the policy (plans by simulating the world 6.4 s ahead)
  ctrv       the CTRV baseline (history only)
  model      a learned expert of the default size with random weights (the cost does not depend on them)
             on the online backbone: the closed_loop stage's cost per learned method
  blind      the same expert blind (its image tokens zeroed: no image encode)
and prints per policy ticks/s and seconds per drive split into render (the four cameras + JPEG),
window (cut as ingest cuts it), encode (the frozen backbone), sample (the expert's Euler steps),
simulate (traffic, tracker, vehicle), plan (the expert's and CTRV's own planning), write (the MCAP) and
score (closed-loop Truck-PDMS); then the stage's wall time projected for the default profile's test
corpus with the catalog's methods on --workers processes.

`--short` drives one scenario (the same policies, phases and projection, from a single drive each).

Run: .venv/bin/python bench/closed_loop.py [--scenarios 2] [--workers 2] [--short]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from host import host_line  # bench/host.py: the script's own directory is on sys.path

from stages.lib.catalog import CATALOG
from stages.lib.synth import corpus_specs, synth_one
from truckvla.backbones import build_backbone
from truckvla.closed_loop import (
    ClosedLoopWorld,
    CTRVPlanner,
    ExpertDriver,
    LearnedPlanner,
    OnlineEncoder,
    write_mcap,
)
from truckvla.config import load_params
from truckvla.evaluation import ExpertMethods
from truckvla.expert import ActionExpert
from truckvla.scoring.closed_loop import progress_m, score_drive
from truckvla.scoring.windows import load_log

PHASES = ("render", "window", "encode", "sample", "simulate", "plan", "write", "score")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenarios", type=int, default=2, help="test scenarios (alternating families)")
    ap.add_argument("--workers", type=int, default=2, help="stage worker processes to project for")
    ap.add_argument("--short", action="store_true", help="one scenario: a quick check that it runs")
    args = ap.parse_args()
    if args.short:
        args.scenarios = 1
    torch.set_num_threads(1)
    p = load_params(Path(__file__).resolve().parents[1] / "params.yaml", profile="default")
    specs = corpus_specs(p.synth)["test"]
    by_family = [[s for s in specs if s.family == f] for f in ("construction", "accident")]
    chosen = [by_family[i % 2][i // 2] for i in range(args.scenarios)]
    backbone = build_backbone(p.embed)
    torch.manual_seed(0)
    expert = ActionExpert(p.expert, backbone.dim).eval()
    encoder = OnlineEncoder(backbone)
    planners = {
        "expert": ExpertDriver(),
        "ctrv": CTRVPlanner("ctrv"),
        "model": LearnedPlanner("model", ExpertMethods(expert, plain="model"), encoder),
        "blind": LearnedPlanner("blind", ExpertMethods(expert, plain="blind", blind=True), encoder),
    }
    seconds: dict[str, dict[str, float]] = {name: defaultdict(float) for name in planners}
    ticks: dict[str, int] = defaultdict(int)
    walls: dict[str, float] = defaultdict(float)
    with tempfile.TemporaryDirectory() as tmp:
        for spec in chosen:
            log_path = Path(tmp) / f"{spec.scenario_id}.mcap"
            synth_one((spec, str(log_path), p.synth))
            loaded = load_log(log_path)
            world = ClosedLoopWorld(spec, p.ingest.window, p.score.tracker, p.closed_loop.steps_per_plan)
            s = world.start
            expert_progress = progress_m(loaded.scene, loaded.log.pose[[s, -1], :2])
            for name, planner in planners.items():
                start = time.perf_counter()
                drive = world.run(planner, seed=0)
                t = time.perf_counter()
                write_mcap(drive, Path(tmp) / name / log_path.name, world.rig)
                seconds[name]["write"] += time.perf_counter() - t
                t = time.perf_counter()
                poses = np.stack([a.poses for a in drive.actors])[:, s:]
                score_drive(drive.state[s:], drive.tracking_error[s:], drive.actors, poses, loaded.scene,
                            p.score, expert_progress)
                seconds[name]["score"] += time.perf_counter() - t
                walls[name] += time.perf_counter() - start
                ticks[name] += len(drive.observations)
                for phase, value in drive.timings.items():
                    seconds[name][phase] += value
    n = len(chosen)
    print(f"{host_line(0.1 if args.short else 0.4)}; one torch thread; "
          f"{n} scenarios ({', '.join(s.scenario_id for s in chosen)}), replanning at "
          f"{p.closed_loop.replan_hz:g} Hz, {ticks['ctrv'] // n} ticks per drive")
    print(f"{'policy':8s} {'ticks/s':>8s} {'s/drive':>8s}  " + "  ".join(f"{k:>8s}" for k in PHASES))
    for name in planners:
        row = "  ".join(f"{seconds[name][k] / n:8.3f}" for k in PHASES)
        print(f"{name:8s} {ticks[name] / walls[name]:8.1f} {walls[name] / n:8.2f}  {row}")
    learned = [m for m in CATALOG if m.kind != "ctrv"]
    per_scenario = (walls["expert"] + walls["ctrv"]
                    + sum(walls["blind" if m.blind else "model"] for m in learned)) / n
    n_test = len(specs)
    minutes = per_scenario * n_test / args.workers / 60
    print(f"closed_loop stage, default profile: {len(learned) + 2} methods x {n_test} scenarios x 1 seed "
          f"= {per_scenario:.1f} s per scenario on one core; about {minutes:.1f} min on {args.workers} "
          "workers (plus model loading), if no other work shares the cores")


if __name__ == "__main__":
    main()
