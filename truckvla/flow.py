"""Conditional flow matching: the training loss and the Euler sampler (with the steering hook).

Conventions (docs/protocol.md#flow-matching, the paper's L_SFT)
----------------------------------------------------------------
* interpolant ``x_tau = tau x* + (1 - tau) x_0`` with ``x_0 = expert.source(eps) = prior + s eps``,
  ``eps ~ N(0, I)`` (truckvla.expert "FLOW SPACE"; prior 0 and s 1 give the plain flow); target
  velocity ``x* - x_0``; the loss is the mean squared error over the ``[N, 64, 2]`` actions, divided
  by ``s`` (the standardized space);
* training flow time ``tau = 0.999 (1 - u)`` with ``u ~ Beta(a, 1)``: ``a = 1.5`` (pi0's schedule, the
  default) puts more weight on the noisy end, a larger ``a`` more still, ``a = 1`` is uniform.
  Beta(a, 1) has CDF ``u^a``, so it is drawn exactly by inversion from a seeded uniform
  (``torch.Generator`` friendly);
* sampling: ``x_0 = expert.source(noise)`` from the given noise, ``K`` Euler steps on the even grid
  ``tau_k = k / K``:
  ``x_{k+1} = x_k + dtau_k (v_k + dv_k)``, ``v_k = v_phi(x_k, tau_k, z)``, where ``dv_k`` is the
  optional ``correction(x_k, v_k, h_k, tau_k, k)`` hook (0 without one). FVS passes a hook that
  returns ``alpha * A(x_k, v_k, h_k, tau_k, k)``.

Everything here is differentiable; wrap calls in ``torch.no_grad()`` for plain inference.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from truckvla.device import randn
from truckvla.expert import ActionExpert, ContextMemory

TAU_MAX = 0.999
TAU_BETA = 1.5  # u ~ Beta(1.5, 1): pi0's training flow-time schedule
Correction = Callable[[Tensor, Tensor, Tensor, Tensor, int], Tensor]

__all__ = [
    "TAU_BETA",
    "TAU_MAX",
    "SampleResult",
    "best_of",
    "cfm_loss",
    "euler_sample",
    "interpolate",
    "sample_tau",
    "tau_grid",
]


def sample_tau(
    n: int,
    generator: torch.Generator | None = None,
    beta: float = TAU_BETA,
    device: torch.device | str = "cpu",
) -> Tensor:
    """n training flow times: 0.999 (1 - u), u ~ Beta(beta, 1) by the inverse CDF u = U^(1 / beta)."""
    if not beta > 0:
        raise ValueError(f"tau beta must be > 0 (1 = uniform flow times), got {beta!r}")
    uni = torch.rand(n, generator=generator).to(device)  # drawn on the CPU: the same taus on every device
    return TAU_MAX * (1.0 - uni.pow(1.0 / beta))


def interpolate(x_star: Tensor, eps: Tensor, tau: Tensor) -> tuple[Tensor, Tensor]:
    """(x_tau, target velocity) for actions x* [N, T, 2], noise eps like x*, flow time tau [N]."""
    t = tau.view(-1, *([1] * (x_star.dim() - 1)))
    return t * x_star + (1.0 - t) * eps, x_star - eps


def cfm_loss(
    expert: ActionExpert,
    x_star: Tensor,
    context: Tensor | ContextMemory,
    *,
    eps: Tensor | None = None,
    tau: Tensor | None = None,
    generator: torch.Generator | None = None,
    tau_beta: float = TAU_BETA,
) -> Tensor:
    """The conditional flow-matching MSE. Noise and flow time are drawn from `generator` unless given."""
    n = x_star.shape[0]
    if eps is None:
        eps = randn(x_star.shape, generator, x_star.device, x_star.dtype)
    if tau is None:
        tau = sample_tau(n, generator, tau_beta, device=x_star.device).to(x_star.dtype)
    memory = context if isinstance(context, ContextMemory) else expert.encode_context(context)
    x_tau, target = interpolate(x_star, expert.source(eps, memory), tau)
    velocity = expert(x_tau, tau, memory).velocity
    return ((velocity - target) / expert.flow_scale).square().mean()


def tau_grid(steps: int, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> Tensor:
    """The even flow-time grid tau_0 = 0 < ... < tau_K = 1, [K + 1]."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return torch.linspace(0.0, 1.0, steps + 1, device=device, dtype=dtype)


class SampleResult(NamedTuple):
    """An Euler rollout. ``actions`` is x_K; the stacks are there when ``return_all`` was set."""

    actions: Tensor  # x_K [N, 64, 2]
    xs: Tensor | None  # [K + 1, N, 64, 2]: x_0 (expert.source(noise)) .. x_K
    velocities: Tensor | None  # [K, N, 64, 2]: the expert's v_k (before any correction)
    hidden: Tensor | None  # [K, N, 64, d]: the expert's final hidden states h_k
    corrections: Tensor | None  # [K, N, 64, 2]: the hook's dv_k (None without a hook)
    taus: Tensor  # [K + 1] the grid


def euler_sample(
    expert: ActionExpert,
    context: Tensor | ContextMemory,
    noise: Tensor,
    *,
    steps: int | None = None,
    correction: Correction | None = None,
    return_all: bool = False,
    expert_grad: bool = True,
) -> SampleResult:
    """Integrate the expert's flow from `noise` x_0 [N, 64, 2] over tau in [0, 1] with K Euler steps.

    `context` is [B, M, C] tokens or a ContextMemory with N a multiple of B (candidates of a window
    are consecutive rows). `steps` defaults to the expert's ``sample_steps``. `correction`, if given,
    is called as ``correction(x_k, v_k, h_k, tau_k, k)`` with ``tau_k`` a 0-d tensor and returns
    ``dv_k`` (same shape as v_k), added to the velocity: ``x_{k+1} = x_k + dtau_k (v_k + dv_k)``.
    ``expert_grad=False`` evaluates the expert without autograd at a detached x_k (the cheap
    "detached-state" variant for steering training: gradients still flow through the x_k path and
    the hook, not through the expert's Jacobian).
    """
    steps = expert.cfg.sample_steps if steps is None else steps
    memory = context if isinstance(context, ContextMemory) else expert.encode_context(context)
    taus = tau_grid(steps, device=noise.device, dtype=noise.dtype)
    need_hidden = return_all or correction is not None
    x = expert.source(noise, memory)
    xs, vs, hs, dvs = [x], [], [], []
    for k in range(steps):
        tau_k = taus[k]
        if expert_grad:
            out = expert(x, tau_k, memory, return_hidden=need_hidden)
        else:
            with torch.no_grad():
                out = expert(x.detach(), tau_k, memory, return_hidden=need_hidden)
        v = out.velocity
        dtau = taus[k + 1] - tau_k
        if correction is not None:
            dv = correction(x, v, out.hidden, tau_k, k)
            x = x + dtau * (v + dv)
            dvs.append(dv)
        else:
            x = x + dtau * v
        if return_all:
            xs.append(x)
            vs.append(v)
            hs.append(out.hidden)
    if not return_all:
        return SampleResult(x, None, None, None, None, taus)
    return SampleResult(
        x, torch.stack(xs), torch.stack(vs), torch.stack(hs), torch.stack(dvs) if dvs else None, taus
    )


BEST_OF_ROWS = 64  # rollouts per batch of best_of: ~4k action tokens keep the activations in cache on a CPU


def best_of(
    expert: ActionExpert,
    context: Tensor | ContextMemory,
    noise: Tensor,
    *,
    steps: int | None = None,
    correction: Correction | None = None,
    max_rows: int = BEST_OF_ROWS,
) -> Tensor:
    """Candidate actions [B, G, 64, 2] from noise [B, G, 64, 2]: every window's G candidates are one
    batch (its context projected once and shared by them inside the cross-attention: the repeated-
    context result without copying it). No Python loop over candidates; windows are taken
    max(1, max_rows // G) at a time (measured fastest on CPU, see bench/sample.py)."""
    if noise.dim() != 4:
        raise ValueError(f"noise must be [B, G, 64, 2], got {tuple(noise.shape)}")
    b, g = noise.shape[:2]
    memory = context if isinstance(context, ContextMemory) else expert.encode_context(context)
    if memory.batch != b:
        raise ValueError(f"noise has {b} windows but the context has {memory.batch}")
    per = max(1, max_rows // g)
    outs = []
    for start in range(0, b, per):
        part = memory.rows(start, start + per)
        chunk = noise[start : start + per]
        out = euler_sample(
            expert, part, chunk.reshape(-1, *noise.shape[2:]), steps=steps, correction=correction
        )
        outs.append(out.actions.view(chunk.shape))
    return torch.cat(outs) if len(outs) > 1 else outs[0]
