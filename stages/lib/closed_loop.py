"""The work of the `closed_loop` stage (every method drives every test scenario in the embedded world, the
traffic reacting to it (truckvla.closed_loop), and each drive is scored (truckvla.scoring.closed_loop)).

Its entry module, stages/closed_loop.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

import json
import time
from collections import defaultdict

import numpy as np
import torch

from stages.lib import paths
from stages.lib.catalog import CATALOG, CTRV, EXPERT_DRIVER
from stages.lib.catalog import REFERENCE_PLANNER as REFERENCE
from stages.lib.common import StageError, params
from stages.lib.methods import load_methods
from stages.lib.topics import topic_map
from truckvla.backbones import build_backbone
from truckvla.closed_loop import (
    ClosedLoopWorld,
    CTRVPlanner,
    ExpertDriver,
    LearnedPlanner,
    OnlineEncoder,
    Planner,
    write_mcap,
)
from truckvla.config import Params
from truckvla.egodriver import DriverFailure, EgodriverPlanner
from truckvla.expert import CheckpointError
from truckvla.logs.errors import LogError
from truckvla.logs.files import log_files
from truckvla.logs.scenarios import ScenarioTable
from truckvla.logs.scene import SceneMissing
from truckvla.reference_planner import ReferencePlanner
from truckvla.scoring.closed_loop import EVENTS, progress_m, score_drive
from truckvla.scoring.planning_score import MEASURES, SUBSCORES
from truckvla.scoring.scene import spec_of
from truckvla.scoring.summary import method_summary
from truckvla.scoring.windows import load_log
from truckvla.world.cameras import CameraRig

OUT = paths.CLOSED_LOOP


DRIVES = OUT / "drives"


METHODS = (EXPERT_DRIVER, *(m.name for m in CATALOG))  # the built-in methods; method_names adds the drivers


KEYS = (*SUBSCORES, *MEASURES, *EVENTS, "bad_plans")


PHASES = ("simulate", "render", "window", "encode", "sample", "plan", "score", "write")


def rig_of(p: Params, vehicle: str) -> CameraRig:
    """The rig synth renders the logs with."""
    s = p.synth
    return CameraRig.for_vehicle(vehicle, width=s.image_width, height=s.image_height,
                                 jpeg_quality=s.jpeg_quality)


def method_names(p: Params) -> tuple[str, ...]:
    """The methods the stage drives: the expert, the catalog's, then params closed_loop.drivers'."""
    clash = sorted(set(p.closed_loop.drivers) & {*METHODS, REFERENCE})
    if clash:
        raise StageError(f"closed_loop.drivers: {clash} are names of built-in methods; name the driver "
                         "otherwise")
    return (*METHODS, *([REFERENCE] if p.closed_loop.reference else []), *p.closed_loop.drivers)


def driver_planners(p: Params) -> dict[str, Planner]:
    """params closed_loop.drivers as closed-loop policies: each drives over alpasim's egodriver contract
    (truckvla.egodriver), seeing the rig synth renders with."""
    rig = rig_of(p, "truck")
    return {name: EgodriverPlanner(name, cfg, rig) for name, cfg in p.closed_loop.drivers.items()}


def planners(p: Params) -> dict[str, Planner]:
    """Every method as a closed-loop policy: models loaded as eval loads them (StageError naming the
    stage that makes a missing or unfit one), sharing one online backbone; then the external drivers."""
    backbone = build_backbone(p.embed)
    try:
        groups, _ = load_methods(backbone.dim)
    except CheckpointError as e:
        raise StageError(str(e)) from None
    out: dict[str, Planner] = {EXPERT_DRIVER: ExpertDriver(), CTRV.name: CTRVPlanner(CTRV.name)}
    encoder = OnlineEncoder(backbone)
    for group in groups:
        for name, methods in group.split().items():
            out[name] = LearnedPlanner(name, methods, encoder)
    if p.closed_loop.reference:
        out[REFERENCE] = ReferencePlanner(REFERENCE)
    return {**{m: out[m] for m in method_names(p) if m in out}, **driver_planners(p)}


def check_backbone(p: Params) -> str:
    """The backbone params.embed builds is the one every model was trained on."""
    backbone_id = build_backbone(p.embed).backbone_id
    for m in CATALOG:
        config = m.directory / "config.json" if m.directory is not None else None
        if config is None or not config.is_file() or m.kind != "expert":
            continue
        trained_on = json.loads(config.read_text()).get("backbone")
        if trained_on is not None and trained_on != backbone_id:
            raise StageError(f"{config}: {m.name} was trained on backbone {trained_on}, params.embed builds "
                             f"{backbone_id}: re-run the embed stage and {m.hint}")
    return backbone_id


def drivable_logs(p: Params) -> tuple[list[tuple[str, dict]], list[dict]]:
    """[(log path, its scenario)] of the test logs the world can drive, the first
    closed_loop.scenarios_per_family of each family by scenario id, and the logs it cannot drive."""
    table = ScenarioTable.load(p.ingest.scenario_table) if p.ingest.scenario_table else None
    topics = topic_map(p.ingest)
    found, not_driven = [], []
    for path in sorted(log_files(p.ingest.sources["test"]), key=lambda f: f.name):
        try:
            loaded = load_log(path, topics, table)
            spec = spec_of(loaded.scene.logged)
        except (LogError, SceneMissing) as e:
            reason = e.reason if isinstance(e, SceneMissing) else str(e)
            not_driven.append({"file": str(path), "reason": reason})
            continue
        logged_rig = loaded.log.records.get("camera_rig")
        rig = rig_of(p, spec.vehicle).to_metadata()
        if logged_rig != rig:
            not_driven.append({"file": str(path), "scenario_id": spec.scenario_id,
                               "reason": "its camera_rig record is not the rig synth renders with "
                                         "(synth.image_width/height, jpeg_quality): the closed loop would "
                                         "see other images than the log's"})
            continue
        found.append((str(path), spec))
    per_family = p.closed_loop.scenarios_per_family
    if per_family:
        by_family = defaultdict(list)
        for path, spec in sorted(found, key=lambda f: f[1].scenario_id):
            by_family[spec.family].append((path, spec))
        found = [f for family in sorted(by_family) for f in by_family[family][:per_family]]
    return sorted(found, key=lambda f: f[1].scenario_id), not_driven


_WORKER: dict = {}


def init_worker() -> None:
    torch.set_num_threads(1)
    p = params()
    _WORKER.update(p=p, planners=planners(p))


def drive_task(job: tuple[str, object, int]) -> list[dict]:
    """(test log, its spec, seed) -> a row per method: each drives the scenario once."""
    path, spec, seed = job
    p, methods = _WORKER["p"], _WORKER["planners"]
    loaded = load_log(path, topic_map(p.ingest))
    world = ClosedLoopWorld(spec, p.ingest.window, p.score.tracker, p.closed_loop.steps_per_plan,
                            rig_of(p, spec.vehicle))
    start = world.start
    expert_progress = progress_m(loaded.scene, loaded.log.pose[[start, -1], :2])
    rows = []
    for name, planner in methods.items():
        began = time.perf_counter()
        try:
            drive = world.run(planner, seed)
        except DriverFailure as e:  # the driver's drive fails; the stage goes on
            rows.append(failed_row(name, seed, spec, e, expert_progress, time.perf_counter() - began))
            if p.closed_loop.reference:
                rows[-1]["unavoidable_at_take_over"] = None
            continue
        timings = {k: 0.0 for k in PHASES} | drive.timings
        t = time.perf_counter()
        poses = np.stack([a.poses for a in drive.actors])[:, start:] if drive.actors else np.zeros((0, 0, 3))
        scores = score_drive(drive.state[start:], drive.tracking_error[start:], drive.actors, poses,
                             loaded.scene, p.score, expert_progress)
        timings["score"] = time.perf_counter() - t
        t = time.perf_counter()
        write_mcap(drive, DRIVES / name / f"seed{seed}" / f"{spec.scenario_id}.mcap", world.rig)
        timings["write"] = time.perf_counter() - t
        scores.pop("first_violation_x"), scores.pop("first_violation_y")
        rows.append({"method": name, "seed": seed, "scenario_id": spec.scenario_id, "family": spec.family,
                     **scores, "bad_plans": drive.bad_plans, "ticks": len(drive.observations),
                     "expert_progress_m": expert_progress, "wall_s": time.perf_counter() - began,
                     **{f"{k}_s": v for k, v in timings.items()}, "failure": None, "failure_reason": None})
        if p.closed_loop.reference:  # every row has the column (parquet's schema is the first row's)
            rows[-1]["unavoidable_at_take_over"] = (bool(planner.unavoidable_at_take_over)
                                                    if isinstance(planner, ReferencePlanner) else None)
    return rows


def failed_row(name: str, seed: int, spec, failure: DriverFailure, expert_progress: float,
               wall: float) -> dict:
    """The row of a drive an external driver failed (truckvla.egodriver.DriverFailure): Truck-PDMS 0, the
    other scores and events not measured (NaN), the failure's kind and reason; no MCAP is written."""
    nan = float("nan")
    return {"method": name, "seed": seed, "scenario_id": spec.scenario_id, "family": spec.family,
            **{k: nan for k in (*SUBSCORES, *MEASURES)}, "pdms": 0.0, "first_violation": "driver failure",
            "first_violation_t": failure.t if failure.t is not None else nan, **{k: nan for k in EVENTS},
            "bad_plans": 0, "ticks": failure.ticks, "expert_progress_m": expert_progress, "wall_s": wall,
            **{f"{k}_s": 0.0 for k in PHASES}, "failure": failure.kind, "failure_reason": failure.reason}


def summarize(rows, logs, seeds, not_driven, wall, n_workers, p: Params) -> dict:
    methods = method_names(p)
    by_method = defaultdict(list)
    for r in rows:
        by_method[r["method"]].append(r)
    ticks = sum(r["ticks"] for r in rows)
    phases = {k: round(sum(r[f"{k}_s"] for r in rows), 2) for k in PHASES}
    return {
        "protocol": {
            "scenarios": [spec.scenario_id for _, spec in logs],
            "seeds": seeds,
            "replan_hz": p.closed_loop.replan_hz,
            "methods": list(methods),
            "drivers": {name: {"address": d.address, "cameras": d.camera_map, "timeout_s": d.timeout_s,
                               "retries": d.retries} for name, d in p.closed_loop.drivers.items()},
            "definition": "Truck-PDMS = NC x DAC x (5 TTC + 5 EP + 2 C) / 12 over the whole driven interval, "
                          "the traffic as it reacted (truckvla/scoring/closed_loop.py)",
        },
        "methods": {m: method_summary(by_method[m], KEYS) for m in methods if m in by_method},
        "not_driven": not_driven,
        "failures": [{"method": r["method"], "seed": r["seed"], "scenario_id": r["scenario_id"],
                      "failure": r["failure"], "reason": r["failure_reason"]}
                     for r in rows if r.get("failure")],
        "timing": {
            "wall_s": round(wall, 1),
            "workers": n_workers,
            "drives": len(rows),
            "ticks": ticks,
            "ticks_per_s": round(ticks / wall, 2) if wall > 0 else None,
            "cpu_s_by_phase": phases,  # summed over the workers' drives
        },
    }

