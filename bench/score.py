"""Throughput of the score stage's per-window work, one thread: load a log's scene, then for each
window track and score the logged future plus N extra plans (here: the logged future shifted 1 m
sideways, standing in for a model's plan), with the time split into tracking and scoring.

The default study scores 130 test windows x (1 logged + 1 CTRV + 10 models x 5 seeds) = ~5,400 rollouts
inside the issue's 5-minute budget on 2 shared cores, so one rollout must take well under 50 ms.
The host (its CPU, torch's kernel set, 1-thread fp32 matmul GFLOP/s: bench/host.py) is printed too.

`--short` scores one log's windows with 1 extra plan each (the same code; fewer rollouts to average).

Run: .venv/bin/python bench/score.py [n_logs] [plans_per_window] [--short]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from host import host_line  # bench/host.py: the script's own directory is on sys.path

from stages.lib import paths
from truckvla.config import load_params
from truckvla.logs.files import log_files
from truckvla.logs.windows import interpolate_poses, make_windows
from truckvla.scoring.planning_score import score_rollout, window_scene
from truckvla.scoring.tracker import initial_state, local_to_world, track
from truckvla.scoring.windows import load_log
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate

BUDGET_S = 0.05  # per rollout (tracking + scoring)


def test_logs(n: int) -> list[Path]:
    """The study's test logs when they exist, else n freshly simulated ones (the test corpus' kind)."""
    found = log_files(paths.SYNTH / "test")[:n]
    if found:
        return found
    root = Path(tempfile.mkdtemp())
    out = []
    for spec in scenario_specs("bench", {"construction": n - n // 2, "accident": n // 2}, "truck", 12.0, 5):
        drive = simulate(spec)
        rig = CameraRig.for_vehicle("truck", width=64, height=48)
        out.append(write_drive_mcap(drive, render_drive_jpeg(drive, rig), root / f"{spec.scenario_id}.mcap",
                                    pose_jitter_s=0.003, rig=rig))
    return out


def main() -> None:
    short = "--short" in sys.argv[1:]
    argv = [a for a in sys.argv[1:] if a != "--short"]
    n_logs = int(argv[0]) if argv else 1 if short else 6
    n_plans = int(argv[1]) if len(argv) > 1 else 1 if short else 10
    p = load_params()
    cfg = p.score
    print(host_line(0.1 if short else 0.4))
    t_load = t_track = t_score = 0.0
    windows = rollouts = 0
    for path in test_logs(n_logs):
        start = time.perf_counter()
        loaded = load_log(path)
        rows = make_windows(loaded.log, p.ingest.window, "test", dict(p.ingest.topics.cameras)).rows
        t_load += time.perf_counter() - start
        for row in rows:
            history, future = (np.reshape(row[k], (-1, 3)) for k in ("history", "future"))
            origin = interpolate_poses(loaded.log.pose_t, loaded.log.pose, np.array([row["t0"]]))[0]
            init = initial_state(history, origin, loaded.scene.logged.hitch_angle(row["t0"]))
            ws = window_scene(loaded.scene, row["t0"], len(future), origin[:2])
            plans = [future] + [future + np.array([0.0, 1.0, 0.0])] * n_plans
            for plan in plans:
                start = time.perf_counter()
                rollout = track(local_to_world(plan, origin), init, cfg.tracker)
                t_track += time.perf_counter() - start
                start = time.perf_counter()
                score_rollout(rollout, ws, cfg, None)
                t_score += time.perf_counter() - start
                rollouts += 1
            windows += 1
    per = (t_track + t_score) / rollouts
    print(f"{windows} windows, {rollouts} rollouts: scene load {t_load / windows * 1e3:.1f} ms/window, "
          f"tracking {t_track / rollouts * 1e3:.1f} ms + scoring {t_score / rollouts * 1e3:.1f} ms "
          "per rollout")
    total = t_load + t_track + t_score
    verdict = "ok" if per < BUDGET_S else "OVER"
    print(f"{windows / total:.2f} windows/s, {rollouts / total:.1f} rollouts/s at {n_plans + 1} plans per "
          f"window; {per * 1e3:.1f} ms per rollout (budget {BUDGET_S * 1e3:.0f} ms): {verdict}")


if __name__ == "__main__":
    main()
