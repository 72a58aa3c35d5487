"""Training throughput of the action expert (the SFT hot path) against this machine's matmul peak.

Runs the real training loop (truckvla.training.train_expert: fused AdamW, schedule, clipping, seeded
batches and noise) with the `default` profile's expert and `sft.train` batch size on synthetic
windows and contexts of the embed cache's shape (n_tokens x dim from params `embed`), and prints
steps/s, samples/s, the achieved GFLOP/s (analytic matmul + attention FLOPs, training = 3 x forward;
torch's FlopCounterMode agrees on the matmuls but does not count CPU attention) as a share of the
measured fp32 matmul peak at the same thread count, one validation pass, and the peak memory.
`--sizes` also times other expert sizes (the table behind the choice in params.yaml).

Every figure is the best of `--rounds` interleaved rounds, so a machine shared with other work
still gives its unloaded numbers as long as it has some quiet seconds.

`--device cuda` (and `--amp`) times the same loop on a GPU against that GPU's fp32 matmul peak.

`--short` times 2 steps per round, 1 round, on 40 synthetic windows (the same loop and figures, noisier),
and validates 16 windows once.

Run: .venv/bin/python bench/train.py [--steps 20] [--rounds 5] [--threads N] [--batch N] [--sizes]
                                     [--device cpu|cuda|cuda:N] [--amp] [--short]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import tempfile
import time
from pathlib import Path

import torch
from host import matmul_gflops  # bench/host.py: the script's own directory is on sys.path

from truckvla.actions import actions_to_trajectory
from truckvla.config import ExpertConfig, load_params
from truckvla.contexts import TensorContexts
from truckvla.datasets import window_set_from_rows
from truckvla.device import describe, torch_device
from truckvla.expert import ActionExpert
from truckvla.training import train_expert, validate

TARGET_SHARE = 0.40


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


def seconds_per_step(cfg: ExpertConfig, train_cfg, windows, contexts, steps: int, device="cpu",
                     amp: bool = False) -> float:
    """One timing round: `steps` updates of the real loop (validation excluded: TrainResult.train_s)."""
    torch.manual_seed(0)
    expert = ActionExpert(cfg, contexts.dim)
    run_cfg = dataclasses.replace(  # val_early: the params' early validations lie past these few steps
        train_cfg, steps=steps, warmup_steps=1, val_every=10**9, val_early=(), checkpoint_every=10**9,
        ema_decay=0.0,
    )
    train, val = (
        windows.subset(range(len(windows) - 8)),
        windows.subset(range(len(windows) - 8, len(windows))),
    )
    with tempfile.TemporaryDirectory() as tmp:
        result = train_expert(expert, train, val, contexts, run_cfg, tmp + "/r", progress=False,
                              device=device, amp=amp)
    return result.train_s / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=20, help="updates per timing round")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the best is reported")
    ap.add_argument(
        "--threads", type=int, default=0, help="0 = the profile's sft.train.threads (0 = all cores)"
    )
    ap.add_argument("--batch", type=int, default=0, help="0 = the default profile's sft.train.batch_size")
    ap.add_argument("--sizes", action="store_true", help="also time other expert sizes")
    ap.add_argument("--device", default="cpu", help="auto | cpu | cuda | cuda:N (compute.device)")
    ap.add_argument("--amp", action="store_true", help="bf16 autocast on CUDA (compute.amp)")
    ap.add_argument("--short", action="store_true", help="2 steps, 1 round, 40 windows: a quick check")
    args = ap.parse_args()
    if args.short:
        args.steps, args.rounds = 2, 1
    device = torch_device(args.device)

    params = load_params(Path(__file__).resolve().parents[1] / "params.yaml", profile="default")
    train_cfg = params.sft.train
    threads = args.threads or train_cfg.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    train_cfg = dataclasses.replace(train_cfg, threads=threads, batch_size=args.batch or train_cfg.batch_size)
    n_tokens = 16 * params.embed.grid**2 + 16
    dim = params.embed.dim
    windows, contexts = synthetic(40 if args.short else 512, n_tokens, dim)

    configs = [params.expert]
    if args.sizes:
        e = params.expert
        configs += [
            dataclasses.replace(e, chunk=1),  # a token per waypoint (the chunk's speed-up)
            dataclasses.replace(e, chunk=2),
            dataclasses.replace(e, n_layers=3),
            dataclasses.replace(e, n_layers=4),
            dataclasses.replace(e, d_model=96),
            dataclasses.replace(e, d_model=192, n_layers=3),
            dataclasses.replace(e, d_model=256, n_layers=4),
        ]
    best = [float("inf")] * len(configs)
    peak = 0.0
    seconds_per_step(configs[0], train_cfg, windows, contexts, 3, device, args.amp)  # warm-up
    for _ in range(args.rounds):
        peak = max([peak] + [matmul_gflops(s, device=device) for s in (512, 1024, 2048)])
        for i, cfg in enumerate(configs):
            best[i] = min(best[i], seconds_per_step(cfg, train_cfg, windows, contexts, args.steps, device,
                                                    args.amp))

    print(
        f"torch {torch.__version__}, device {describe(device)}, threads={threads}, context {n_tokens} "
        f"tokens x {dim}, {'bf16 autocast' if args.amp and device.type == 'cuda' else 'float32'}, "
        f"best of {args.rounds} rounds of {args.steps} steps"
    )
    print(f"measured fp32 matmul peak (512/1024/2048 square GEMMs): {peak:.1f} GFLOP/s")
    b = train_cfg.batch_size
    chosen_share = 0.0
    for i, (cfg, sec) in enumerate(zip(configs, best, strict=True)):
        expert = ActionExpert(cfg, dim)
        gflops = 3 * expert.flops_per_sample(n_tokens) * b / sec / 1e9
        tag = "chosen" if i == 0 else "      "
        if i == 0:
            chosen_share = gflops / peak
        print(
            f"{tag} d={cfg.d_model} layers={cfg.n_layers} heads={cfg.n_heads} ffn={cfg.ffn_mult}x "
            f"chunk={cfg.chunk} "
            f"params={expert.n_params() / 1e6:.2f}M batch={b}: {1 / sec:6.2f} steps/s "
            f"{b / sec:6.0f} samples/s "
            f"{sec * 1e3:6.1f} ms/step {gflops:6.1f} GFLOP/s = {gflops / peak:5.1%} of peak; "
            f"{train_cfg.steps} steps = {train_cfg.steps * sec:5.1f} s"
        )
    torch.manual_seed(0)
    expert = ActionExpert(params.expert, dim).to(device)
    val = windows.subset(range(16 if args.short else 100))
    val_s = float("inf")
    for _ in range(1 if args.short else 3):
        start = time.perf_counter()
        validate(expert, val, contexts, seed=0)
        val_s = min(val_s, time.perf_counter() - start)
    print(f"validation, {len(val)} windows x K={params.expert.sample_steps} Euler steps: {val_s:.2f} s")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory (RSS): {rss:.0f} MB")
    ok = chosen_share >= TARGET_SHARE
    print(f"target >= {TARGET_SHARE:.0%} of peak at the default batch size: {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
