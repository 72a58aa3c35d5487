"""Flow matching: the interpolant and loss, the tau distributions, the Euler sampler, its hook, best-of-K."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from truckvla.config import ExpertConfig
from truckvla.expert import ActionExpert, ContextMemory, ExpertOutput
from truckvla.flow import (
    TAU_BETA,
    TAU_MAX,
    best_of,
    cfm_loss,
    euler_sample,
    interpolate,
    sample_tau,
    tau_grid,
)

CFG = ExpertConfig(d_model=32, n_layers=1, n_heads=4, ffn_mult=2, n_fourier=4, sample_steps=10)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny models (tests/conftest.py)


def tiny(seed: int = 0) -> ActionExpert:
    torch.manual_seed(seed)
    return ActionExpert(CFG, 8).eval()


def data(n: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 64, 2, generator=g), torch.randn(n, 6, 8, generator=g)


class PointMassOracle(nn.Module):
    """The exact CFM velocity field for a single target x*: v(x, tau) = (x* - x) / (1 - tau)."""

    def __init__(self, target: torch.Tensor, steps: int = 10):
        super().__init__()
        self.target = target
        self.cfg = ExpertConfig(8, 1, 1, 1, 1, steps)
        self.flow_scale = torch.ones(target.shape[-2:])

    def encode_context(self, context):
        return ContextMemory(((context, context),), torch.zeros(context.shape[0], *self.target.shape[-2:]))

    def source(self, noise, memory):
        return noise

    def forward(self, x, tau, memory, return_hidden=False):
        v = (self.target - x) / (1.0 - tau)
        return ExpertOutput(v, x * 0 + 1 if return_hidden else None)


def test_interpolant_endpoints_and_target_velocity():
    x_star, _ = data()
    eps = torch.randn_like(x_star)
    x0, target = interpolate(x_star, eps, torch.zeros(4))
    x1, _ = interpolate(x_star, eps, torch.ones(4))
    assert torch.equal(x0, eps) and torch.equal(x1, x_star) and torch.equal(target, x_star - eps)
    mid, _ = interpolate(x_star, eps, torch.full((4,), 0.25))
    torch.testing.assert_close(mid, 0.25 * x_star + 0.75 * eps)


def test_tau_follows_0999_times_one_minus_beta_a_1_with_pi0s_a_15_by_default():
    g = torch.Generator().manual_seed(0)
    tau = sample_tau(200_000, g)
    assert tau.min() >= 0 and tau.max() <= TAU_MAX
    # P(tau <= t) = 1 - (1 - t / 0.999)^a ; u ~ Beta(a, 1) has mean a / (a + 1) -> tau mean 0.999 / (a + 1)
    for a in (TAU_BETA, 3.0):
        tau = sample_tau(200_000, g, beta=a)
        for t in (0.1, 0.3, 0.5, 0.8):
            expected = 1 - (1 - t / TAU_MAX) ** a
            assert abs(float((tau <= t).float().mean()) - expected) < 0.005
        assert abs(float(tau.mean()) - TAU_MAX / (a + 1)) < 0.003
    uni = sample_tau(200_000, g, beta=1.0)
    assert (
        abs(float(uni.mean()) - TAU_MAX / 2) < 0.003
        and abs(float((uni <= 0.3).float().mean()) - 0.3 / TAU_MAX) < 0.005
    )
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="tau beta must be > 0"):
            sample_tau(3, g, beta=bad)


def test_tau_draws_are_those_of_the_fixed_beta_15_and_uniform_schedules_bit_for_bit():
    """tau_beta replaced a two-name schedule (u = U^(2/3) or U): its 1.5 and 1 must draw the same bits,
    or every stage's numbers would move."""
    uni = torch.rand(1000, generator=torch.Generator().manual_seed(4))
    draws = {a: sample_tau(1000, torch.Generator().manual_seed(4), beta=a) for a in (TAU_BETA, 1.0)}
    assert torch.equal(draws[TAU_BETA], TAU_MAX * (1.0 - uni.pow(2.0 / 3.0)))
    assert torch.equal(draws[1.0], TAU_MAX * (1.0 - uni))


def test_cfm_loss_is_the_mse_to_x_star_minus_eps():
    e = tiny()
    x_star, z = data()
    eps, tau = torch.randn_like(x_star), torch.rand(4)
    loss = cfm_loss(e, x_star, z, eps=eps, tau=tau)
    x_tau = tau.view(-1, 1, 1) * x_star + (1 - tau.view(-1, 1, 1)) * eps
    manual = (e(x_tau, tau, z).velocity - (x_star - eps)).square().mean()
    torch.testing.assert_close(loss, manual)
    # seeded draws are reproducible
    a = cfm_loss(e, x_star, z, generator=torch.Generator().manual_seed(3))
    b = cfm_loss(e, x_star, z, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_euler_with_the_exact_field_of_a_point_mass_lands_on_it():
    target = torch.randn(3, 64, 2)
    oracle = PointMassOracle(target)
    out = euler_sample(oracle, torch.zeros(3, 1, 1), torch.randn(3, 64, 2))
    torch.testing.assert_close(out.actions, target, atol=1e-5, rtol=1e-5)
    assert torch.equal(out.taus, tau_grid(10))


def test_rollout_returns_every_state_velocity_and_hidden_state_and_obeys_the_euler_update():
    e = tiny()
    _, z = data()
    noise = torch.randn(4, 64, 2)
    out = euler_sample(e, z, noise, return_all=True)
    k = CFG.sample_steps
    assert out.xs.shape == (k + 1, 4, 64, 2) and out.velocities.shape == (k, 4, 64, 2)
    assert out.hidden.shape == (k, 4, 64, CFG.d_model) and out.corrections is None
    assert torch.equal(out.xs[0], noise) and torch.equal(out.xs[-1], out.actions)
    for i in range(k):
        assert torch.equal(out.xs[i + 1], out.xs[i] + (out.taus[i + 1] - out.taus[i]) * out.velocities[i])
        v = e(out.xs[i], out.taus[i], z, return_hidden=True)
        assert torch.equal(v.velocity, out.velocities[i]) and torch.equal(v.hidden, out.hidden[i])
    # the noise is an argument: same noise, same rollout; other noise, other rollout
    assert torch.equal(euler_sample(e, z, noise).actions, out.actions)
    assert not torch.allclose(euler_sample(e, z, torch.randn(4, 64, 2)).actions, out.actions)


def test_the_correction_hook_sees_each_step_and_is_added_to_the_velocity():
    e = tiny()
    _, z = data()
    noise = torch.randn(4, 64, 2)
    calls = []

    def hook(x, v, h, tau, k):
        calls.append((k, float(tau), x.shape, v.shape, h.shape))
        return 0.5 * torch.ones_like(v) * (k + 1)

    out = euler_sample(e, z, noise, correction=hook, return_all=True)
    assert [c[0] for c in calls] == list(range(10))
    assert [round(c[1], 6) for c in calls] == [round(i / 10, 6) for i in range(10)]
    assert calls[0][4] == (4, 64, CFG.d_model)
    for i in range(10):
        assert torch.equal(out.corrections[i], torch.full((4, 64, 2), 0.5 * (i + 1)))
        step = (out.taus[i + 1] - out.taus[i]) * (out.velocities[i] + out.corrections[i])
        assert torch.equal(out.xs[i + 1], out.xs[i] + step)
    # a zero correction (FVS with alpha = 0) reproduces the plain sampler bit for bit
    zero = euler_sample(e, z, noise, correction=lambda x, v, h, tau, k: 0.0 * v).actions
    assert torch.equal(zero, euler_sample(e, z, noise).actions)


def test_detached_expert_variant_sends_gradients_through_the_hook_only():
    e = tiny()
    _, z = data(2)
    w = torch.zeros((), requires_grad=True)
    out = euler_sample(
        e, z, torch.randn(2, 64, 2), correction=lambda x, v, h, tau, k: w * x, expert_grad=False
    )
    out.actions.square().sum().backward()
    assert w.grad is not None and w.grad != 0
    assert all(p.grad is None for p in e.parameters())
    out = euler_sample(e, z, torch.randn(2, 64, 2), correction=lambda x, v, h, tau, k: w * x)
    out.actions.square().sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in e.parameters())


def expert_batches(e, sample):
    """sample()'s result without autograd, and the batch size of every expert forward it made."""
    calls = []
    handle = e.register_forward_hook(lambda mod, args, out: calls.append(args[0].shape[0]))
    with torch.no_grad():
        out = sample()
    handle.remove()
    return out, calls


def test_best_of_runs_all_candidates_in_one_batch_equal_to_sampling_each_on_its_own():
    e = tiny()
    _, z = data(3)
    noise = torch.randn(3, 16, 64, 2)
    cands, calls = expert_batches(e, lambda: best_of(e, z, noise))
    assert cands.shape == (3, 16, 64, 2)
    assert calls == [48] * 10  # K expert calls, each over all 3 x 16 candidates
    with torch.no_grad():
        for j in (0, 7, 15):
            alone = euler_sample(e, z, noise[:, j]).actions
            torch.testing.assert_close(cands[:, j], alone, atol=1e-5, rtol=1e-5)
        repeated = euler_sample(e, z.repeat_interleave(16, 0), noise.reshape(48, 64, 2)).actions
    torch.testing.assert_close(cands.reshape(48, 64, 2), repeated, atol=1e-5, rtol=1e-5)
    assert math.isfinite(float(cands.abs().max()))


def test_best_of_takes_windows_in_chunks_without_changing_the_candidates():
    e = tiny()
    _, z = data(5)
    noise = torch.randn(5, 16, 64, 2)
    chunked, calls = expert_batches(e, lambda: best_of(e, z, noise, max_rows=32))  # 2 windows x 16 per batch
    assert calls == [32] * 10 + [32] * 10 + [16] * 10
    with torch.no_grad():
        torch.testing.assert_close(chunked, best_of(e, z, noise), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="noise has 4 windows but the context has 5"):
        best_of(e, z, noise[:4])
