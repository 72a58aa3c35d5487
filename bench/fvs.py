"""Stage II cost: inference time per window of SFT vs FVS (and the final-action residual) sampling at K
steps, and FVS training steps/s with exact and with detached-state gradients.

Sizes come from params.yaml (`expert`, `fvs`; the `default` profile unless given). Weights are
random (the cost does not depend on them), the context is 80 tokens of width 128 like the default
embed cache. Each timing is the best of several interleaved rounds, so a busy shared CPU inflates
them less. Target: FVS adds <= 20 % to SFT sampling at K = 10.

`--short` takes 1 round, batches of 1 and 4 windows for inference and a training batch of 4 (the same
modules, rollouts and figures, noisier; the overhead target is reported, not a verdict on so little).

Run: .venv/bin/python bench/fvs.py [--profile default] [--threads 1] [--rounds 5] [--short]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from functools import partial

import torch

from truckvla.actions import actions_to_trajectory
from truckvla.config import load_params
from truckvla.expert import ActionExpert
from truckvla.flow import euler_sample
from truckvla.steer_training import freeze, steer_loss
from truckvla.steering import ARCHS, build_steering, far_sample, fvs_sample, n_trainable, steering_specs

CONTEXT = (80, 128)
TARGET_OVERHEAD = 0.20


def best_time(fn, rounds: int, reps: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t) / reps)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="default")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (fvs.train.threads is 1)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--short", action="store_true", help="1 round, small batches: a quick check")
    args = ap.parse_args()
    if args.short:
        args.rounds = 1
    torch.set_num_threads(args.threads)
    p = load_params("params.yaml", profile=args.profile)
    cfg = p.fvs
    torch.manual_seed(0)
    expert = freeze(ActionExpert(p.expert, CONTEXT[1]))
    steps = p.expert.sample_steps
    modules = {}
    for arch in ARCHS:
        size = asdict(cfg.mlp) if arch == "mlp" else asdict(cfg.transformer)
        fvs_spec, far_spec = steering_specs(arch, hidden_dim=p.expert.d_model, n_steps=steps,
                                            n_fourier=cfg.n_fourier, bound=cfg.far_bound, **size)
        for spec in (fvs_spec, far_spec):
            module = build_steering(spec).eval()
            with torch.no_grad():  # past the zero init (the cost is the same; the numbers are not trivial)
                module.out.weight.normal_(0, 0.01)
            modules[spec.name] = module
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, profile={args.profile}, "
          f"expert d_model={p.expert.d_model} ({expert.n_params()} parameters), K={steps}, "
          f"context {CONTEXT[0]}x{CONTEXT[1]}")
    for name, m in modules.items():
        print(f"  {name:16s} {n_trainable(m):7d} trainable parameters")

    print("\ninference per window (best of interleaved rounds):")
    for batch in (1, 4) if args.short else (1, 64):
        g = torch.Generator().manual_seed(1)
        ctx = torch.randn(batch, *CONTEXT, generator=g)
        noise = torch.randn(batch, expert.horizon, 2, generator=g)
        v0 = torch.full((batch,), 20.0)
        fns = {"sft": partial(_sample, expert, None, ctx, noise, v0, cfg.alpha)}
        fns.update({n: partial(_sample, expert, m, ctx, noise, v0, cfg.alpha) for n, m in modules.items()})
        reps = 5 if batch == 1 and not args.short else 1
        best = {n: float("inf") for n in fns}
        for _ in range(args.rounds):  # interleaved: every method sees the same CPU conditions
            for n, fn in fns.items():
                best[n] = min(best[n], best_time(fn, 1, reps))
        base = best["sft"]
        for n, t in best.items():
            over = n.startswith("fvs") and t / base - 1 > TARGET_OVERHEAD
            extra = "" if n == "sft" else f"  {100 * (t / base - 1):+6.1f} % vs sft"
            print(f"  batch {batch:3d}  {n:16s} {1000 * t / batch:8.2f} ms/window{extra}"
                  f"{'  OVER TARGET' if over else ''}")

    b = 4 if args.short else cfg.train.batch_size
    print(f"\ntraining steps/s (batch {b}: frozen + steered rollout, backward, AdamW):")
    g = torch.Generator().manual_seed(2)
    ctx = torch.randn(b, *CONTEXT, generator=g)
    x_star = 0.5 * torch.randn(b, expert.horizon, 2, generator=g)
    v0 = torch.full((b,), 20.0)
    future = actions_to_trajectory(x_star, v0)
    with torch.no_grad():
        memory = expert.encode_context(ctx)
    batch_data = (memory, x_star, v0, future, g)
    for name, module in modules.items():
        module.train()
        opt = torch.optim.AdamW(module.parameters(), lr=1e-4)
        for mode in (("exact", "detached") if name.startswith("fvs") else ("detached",)):
            rounds, reps = (1, 1) if args.short else (3, 2)
            t = best_time(partial(_train_step, expert, module, opt, cfg, mode, batch_data), rounds, reps)
            label = f"{mode} gradients" if name.startswith("fvs") else "frozen rollout"
            print(f"  {name:16s} {label:18s} {1 / t:7.2f} steps/s  ({1000 * t:7.1f} ms/step)")


@torch.no_grad()
def _sample(expert, module, ctx, noise, v0, alpha) -> None:
    if module is None:
        actions = euler_sample(expert, ctx, noise).actions
    elif module.spec.kind == "fvs":
        actions = fvs_sample(expert, module, ctx, noise, alpha=alpha).result.actions
    else:
        actions = far_sample(expert, module, ctx, noise)[0]
    actions_to_trajectory(actions, v0, check_finite=False)


def _train_step(expert, module, opt, cfg, mode, batch_data) -> None:
    memory, x_star, v0, future, g = batch_data
    noise = torch.randn(x_star.shape, generator=g)
    loss, _ = steer_loss(expert, module, memory, noise, x_star, v0, future, cfg, 1.0, mode)
    opt.zero_grad()
    loss.backward()
    opt.step()

if __name__ == "__main__":
    main()
