"""Best-of-16 sampling throughput: all candidates of a window in one batch vs loops over candidates.

With the `default` profile's expert (random weights: the cost does not depend on them) and contexts of
the embed cache's shape, K = sample_steps Euler steps, prints windows/s of
  batched        truckvla.flow.best_of: each window's 16 candidates in one batch, its context projected
                 once and shared by them inside the cross-attention (a few windows per batch);
  loop           the per-candidate loop: for each window, 16 separate single-candidate rollouts;
  naive loop     the same with the raw context tokens passed at every Euler step (re-projected each time);
  loop/windows   a loop over the 16 candidates with the windows batched (for reference);
the achieved GFLOP/s of each (analytic forward FLOPs) against the fp32 matmul peak, and the speed-up of
batched over the per-candidate loops (target >= 8x). Every figure is the best of --rounds rounds.

On a CPU the speed-up is bounded by compute: one candidate is already 64 action tokens, so the loop
runs its matmuls at a sizeable share of the peak, and batching can only lift that share to the roof
(printed as the "ceiling").

`--short` times 2 windows per batched call, 1 window in the loops and 1 round with no warm-up call, on
1 thread unless --threads (the same code and figures, noisier; the target is reported as in a full run).

Run: .venv/bin/python bench/sample.py [--windows 32] [--threads 2] [--rounds 3] [--short]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from truckvla.config import load_params
from truckvla.expert import ActionExpert
from truckvla.flow import best_of, euler_sample, tau_grid

CANDIDATES = 16
TARGET = 8.0


def best_time(fn, rounds: int, warm_up: bool = True) -> float:
    if warm_up:
        fn()
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def matmul_peak(rounds: int) -> float:
    best = 0.0
    for size in (512, 1024):
        a, b = torch.randn(size, size), torch.randn(size, size)
        best = max(
            best, 2 * size**3 * 8 / best_time(lambda a=a, b=b: [a @ b for _ in range(8)], rounds) / 1e9
        )
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--windows", type=int, default=32, help="windows per batched call")
    ap.add_argument("--threads", type=int, default=0, help="0 = all cores (--short: 1)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--short", action="store_true", help="2 windows, 1 round: a quick check that it runs")
    args = ap.parse_args()
    if args.short:
        args.windows, args.rounds, args.threads = 2, 1, args.threads or 1
    if args.threads:
        torch.set_num_threads(args.threads)
    params = load_params(Path(__file__).resolve().parents[1] / "params.yaml", profile="default")
    n_tokens, dim = 16 * params.embed.grid**2 + 16, params.embed.dim
    torch.manual_seed(0)
    expert = ActionExpert(params.expert, dim).eval()
    b, k = args.windows, params.expert.sample_steps
    z = torch.randn(b, n_tokens, dim)
    noise = torch.randn(b, CANDIDATES, 64, 2)
    loop_windows = 1 if args.short else 2  # enough to time the per-window cost of the loops

    def batched():
        best_of(expert, z, noise)

    def loop():
        for w in range(loop_windows):
            for j in range(CANDIDATES):
                euler_sample(expert, z[w : w + 1], noise[w : w + 1, j])

    def naive_loop():
        taus = tau_grid(k)
        for w in range(loop_windows):
            for j in range(CANDIDATES):
                x = noise[w : w + 1, j]
                for i in range(k):
                    x = x + (taus[i + 1] - taus[i]) * expert(x, taus[i], z[w : w + 1]).velocity

    def loop_window_batched():
        for j in range(CANDIDATES):
            euler_sample(expert, z, noise[:, j])

    flops_per_window = CANDIDATES * k * expert.flops_per_sample(n_tokens)
    warm = not args.short  # short: the single round is also the first call
    with torch.inference_mode():
        peak = matmul_peak(args.rounds)
        rates = {
            "batched": b / best_time(batched, args.rounds, warm),
            "loop": loop_windows / best_time(loop, args.rounds, warm),
            "naive loop": loop_windows / best_time(naive_loop, args.rounds, warm),
            "loop/windows": b / best_time(loop_window_batched, args.rounds, warm),
        }
        same = torch.allclose(
            best_of(expert, z[:2], noise[:2])[:, 3],
            euler_sample(expert, z[:2], noise[:2, 3]).actions,
            atol=1e-5,
        )
    print(
        f"torch {torch.__version__}, threads={torch.get_num_threads()}, expert d={params.expert.d_model} "
        f"layers={params.expert.n_layers}, K={k}, {CANDIDATES} candidates, context {n_tokens} x {dim}, "
        f"fp32 matmul peak {peak:.0f} GFLOP/s"
    )
    labels = {
        "batched": f"batched best-of-{CANDIDATES} (all candidates of a window per batch)",
        "loop": "per-candidate loop (1 rollout per call)",
        "naive loop": "naive per-candidate loop (context re-projected every step)",
        "loop/windows": f"loop over candidates, {b} windows batched",
    }
    for key, rate in rates.items():
        gflops = rate * flops_per_window / 1e9
        print(
            f"{labels[key]:<64}: {rate:7.2f} windows/s {gflops:6.1f} GFLOP/s ({gflops / peak:4.0%} of peak)"
        )
    loop_share = rates["loop"] * flops_per_window / 1e9 / peak
    for key in ("loop", "naive loop"):
        speedup = rates["batched"] / rates[key]
        print(
            f"batched vs {key}: {speedup:.1f}x "
            f"(target >= {TARGET:.0f}x: {'met' if speedup >= TARGET else 'NOT met'})"
        )
    print(
        f"ceiling on this machine (peak / the loop's GFLOP/s): {1 / loop_share:.1f}x; "
        f"batched equals a single-candidate rollout: {same}"
    )


if __name__ == "__main__":
    main()
