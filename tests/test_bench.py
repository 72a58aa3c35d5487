"""Every bench still runs: each `bench/*.py` in its short mode (`--short`: the same code paths on tiny
sizes), run as `make bench` runs it (`python bench/<name>.py` from the repository root, so the script's
own directory is on sys.path, not the root), must exit 0 and print its figures. A new bench is picked up
by the glob; until FIGURES names its figures it must at least print a rate (a number and a unit per
second).

PYTHONPATH is the repository root so that the scripts import this checkout's packages whatever the
venv's editable install points at.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCHES = sorted(p.stem for p in (REPO / "bench").glob("*.py"))
TIMEOUT_S = 600  # a short mode takes seconds to a minute; a loaded shared 2-core host is slower

NUM = r"[-+]?\d[\d,]*(?:\.\d+)?"
RATE = rf"{NUM} ?\S+/s\b"  # the fallback for a bench not listed below
# bench -> the figures it must print, each a regex of a label and its measured number with its unit
FIGURES: dict[str, tuple[str, ...]] = {
    "actions": (rf"T trajectory_to_actions\s+: +{NUM} trajectories/s",
                rf"D actions_to_trajectory\s+: +{NUM} trajectories/s",
                rf"D forward\+backward\s+: +{NUM} trajectories/s"),
    "closed_loop": (rf"\nmodel +{NUM} +{NUM} ", rf"\nctrv +{NUM} +{NUM} ", r"ticks/s",
                    rf"closed_loop stage, default profile: .* = {NUM} s per scenario on one core; "
                    rf"about {NUM} min on \d+ workers"),
    "embed": (rf"BN folded, OpenVINO, 16/forward +{NUM} +{NUM}",
              rf"2 workers x 1 thread: +{NUM} images/s +{NUM} windows/s",
              r"re-run with nothing new: 0 embedded, 0 backbone calls",
              rf"on disk {NUM} KB/window in shards", rf"random batches of 32: {NUM} windows/s"),
    "fvs": (rf"batch +1 +sft +{NUM} ms/window", rf"fvs-mlp +{NUM} ms/window +{NUM} % vs sft",
            rf"fvs-mlp +exact gradients +{NUM} steps/s", rf"far-mlp +frozen rollout +{NUM} steps/s"),
    "host": (rf"host: .+; 1-thread fp32 matmul {NUM} GFLOP/s",),
    "ingest": (rf"ingest, 1 process, foxglove *: +{NUM} windows/s +{NUM} MB/s",
               rf"ingest, 1 process, ROS 2[^:\n]*: +{NUM} windows/s +{NUM} MB/s +\(\d+ windows; "
               rf"{NUM}x foxglove",
               rf"ingest, \d+ processes, foxglove: +{NUM} windows/s +{NUM} MB/s"),
    "render": (rf"render only +: +{NUM} images/s", rf"render \+ JPEG +: +{NUM} images/s",
               rf"MCAP write / read +: +{NUM} ms / {NUM} ms"),
    "sample": (rf"batched best-of-16 .*: +{NUM} windows/s +{NUM} GFLOP/s",
               rf"per-candidate loop .*: +{NUM} windows/s", rf"batched vs loop: {NUM}x",
               r"batched equals a single-candidate rollout: True"),
    "score": (rf"tracking {NUM} ms \+ scoring {NUM} ms per rollout", rf"{NUM} rollouts/s",
              rf"{NUM} ms per rollout \(budget"),
    "shards": (rf"synth@0: +\d+ scenarios +{NUM} s +{NUM} scenarios/s +{NUM} images/s",
               rf"step synth: {NUM} s wall", rf"paper profile: \d+ scenarios .*synth {NUM} h"),
    "train": (rf"measured fp32 matmul peak .*: {NUM} GFLOP/s",
              rf"chosen d=\d+ .*: +{NUM} steps/s +{NUM} samples/s +{NUM} ms/step +{NUM} GFLOP/s",
              rf"validation, \d+ windows x K=\d+ Euler steps: {NUM} s", rf"peak memory \(RSS\): {NUM} MB"),
    "world": (rf"truck +construction +{NUM} +{NUM} +{NUM}", rf"slowest cell: {NUM} ms per scenario",
              rf"synth per scenario .*: {NUM} scenarios/s, {NUM} rendered images/s"),
}


def test_every_bench_has_its_figures_listed():
    """FIGURES names no bench that is gone (a renamed bench keeps its checks)."""
    assert set(FIGURES) <= set(BENCHES), sorted(set(FIGURES) - set(BENCHES))


@pytest.mark.slow
@pytest.mark.parametrize("name", BENCHES)
def test_bench_short_mode_runs_and_prints_its_figures(name):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    start = time.perf_counter()
    try:
        done = subprocess.run([sys.executable, f"bench/{name}.py", "--short"], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"bench/{name}.py --short ran past {TIMEOUT_S} s; its output:\n{e.stdout}\n{e.stderr}")
    seconds = time.perf_counter() - start
    print(f"bench/{name}.py --short: {seconds:.1f} s")
    output = f"{done.stdout}\n{done.stderr[-4000:]}"
    assert done.returncode == 0, f"bench/{name}.py --short exited {done.returncode}:\n{output}"
    for figure in FIGURES.get(name, (RATE,)):
        assert re.search(figure, done.stdout), f"bench/{name}.py --short printed no /{figure}/:\n{output}"
