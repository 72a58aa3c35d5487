"""DVC stage `score`: Truck-PDMS (truckvla.scoring) of every evaluated rollout in its logged test scene.

Each test window's plans are simulated for 6.4 s (tracker on the world's tractor-semitrailer model,
non-reactive agents) and scored from the tractor and trailer footprints: the logged future (the
reference; every test window), CTRV and every model's K_cand = 1 trajectory of every eval seed that
data/eval/trajectories.safetensors holds (keys "<model>@seed<s>"; a file with only "<model>" keys,
eval's seed-0 examples, is scored as the first eval seed alone and metrics.json says so).

Writes data/score/:
  metrics.json        {"protocol", "sanity", "methods": {method: {"all", "per_family"}}, "correlation",
                      "claims", "unscorable", "wall_s", ...} (DVC metrics; mean +- std over seeds)
  per_window.parquet  one row per (method, seed, window): sub-scores, measures, first violation, ADE
  footprints.png      the qualitative figure: simulated footprints of Base, SFT and FVS over the scene
  maps/               the world's Lanelet2 map (<scenario_id>.osm) of each synthetic test log it scored
The road comes from a Lanelet2 map (score.map, or a scenario-table row's map; else, for a synthetic log,
the world's map of its scenario, written to maps/ and read back as a fleet's is), the agents from the
tracks topic (score.tracks; default the SceneUpdate on /scene/objects): truckvla.scoring.scene. A log
with neither map nor tracks, or whose map or tracks do not align with its poses, is listed under
"unscorable" with the reason; its windows are not scored. A log that lacks one of them is scored on
what it has and listed under "incomplete" with what is not scored (e.g. "no map: DAC not scored"); its
Truck-PDMS is not given. A plan with non-finite waypoints is listed under "unscorable_plans", a window
whose trailer articulation is not known yet (a fleet's log: estimated from the poses, settled after a
few trailer lengths of driving) under "unscorable_windows".
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from stages.lib import paths
from stages.lib.common import StageError, params, run, write_json
from stages.lib.score import ADE, EVAL, FIGURE_METHODS, OUT, TEST_CORPUS, WINDOWS, read_plans, summarize
from stages.lib.score_figure import draw_footprints
from stages.lib.topics import topic_map
from truckvla.logs.errors import LogError
from truckvla.logs.files import log_files
from truckvla.logs.scenarios import ScenarioTable
from truckvla.logs.scene import SceneMissing
from truckvla.numerics import applied as numerics_applied
from truckvla.scoring.windows import LOGGED, load_log, score_window


def main() -> None:
    p = params()
    start = time.perf_counter()
    protocol = json.loads((EVAL / "metrics.json").read_text())["protocol"]
    plans, eval_ids, seeds, seeds_note = read_plans(protocol["seeds"])
    eval_index = {w: i for i, w in enumerate(eval_ids)}
    windows = [r for r in pq.read_table(WINDOWS).to_pylist() if r["corpus"] == TEST_CORPUS]
    if not windows:
        raise StageError(f"{WINDOWS} has no {TEST_CORPUS!r} windows: run ingest with test logs")
    missing = sorted(set(eval_ids) - {r["window_id"] for r in windows})
    if missing:
        raise StageError(f"{len(missing)} windows of {EVAL}/trajectories.safetensors (e.g. {missing[0]}) "
                         f"are not {TEST_CORPUS!r} windows of {WINDOWS}: data/eval is older than the "
                         "windows; re-run eval (dvc repro eval)")
    ade = {(r["method"], r["seed"], r["window_id"]): r[ADE]
           for r in pq.read_table(EVAL / "per_window.parquet", columns=["method", "seed", "window_id", ADE])
           .to_pylist()}
    topics = topic_map(p.ingest)
    table = ScenarioTable.load(p.ingest.scenario_table) if p.ingest.scenario_table else None
    # ingest records the log's file name; the file is under ingest.sources.test (in a shard directory).
    # reversed: the first file of a name in sorted order wins, as in ingest
    files = {path.name: str(path) for path in reversed(log_files(p.ingest.sources[TEST_CORPUS]))}
    by_log: dict[str, list[dict]] = defaultdict(list)
    for r in windows:
        name = Path(r["source_file"]).name
        if name not in files:
            raise StageError(f"{WINDOWS}: test log {name} is not under ingest.sources.test "
                             f"({p.ingest.sources[TEST_CORPUS]}): data/windows is older than the logs; "
                             "re-run ingest (dvc repro ingest)")
        by_log[files[name]].append(r)

    shutil.rmtree(paths.SCORE_MAPS, ignore_errors=True)  # maps of logs no longer scored must not linger
    paths.SCORE_MAPS.mkdir(parents=True)  # a DVC out, so there even when no log is synthetic
    rows, unscorable, incomplete, bad_plans, bad_windows, figure = [], [], [], [], [], []
    for path, log_windows in tqdm(sorted(by_log.items()), desc="score", unit="log"):
        try:
            loaded = load_log(path, topics, table, map_source=p.score.map, tracks=p.score.tracks,
                              world_maps=paths.SCORE_MAPS)
        except (LogError, SceneMissing) as e:
            reason = e.reason if isinstance(e, SceneMissing) else str(e)
            unscorable.append({"file": path, "scenario_id": log_windows[0]["scenario_id"],
                               "windows": len(log_windows), "reason": reason})
            continue
        if loaded.scene.missing:
            incomplete.append({"file": path, "scenario_id": log_windows[0]["scenario_id"],
                               "windows": len(log_windows), "missing": list(loaded.scene.missing)})
        for r in sorted(log_windows, key=lambda r: r["t0"]):
            if r["t0"] < loaded.scene.logged.articulation_from_t:
                bad_windows.append({"window_id": r["window_id"], "scenario_id": r["scenario_id"],
                                    "reason": "the trailer's articulation is estimated from the logged poses "
                                              f"and settles {loaded.scene.logged.articulation_from_t:.1f} s "
                                              "into the log (truckvla.scoring.tracks)"})
                continue
            j = eval_index.get(r["window_id"])
            window_plans = {} if j is None else {key: v[j] for key, v in plans.items()}
            for key in [k for k, plan in window_plans.items() if not np.isfinite(plan).all()]:
                del window_plans[key]  # a NaN plan cannot be driven: listed, not scored as 0 or 1
                bad_plans.append({"method": key[0], "seed": key[1], "window_id": r["window_id"],
                                  "reason": f"non-finite waypoints in {EVAL}/trajectories.safetensors"})
            result = score_window(loaded, r["t0"], np.reshape(r["history"], (-1, 3)),
                                  np.reshape(r["future"], (-1, 3)), window_plans, p.score)
            for key, s in result.scores.items():
                method, seed = (LOGGED, None) if key == LOGGED else key
                rows.append({"method": method, "seed": seed, "window_id": r["window_id"],
                             "scenario_id": r["scenario_id"], "family": r["family"], **s,
                             ADE: ade.get((method, seed, r["window_id"]), math.nan)})
            keys = [(m.name, seeds[0]) for m in FIGURE_METHODS if (m.name, seeds[0]) in result.rollouts]
            if keys:
                figure.append((r["window_id"], loaded.scene, result, keys))
    wall = time.perf_counter() - start
    OUT.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), OUT / "per_window.parquet")
    draw_footprints(figure, OUT / "footprints.png", p.score.figure_windows)
    payload = summarize(rows, unscorable, seeds, seeds_note, len(windows), wall)
    payload["incomplete"] = incomplete
    payload["unscorable_windows"] = bad_windows
    payload["unscorable_plans"] = bad_plans
    payload["protocol"]["numerics"] = numerics_applied()
    write_json(OUT / "metrics.json", payload)
    n_scored = payload["protocol"]["windows_scored"]
    print(f"score: {len(rows)} rollouts in {n_scored} windows ({len(unscorable)} logs unscorable, "
          f"{len(incomplete)} incomplete) in "
          f"{wall:.1f} s "
          f"({payload['windows_per_s']:.2f} windows/s, {payload['rollouts_per_s']:.1f} rollouts/s); "
          f"logged expert NC = DAC = 1 on {payload['sanity']['logged_nc_dac_rate']:.1%} of windows")
    for method, cells in payload["methods"].items():
        pdms = cells["all"]["pdms"]
        spread = f" +- {pdms['std']:.3f}" if pdms["std"] is not None else ""
        print(f"{method:26s} Truck-PDMS {pdms['mean']:.3f}{spread}")


if __name__ == "__main__":
    run(main)

