"""Best-of-16 sampling throughput: all candidates in one batch vs a Python loop over candidates.

With the `default` profile's expert (random weights: the cost does not depend on them) and contexts of
the embed cache's shape, K = sample_steps Euler steps, prints windows/s of
  batched      truckvla.flow.best_of: B windows x 16 candidates per batch, each context projected once
               and shared by its candidates inside the cross-attention;
  loop         the naive per-candidate loop: for each window, 16 separate single-candidate rollouts;
  loop/window  a loop over the 16 candidates with the windows batched (for reference);
and the speed-up of batched over the per-candidate loop (target >= 8x).

Run: .venv/bin/python bench/sample.py [--windows 64] [--threads 2]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from truckvla.config import load_params
from truckvla.expert import ActionExpert
from truckvla.flow import best_of, euler_sample

CANDIDATES = 16
TARGET = 8.0


def rate(fn, n_windows: int, min_s: float = 1.0) -> float:
    fn()
    reps, start = 0, time.perf_counter()
    while reps == 0 or time.perf_counter() - start < min_s:
        fn()
        reps += 1
    return reps * n_windows / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--windows", type=int, default=32, help="windows per batched call")
    ap.add_argument("--threads", type=int, default=0, help="0 = all cores")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    params = load_params(Path(__file__).resolve().parents[1] / "params.yaml", profile="default")
    n_tokens, dim = 16 * params.embed.grid**2 + 16, params.embed.dim
    torch.manual_seed(0)
    expert = ActionExpert(params.expert, dim).eval()
    b = args.windows
    z = torch.randn(b, n_tokens, dim)
    noise = torch.randn(b, CANDIDATES, 64, 2)

    def batched():
        best_of(expert, z, noise)

    def loop():
        for w in range(2):  # two windows are enough to time the per-window cost
            for j in range(CANDIDATES):
                euler_sample(expert, z[w : w + 1], noise[w : w + 1, j])

    def loop_window_batched():
        for j in range(CANDIDATES):
            euler_sample(expert, z, noise[:, j])

    with torch.inference_mode():
        r_batched = rate(batched, b)
        r_loop = rate(loop, 2)
        r_mid = rate(loop_window_batched, b)
        same = torch.allclose(
            best_of(expert, z[:2], noise[:2])[:, 3],
            euler_sample(expert, z[:2], noise[:2, 3]).actions,
            atol=1e-5,
        )
    print(
        f"torch {torch.__version__}, threads={torch.get_num_threads()}, expert d={params.expert.d_model} "
        f"layers={params.expert.n_layers}, K={params.expert.sample_steps}, {CANDIDATES} candidates, "
        f"context {n_tokens} x {dim}"
    )
    print(f"batched best-of-{CANDIDATES} ({b} windows x {CANDIDATES} per batch): {r_batched:8.1f} windows/s")
    print(f"per-candidate loop (1 rollout per call)           : {r_loop:8.1f} windows/s")
    print(f"loop over candidates, windows batched ({b})       : {r_mid:8.1f} windows/s")
    speedup = r_batched / r_loop
    print(
        f"batched vs per-candidate loop: {speedup:.1f}x "
        f"(target >= {TARGET:.0f}x: {'met' if speedup >= TARGET else 'NOT met'}); "
        f"batched equals a single-candidate rollout: {same}"
    )


if __name__ == "__main__":
    main()
