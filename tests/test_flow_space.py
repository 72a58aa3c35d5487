"""The expert's flow space: the CTRV prior read from the history span, the fitted noise scale, and the
loss and sampler working in that space (truckvla.expert "FLOW SPACE")."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from truckvla.actions import MU_A, MU_K, SIGMA_A, SIGMA_K
from truckvla.backbones.base import history_features, history_from_tokens, history_tokens
from truckvla.config import ExpertConfig
from truckvla.expert import ActionExpert, load_expert, save_expert, turn_rate_prior
from truckvla.flow import cfm_loss, euler_sample, interpolate

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PLAIN = ExpertConfig(d_model=32, n_layers=1, n_heads=4, ffn_mult=2, n_fourier=4, sample_steps=10)
FITTED = replace(PLAIN, prior="turn_rate", flow_scale="fitted", ego_input=True)
DIM = 64  # history_tokens needs a multiple of 32
IMAGE_TOKENS = 4


def arc_history(n: int, speed: float, curvature: float) -> torch.Tensor:
    """[n, 16, 3] poses of an exact arc ending at the origin with yaw 0 (t0 frame), 10 Hz."""
    s = speed * (torch.arange(16, dtype=torch.float64) - 15) * 0.1
    yaw = curvature * s
    x, y = torch.sin(yaw) / curvature, (1 - torch.cos(yaw)) / curvature
    return torch.stack((x, y, yaw), -1).expand(n, -1, -1).float()


def context_of(history: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """Image tokens (random) followed by the history span, as every backbone lays z out."""
    g = torch.Generator().manual_seed(seed)
    images = torch.randn(history.shape[0], IMAGE_TOKENS, DIM, generator=g)
    return torch.cat((images, history_tokens(history, DIM)), 1)


def test_the_history_span_decodes_to_the_poses_and_speed_it_encodes():
    h = arc_history(2, 22.0, 1 / 250)
    decoded = history_from_tokens(history_tokens(h, DIM).half())  # the cache stores fp16
    expected = history_features(h)
    assert torch.allclose(decoded[..., :2], expected[..., :2], atol=0.02)  # metres
    assert torch.allclose(decoded[..., 2], expected[..., 2], atol=1e-4)  # radians
    assert torch.allclose(decoded[..., 3], expected[..., 3], atol=0.02)  # m/s


def test_turn_rate_prior_is_zero_acceleration_and_the_arcs_curvature():
    prior = turn_rate_prior(history_from_tokens(history_tokens(arc_history(3, 22.0, 1 / 250), DIM)))
    assert prior.shape == (3, 64, 2)
    assert torch.allclose(prior[..., 0], torch.full((3, 64), (0 - MU_A) / SIGMA_A))
    curvature = prior[..., 1] * SIGMA_K + MU_K
    assert torch.allclose(curvature, torch.full((3, 64), 1 / 250), rtol=2e-3)


def test_a_stopped_vehicle_gets_a_finite_prior():
    still = torch.zeros(2, 16, 3)
    prior = turn_rate_prior(history_from_tokens(history_tokens(still, DIM)))
    assert torch.isfinite(prior).all()
    assert torch.allclose(prior[..., 1], torch.full((2, 64), (0 - MU_K) / SIGMA_K), atol=1e-3)


def test_fitted_scale_is_the_residual_std_and_travels_with_the_checkpoint(tmp_path):
    torch.manual_seed(0)
    e = ActionExpert(FITTED, DIM)
    hist = torch.cat((arc_history(20, 20.0, 1 / 300), arc_history(20, 25.0, -1 / 500)))
    ctx = context_of(hist)
    actions = torch.randn(40, 64, 2) * 0.1
    scale = e.fit_flow_scale(actions, ctx)
    expected = (actions - e.encode_context(ctx).prior).std(0)
    assert torch.allclose(scale, expected)
    save_expert(tmp_path, e)
    loaded, _ = load_expert(tmp_path)
    assert torch.equal(loaded.flow_scale, scale)  # the fine-tuned models inherit Base's flow space
    with pytest.raises(ValueError, match="flow_scale is 'unit'"):
        ActionExpert(PLAIN, DIM).fit_flow_scale(actions, ctx)


def test_the_noise_is_centred_on_the_prior_with_the_fitted_scale():
    torch.manual_seed(0)
    e = ActionExpert(FITTED, DIM)
    ctx = context_of(arc_history(2, 22.0, 1 / 250))
    e.flow_scale.copy_(torch.full((64, 2), 0.05))
    memory = e.encode_context(ctx)
    noise = torch.randn(4, 64, 2)  # two candidates per window
    x0 = e.source(noise, memory)
    assert torch.allclose(x0, memory.prior.repeat_interleave(2, 0) + 0.05 * noise)
    plain = ActionExpert(PLAIN, DIM)
    assert torch.equal(plain.source(noise, plain.encode_context(ctx)), noise)  # the N(0, I) flow


def test_the_loss_is_the_standardized_mse_and_the_sampler_starts_at_the_source():
    torch.manual_seed(0)
    e = ActionExpert(FITTED, DIM).eval()
    ctx = context_of(arc_history(3, 22.0, 1 / 250))
    e.flow_scale.copy_(torch.linspace(0.01, 0.5, 128).view(64, 2))
    memory = e.encode_context(ctx)
    x_star, eps, tau = torch.randn(3, 64, 2) * 0.1, torch.randn(3, 64, 2), torch.rand(3)
    x_tau, target = interpolate(x_star, e.source(eps, memory), tau)
    by_hand = ((e(x_tau, tau, memory).velocity - target) / e.flow_scale).square().mean()
    assert math.isclose(float(cfm_loss(e, x_star, memory, eps=eps, tau=tau)), float(by_hand), rel_tol=1e-6)
    roll = euler_sample(e, memory, eps, return_all=True)
    assert torch.allclose(roll.xs[0], e.source(eps, memory))


def test_prior_and_ego_input_need_the_history_span():
    e = ActionExpert(FITTED, DIM)
    with pytest.raises(ValueError, match="last 16 context tokens"):
        e.encode_context(torch.randn(2, 8, DIM))
