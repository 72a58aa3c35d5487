"""Throughput of the action-space maps T (encode) and D (decode), float32, batch 256, 2 threads.

`--short` times a tenth of the iterations on 1 thread (the same maps, batch and figures, noisier; robust
on busy shared cores) and reports the decoder floor without enforcing it.

Run: .venv/bin/python bench/actions.py [--short]
"""

from __future__ import annotations

import math
import sys
import time

import torch

from truckvla.actions import actions_to_trajectory, trajectory_to_actions
from truckvla.timebase import N_FUTURE

BATCH = 256
D_FLOOR = 20_000  # trajectories/s the decoder must sustain on a 2-core laptop


def _synthetic_futures(batch: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth futures from random constant-accel / constant-curvature arcs (not decoded by D)."""
    t = torch.arange(1, N_FUTURE + 1, dtype=torch.float64) * 0.1
    v0 = 5.0 + 20.0 * torch.rand(batch, 1, generator=generator, dtype=torch.float64)
    acc = 0.5 * torch.randn(batch, 1, generator=generator, dtype=torch.float64)
    curv = 0.005 * torch.randn(batch, 1, generator=generator, dtype=torch.float64)
    dist = (v0 * t + 0.5 * acc * t * t).clamp_min(0.0)
    yaw = curv * dist
    safe = torch.where(curv.abs() < 1e-9, torch.full_like(curv, 1e-9), curv)
    x = torch.where(curv.abs() < 1e-9, dist, torch.sin(yaw) / safe)
    y = torch.where(curv.abs() < 1e-9, torch.zeros_like(dist), (1.0 - torch.cos(yaw)) / safe)
    return torch.stack((x, y, yaw), -1).float(), v0.squeeze(-1).float()


def _rate(fn, n_iter: int, batch: int) -> float:
    for _ in range(max(5, n_iter // 10)):  # warm-up
        fn()
    start = time.perf_counter()
    for _ in range(n_iter):
        fn()
    return n_iter * batch / (time.perf_counter() - start)


def main() -> None:
    short = "--short" in sys.argv[1:]
    scale = 10 if short else 1
    torch.set_num_threads(1 if short else 2)
    gen = torch.Generator().manual_seed(0)
    future, v0 = _synthetic_futures(BATCH, gen)
    actions = trajectory_to_actions(future, v0)
    assert actions.dtype == torch.float32 and torch.isfinite(actions).all()

    with torch.no_grad():
        t_rate = _rate(lambda: trajectory_to_actions(future, v0), 100 // scale, BATCH)
        d_rate = _rate(lambda: actions_to_trajectory(actions, v0), 500 // scale, BATCH)
    act_grad = actions.clone().requires_grad_(True)

    def d_fwd_bwd() -> None:
        actions_to_trajectory(act_grad, v0).square().sum().backward()

    d_grad_rate = _rate(d_fwd_bwd, 300 // scale, BATCH)

    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, batch={BATCH}, float32")
    print(f"T trajectory_to_actions         : {t_rate:12,.0f} trajectories/s")
    print(f"D actions_to_trajectory         : {d_rate:12,.0f} trajectories/s  (floor {D_FLOOR:,})")
    print(f"D forward+backward              : {d_grad_rate:12,.0f} trajectories/s")
    if not math.isfinite(d_rate):
        raise SystemExit(f"D throughput {d_rate} is not finite")
    if short:
        print("(short mode: the floor is reported, not enforced)")
    elif d_rate < D_FLOOR:
        raise SystemExit(f"D throughput {d_rate:,.0f}/s is below the {D_FLOOR:,}/s floor")


if __name__ == "__main__":
    main()
