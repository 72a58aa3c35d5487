"""Training throughput of the action expert (the SFT hot path) against this machine's matmul peak.

Runs the real training loop (truckvla.training.train_expert: AdamW, schedule, clipping, seeded
batches) with the `default` profile's expert and `sft.train` batch size on synthetic windows and
contexts of the embed cache's shape (n_tokens x dim from params `embed`), and prints steps/s,
samples/s, the achieved GFLOP/s (analytic matmul + attention FLOPs, training = 3 x forward) as a
share of the measured fp32 matmul peak, one validation pass, and the process's peak memory.
`--sizes` also times other expert sizes (the table behind the choice in params.yaml).

Run: .venv/bin/python bench/train.py [--steps 60] [--threads 2] [--batch N] [--sizes]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import tempfile
import time
from pathlib import Path

import torch

from truckvla.actions import actions_to_trajectory
from truckvla.config import ExpertConfig, load_params
from truckvla.datasets import window_set_from_rows
from truckvla.expert import ActionExpert
from truckvla.training import TensorContexts, train_expert, validate

TARGET_SHARE = 0.40


def matmul_peak_gflops(threads: int, seconds: float = 2.0) -> float:
    """Best fp32 GEMM rate over a few square sizes (GFLOP/s): the machine's practical peak."""
    torch.set_num_threads(threads)
    best = 0.0
    for size in (512, 1024, 2048):
        a, b = torch.randn(size, size), torch.randn(size, size)
        for _ in range(2):
            a @ b
        reps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds / 3:
            a @ b
            reps += 1
        best = max(best, 2 * size**3 * reps / (time.perf_counter() - start) / 1e9)
    return best


def synthetic(n: int, n_tokens: int, dim: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    v0 = 8 + 16 * torch.rand(n, generator=g)
    norm = torch.randn(n, 1, 2, generator=g).expand(n, 64, 2).contiguous() * 0.5
    future = actions_to_trajectory(norm, v0)
    t = torch.arange(-15, 1) * 0.1
    history = torch.stack((v0[:, None] * t, torch.zeros(n, 16), torch.zeros(n, 16)), -1)
    rows = [
        {
            "window_id": f"w{i:05d}",
            "scenario_id": f"s{i // 5:04d}",
            "corpus": "c",
            "family": "general",
            "vehicle": "truck",
            "t0": 0.0,
            "history": history[i].flatten().tolist(),
            "future": future[i].flatten().tolist(),
        }
        for i in range(n)
    ]
    windows = window_set_from_rows(rows)
    return windows, TensorContexts(windows.window_ids, torch.randn(n, n_tokens, dim, generator=g))


def time_training(cfg: ExpertConfig, train_cfg, windows, contexts, steps: int) -> tuple[float, ActionExpert]:
    torch.manual_seed(0)
    expert = ActionExpert(cfg, contexts.dim)
    run_cfg = dataclasses.replace(
        train_cfg,
        steps=steps,
        warmup_steps=min(train_cfg.warmup_steps, steps - 1),
        val_every=10**9,
        checkpoint_every=10**9,
    )
    train, val = (
        windows.subset(range(len(windows) - 64)),
        windows.subset(range(len(windows) - 64, len(windows))),
    )
    with tempfile.TemporaryDirectory() as tmp:
        warm = dataclasses.replace(run_cfg, steps=5, warmup_steps=1)
        train_expert(ActionExpert(cfg, contexts.dim), train, val, contexts, warm, tmp + "/w", progress=False)
        result = train_expert(expert, train, val, contexts, run_cfg, tmp + "/r", progress=False)
    return result.train_s / steps, expert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument(
        "--threads", type=int, default=0, help="0 = the profile's sft.train.threads (0 = all cores)"
    )
    ap.add_argument("--batch", type=int, default=0, help="0 = the default profile's sft.train.batch_size")
    ap.add_argument("--sizes", action="store_true", help="also time other expert sizes")
    args = ap.parse_args()

    params = load_params(Path(__file__).resolve().parents[1] / "params.yaml", profile="default")
    train_cfg = params.sft.train
    threads = args.threads or train_cfg.threads or torch.get_num_threads()
    train_cfg = dataclasses.replace(train_cfg, threads=threads, batch_size=args.batch or train_cfg.batch_size)
    n_tokens = 16 * params.embed.grid**2 + 16
    dim = params.embed.dim
    windows, contexts = synthetic(1024, n_tokens, dim)
    peak = matmul_peak_gflops(threads)

    print(f"torch {torch.__version__}, threads={threads}, context {n_tokens} tokens x {dim}, float32")
    print(f"measured fp32 matmul peak: {peak:.1f} GFLOP/s")
    configs = [params.expert]
    if args.sizes:
        e = params.expert
        configs += [
            dataclasses.replace(e, n_layers=3),
            dataclasses.replace(e, n_layers=4),
            dataclasses.replace(e, d_model=192, n_layers=3),
            dataclasses.replace(e, d_model=256, n_layers=4),
            dataclasses.replace(e, d_model=96, n_layers=2),
        ]
    for i, cfg in enumerate(configs):
        sec, expert = time_training(cfg, train_cfg, windows, contexts, args.steps)
        b = train_cfg.batch_size
        flops = 3 * expert.flops_per_sample(n_tokens) * b
        gflops = flops / sec / 1e9
        tag = "chosen" if i == 0 else "      "
        print(
            f"{tag} d={cfg.d_model} layers={cfg.n_layers} heads={cfg.n_heads} ffn={cfg.ffn_mult}x "
            f"params={expert.n_params() / 1e6:.2f}M batch={b}: {1 / sec:6.2f} steps/s "
            f"{b / sec:7.0f} samples/s "
            f"{sec * 1e3:6.1f} ms/step {gflops:6.1f} GFLOP/s = {gflops / peak:5.1%} of peak; "
            f"{train_cfg.steps} steps = {train_cfg.steps * sec:5.1f} s"
        )
        if i == 0:
            chosen = (gflops, expert)
    gflops, expert = chosen
    val = windows.subset(range(len(windows) - 100, len(windows)))
    start = time.perf_counter()
    validate(expert, val, contexts, seed=0)
    val_s = time.perf_counter() - start
    print(f"validation, {len(val)} windows x K={params.expert.sample_steps} Euler steps: {val_s:.2f} s")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory (RSS): {rss:.0f} MB")
    ok = gflops / peak >= TARGET_SHARE
    print(f"target >= {TARGET_SHARE:.0%} of peak at the default batch size: {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
