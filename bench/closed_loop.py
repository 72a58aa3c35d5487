"""Closed-loop throughput (truckvla.closed_loop): ticks/s per policy and where a drive's time goes.

Drives test scenarios of the `default` profile (one per family unless --scenarios) on one torch thread,
as one worker of the closed_loop stage does, with:
  expert     the world's expert driver as the policy (plans by simulating the world 6.4 s ahead)
  ctrv       the CTRV baseline (history only)
  model      a learned expert of the default size with random weights (the cost does not depend on them)
             on the online backbone: the closed_loop stage's cost per learned method
  blind      the same expert blind (its image tokens zeroed: no image encode)
  served     the same expert served as an alpasim egodriver on 127.0.0.1 (truckvla/egodriver_server.py)
             and driven over the gRPC contract (truckvla/egodriver.py): "model" plus the contract's cost
and prints per policy ticks/s and seconds per drive split into render (the four cameras + JPEG),
window (cut as ingest cuts it), encode (the frozen backbone), sample (the expert's Euler steps),
simulate (traffic, tracker, vehicle), plan (the expert's and CTRV's own planning), write (the MCAP) and
score (closed-loop Truck-PDMS); then the stage's wall time projected for the default profile's test
corpus with the catalog's methods on --workers processes, and the contract's overhead per model tick.

`--short` drives one scenario (the same policies, phases and projection, from a single drive each).

Run: .venv/bin/python bench/closed_loop.py [--scenarios 2] [--workers 2] [--short]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from carla_driver_interface.server import serving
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
from truckvla.config import DriverConfig, load_params
from truckvla.egodriver import EgodriverPlanner
from truckvla.egodriver_server import PolicyDriver
from truckvla.evaluation import ExpertMethods
from truckvla.expert import ActionExpert, save_expert
from truckvla.policy import POLICY_FILE, Policy
from truckvla.scoring.closed_loop import progress_m, score_drive
from truckvla.scoring.windows import load_log

PHASES = ("render", "window", "encode", "sample", "simulate", "plan", "write", "score")


def policy_dir(root: Path, expert: ActionExpert, p, backbone) -> Path:
    """The expert as a policy directory (truckvla/policy.py), for the served policy."""
    steps = p.expert.sample_steps
    save_expert(root / "expert", expert, {"inference": {"sample_steps": steps}})
    (root / POLICY_FILE).write_text(json.dumps({
        "model": "served", "kind": "expert", "blind": False, "inference": {"sample_steps": steps},
        "backbone": {"id": backbone.backbone_id, "build": dataclasses.asdict(p.embed), "packages": []}}))
    return root


def drive_all(planners, seconds, ticks, walls, chosen, port: int, p, tmp: Path) -> None:
    """Every policy (and the served one, over the contract on `port`) drives every chosen scenario."""
    planners["served"] = EgodriverPlanner("served", DriverConfig(f"127.0.0.1:{port}", timeout_s=60.0))
    for spec in chosen:
        log_path = tmp / f"{spec.scenario_id}.mcap"
        synth_one((spec, str(log_path), p.synth))
        loaded = load_log(log_path)
        world = ClosedLoopWorld(spec, p.ingest.window, p.score.tracker, p.closed_loop.steps_per_plan)
        s = world.start
        expert_progress = progress_m(loaded.scene, loaded.log.pose[[s, -1], :2])
        for name, planner in planners.items():
            start = time.perf_counter()
            drive = world.run(planner, seed=0)
            t = time.perf_counter()
            write_mcap(drive, tmp / name / log_path.name, world.rig)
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
    seconds: dict[str, dict[str, float]] = {name: defaultdict(float) for name in (*planners, "served")}
    ticks: dict[str, int] = defaultdict(int)
    walls: dict[str, float] = defaultdict(float)
    with tempfile.TemporaryDirectory() as tmp:
        served = PolicyDriver(Policy(policy_dir(Path(tmp), expert, p, backbone)), threads=1)
        blank = np.zeros((1, 16, *backbone.input_size, 3), np.uint8), np.zeros((1, 16, 3), np.float32)
        for warm in (backbone, served.policy.backbone):  # a backbone's first call compiles it (OpenVINO)
            warm.encode(*blank)
        with serving(served, port=0, host="127.0.0.1", max_workers=2) as port:
            drive_all(planners, seconds, ticks, walls, chosen, port, p, Path(tmp))
    n = len(chosen)
    print(f"{host_line(0.1 if args.short else 0.4)}; one torch thread; "
          f"{n} scenarios ({', '.join(s.scenario_id for s in chosen)}), replanning at "
          f"{p.closed_loop.replan_hz:g} Hz, {ticks['ctrv'] // n} ticks per drive; served: the contract "
          "on 127.0.0.1, the server in this process")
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
    # the contract's own cost per tick: the served tick's round trip less the policy's work in the server
    # (JPEG decode, encode, sample), against an in-process model tick's (encode: decode + backbone; sample)
    contract = (seconds["served"]["plan"] - served.policy_seconds) / ticks["served"]
    model_tick = (seconds["model"]["encode"] + seconds["model"]["sample"]) / ticks["model"]
    print(f"egodriver contract: {ticks['served'] / walls['served']:.1f} ticks/s over gRPC on 127.0.0.1 vs "
          f"{ticks['model'] / walls['model']:.1f} in process; the contract's own cost (the messages, the "
          f"server's window cut) {1e3 * contract:.1f} ms per tick = "
          f"{100 * contract / model_tick:.1f} % of an in-process model tick ({1e3 * model_tick:.0f} ms)")


if __name__ == "__main__":
    main()
