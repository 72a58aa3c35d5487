"""The work of the `eval` stage (every model on the test corpus with the paper's protocol
(truckvla.evaluation)).

Its entry module, stages/eval.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

import json
import time

import pyarrow as pa
import pyarrow.parquet as pq
import torch
from safetensors.torch import save_file
from tqdm import tqdm

from stages.lib import paths
from stages.lib.catalog import CATALOG, CTRV
from stages.lib.common import StageError, params, write_json
from stages.lib.methods import load_methods
from stages.lib.mlflow_scores import log_test_scores
from stages.lib.pool import map_tasks, worker_count
from stages.lib.runs import load_inputs, peak_rss_mb, split_windows
from stages.lib.tracking import Tracker, git_commit
from truckvla.config import Params
from truckvla.device import describe, torch_device
from truckvla.evaluation import (
    balanced_windows,
    candidate_noise,
    ctrv_trajectories,
    over_seeds,
    scenario_means,
    seed_means,
    window_table,
)
from truckvla.metrics import ORACLE_METRIC_KEYS, WINDOW_METRIC_KEYS
from truckvla.numerics import applied as numerics_applied

OUT = paths.EVAL


METHODS = tuple(m.name for m in CATALOG)  # report order


def params_differences(p: Params, settings: dict[str, dict]) -> list[dict]:
    """Where today's params.yaml differs from the setting a model was trained with (and is evaluated
    with): reported in metrics.json and on the console, never applied."""
    today = {"sample_steps": ("expert.sample_steps", p.expert.sample_steps),
             "alpha": ("fvs.alpha", p.fvs.alpha)}
    out = []
    for name, own in settings.items():
        for key, value in own.items():
            param, current = today[key]
            if current != value:
                out.append({"model": name, "setting": key, "checkpoint": value, "params": current,
                            "note": f"{name} is evaluated with its own {key} {value:g} (params {param} is "
                                    f"{current:g}; re-run its stage to train with that)"})
    return out


def test_windows(p: Params, inputs) -> tuple:
    """The balanced test set and the scenarios left out (StageError when nothing is left)."""
    cfg = p.eval
    test, short = balanced_windows(split_windows(inputs, "test", "test"), cfg.windows_per_scenario)
    if len(test) == 0:
        raise StageError(
            f"no test scenario has {cfg.windows_per_scenario} windows: lower "
            "eval.windows_per_scenario or log longer test drives"
        )
    return test, short


# A worker's models, inputs and test windows (loaded once per process by _init_worker).
_WORKER: dict = {}


def _init_worker() -> None:
    torch.set_num_threads(1)
    p = params()
    inputs = load_inputs()
    device = torch_device(p.compute.device)
    groups = [g.to(device) for g in load_methods(inputs.cache.dim)[0]]
    for g in groups:
        g.amp = p.compute.amp
    _WORKER.update(p=p, inputs=inputs, groups=groups, test=test_windows(p, inputs)[0])


def _rollout_task(task: tuple[int, int]) -> tuple[int, dict]:
    """(seed, group index) -> (seed, {method: trajectories [N, G, 64, 3]}) of that group's methods."""
    seed, index = task
    w = _WORKER
    noise = candidate_noise(len(w["test"]), w["p"].eval.candidates, seed)
    return seed, w["groups"][index].predict(w["test"], w["inputs"].cache, noise)


def rollouts(p: Params, n_groups: int, device: torch.device) -> dict[int, dict]:
    """{seed: {method: trajectories}} of every learned method, the (seed, group) tasks spread over
    eval.workers processes (spawned: the parent may hold an initialised OpenMP pool); on a GPU, all in
    this process."""
    tasks = [(seed, g) for seed in p.eval.seeds for g in range(n_groups)]
    out: dict[int, dict] = {seed: {} for seed in p.eval.seeds}
    bar = tqdm(total=len(tasks), desc="eval", unit="rollout set")
    n_workers = 1 if device.type == "cuda" else min(worker_count(p.eval.workers), len(tasks))
    for seed, trajectories in map_tasks(_rollout_task, tasks, n_workers, _init_worker,
                                        workers_key="eval.workers"):
        out[seed].update(trajectories)
        bar.update()
    bar.close()
    return out


def evaluate(p: Params) -> None:
    cfg = p.eval
    start = time.perf_counter()
    device = torch_device(p.compute.device)
    inputs = load_inputs()
    groups, settings = load_methods(inputs.cache.dim)  # fail here, naming the stage, before any worker starts
    differences = params_differences(p, settings)
    for d in differences:
        print(f"note: {d['note']}")
    test, short = test_windows(p, inputs)
    for scenario, count in short.items():
        print(
            f"warning: test scenario {scenario} has {count} windows < eval.windows_per_scenario="
            f"{cfg.windows_per_scenario}; left out so every scenario weighs the same"
        )
    n_scenarios = len(set(test.scenario_ids))
    print(
        f"test: {n_scenarios} scenarios x {cfg.windows_per_scenario} windows, {len(cfg.seeds)} seeds, "
        f"K_cand 1 and {cfg.candidates}"
    )

    per_seed: dict[str, list[dict[str, float]]] = {m: [] for m in METHODS}
    window_rows, scenario_rows, examples = [], [], {}
    ctrv = ctrv_trajectories(test, cfg.candidates)
    learned = rollouts(p, len(groups), device)
    for seed in cfg.seeds:
        trajectories = {CTRV.name: ctrv, **learned[seed]}
        for method in METHODS:
            per_window = window_table(trajectories[method], test)
            per_seed[method].append(seed_means(per_window, test))
            window_rows += _rows(method, seed, test, per_window)
            scenario_rows += _scenario_rows(method, seed, test, per_window)
            examples[f"{method}@seed{seed}"] = trajectories[method][:, 0].clone()
            if seed == cfg.seeds[0]:
                examples[method] = trajectories[method][:, 0].clone()

    methods = {}
    for method in METHODS:
        stats = over_seeds(per_seed[method])
        methods[method] = {
            "k1": {k: stats[k] for k in WINDOW_METRIC_KEYS},
            f"k{cfg.candidates}": {k: stats[k] for k in ORACLE_METRIC_KEYS},
        }
        if method == CTRV.name:
            methods[method]["deterministic"] = True  # no sampling: K_cand > 1 repeats one prediction
    wall = time.perf_counter() - start
    payload = {
        "protocol": {
            "test_scenarios": n_scenarios,
            "windows_per_scenario": cfg.windows_per_scenario,
            "windows": len(test),
            "seeds": list(cfg.seeds),
            "candidates": cfg.candidates,
            "short_scenarios": short,
            "inference": settings,  # each model's own, from its config.json
            "params_differ": differences,
            "device": describe(device),
            "numerics": numerics_applied(),  # the CPU kernel caps (compute.reproducible)
        },
        "methods": methods,
        "wall_s": round(wall, 1),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }
    write(payload, window_rows, scenario_rows, examples, test.window_ids)
    track(p, payload, inputs.data_tags)
    for method in METHODS:
        k1 = methods[method]["k1"]["ade@6.4s"]
        print(f"{method:22s} ADE@6.4s {k1['mean']:.3f} +- {k1['std']:.3f} m")
    print(f"eval: {wall:.1f} s")


def _rows(method, seed, windows, per_window) -> list[dict]:
    cols = {k: v.tolist() for k, v in per_window.items()}
    return [
        {
            "method": method,
            "seed": seed,
            "window_id": w,
            "scenario_id": s,
            "family": f,
            **{k: cols[k][i] for k in cols},
        }
        for i, (w, s, f) in enumerate(
            zip(windows.window_ids, windows.scenario_ids, windows.families, strict=True)
        )
    ]


def _scenario_rows(method, seed, windows, per_window) -> list[dict]:
    means = scenario_means(per_window, windows)
    family = dict(zip(windows.scenario_ids, windows.families, strict=True))
    return [
        {
            "method": method,
            "seed": seed,
            "scenario_id": s,
            "family": family[s],
            **{k: means[k][s] for k in means},
        }
        for s in sorted(family)
    ]


def write(payload, window_rows, scenario_rows, examples, window_ids) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    write_json(OUT / "metrics.json", payload)
    pq.write_table(pa.Table.from_pylist(window_rows), OUT / "per_window.parquet")
    pq.write_table(pa.Table.from_pylist(scenario_rows), OUT / "per_scenario.parquet")
    metadata = {"window_ids": json.dumps(window_ids)}
    save_file(examples, str(OUT / "trajectories.safetensors"), metadata=metadata)


def track(p: Params, payload: dict, data_tags: dict) -> None:
    """Each model's test scores on its own run (stages.lib.mlflow_scores); the protocol and these files on a
    run
    `eval`."""
    tracker = Tracker(p.profile)
    log_test_scores(tracker, payload["methods"], data_tags)
    with tracker.start_run(
        "eval",
        params={"stage": "eval", "eval": payload["protocol"]},
        tags={"stage": "eval", **git_commit(), **data_tags},
    ) as tracked:
        tracked.log_artifacts(OUT, "eval")

