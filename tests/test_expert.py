"""The action expert: shapes, conditioning, shared-context candidates, size, and safetensors checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from truckvla.config import ExpertConfig, load_params
from truckvla.expert import (
    ActionExpert,
    CheckpointError,
    ContextMemory,
    load_expert,
    read_checkpoint,
    save_expert,
)

REPO = Path(__file__).resolve().parents[1]
CFG = ExpertConfig(d_model=32, n_layers=2, n_heads=4, ffn_mult=2, n_fourier=4, sample_steps=10)
C, M = 24, 12


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny models (tests/conftest.py)


def expert(cfg: ExpertConfig = CFG, context_dim: int = C, seed: int = 0) -> ActionExpert:
    torch.manual_seed(seed)
    return ActionExpert(cfg, context_dim).eval()


def inputs(n: int = 3, m: int = M, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 64, 2, generator=g), torch.rand(n, generator=g), torch.randn(n, m, C, generator=g)


def test_velocity_and_hidden_state_shapes():
    e = expert()
    x, tau, z = inputs()
    out = e(x, tau, z)
    assert out.velocity.shape == (3, 64, 2) and out.hidden is None
    out = e(x, tau, z, return_hidden=True)
    assert out.hidden.shape == (3, 64, CFG.d_model)
    assert torch.isfinite(out.velocity).all()
    # any number of context tokens
    assert e(x, tau, inputs(m=5)[2]).velocity.shape == (3, 64, 2)


def test_chunked_action_tokens_keep_the_waypoint_interface():
    """chunk waypoints per token: 64 / chunk tokens inside, the same [N, 64, 2] velocity outside, each
    token's hidden state for its waypoints, and a waypoint's velocity is its own token's output."""
    cfg = ExpertConfig(**{**CFG.__dict__, "chunk": 4})
    e = expert(cfg)
    assert e.n_tokens == 16 and e.pos.shape == (16, CFG.d_model)
    x, tau, z = inputs()
    out = e(x, tau, z, return_hidden=True)
    assert out.velocity.shape == (3, 64, 2) and out.hidden.shape == (3, 64, CFG.d_model)
    assert torch.equal(out.hidden[:, 0:4], out.hidden[:, :1].expand(3, 4, -1))  # token 0: waypoints 0-3
    assert not torch.equal(out.hidden[:, 3], out.hidden[:, 4])
    expected = e.out_proj(out.hidden[:, ::4]).reshape(3, 64, 2) * e.flow_scale
    assert torch.allclose(out.velocity, expected, atol=1e-6)
    assert e.flops_per_sample(M) < expert().flops_per_sample(M) / 2
    with pytest.raises(ValueError, match="chunk: must divide the horizon of 64 waypoints, got 5"):
        ActionExpert(ExpertConfig(**{**CFG.__dict__, "chunk": 5}), C)


def test_velocity_depends_on_state_flow_time_and_context():
    e = expert()
    x, tau, z = inputs()
    v = e(x, tau, z).velocity
    assert not torch.allclose(v, e(x, tau * 0.5, z).velocity)
    assert not torch.allclose(v, e(x, tau, z + 1.0).velocity)
    x2 = x.clone()
    x2[:, 10] += 1.0
    assert not torch.allclose(v, e(x2, tau, z).velocity)
    # windows do not leak into each other
    z2 = z.clone()
    z2[1] += 3.0
    v2 = e(x, tau, z2).velocity
    assert torch.equal(v[0], v2[0]) and torch.equal(v[2], v2[2]) and not torch.allclose(v[1], v2[1])


def test_projected_context_memory_gives_the_same_velocity_as_raw_tokens():
    e = expert()
    x, tau, z = inputs()
    memory = e.encode_context(z)
    assert isinstance(memory, ContextMemory) and memory.batch == 3
    assert torch.equal(e(x, tau, memory).velocity, e(x, tau, z).velocity)


def test_candidates_sharing_a_context_equal_an_explicitly_repeated_context():
    e = expert()
    g = 16
    x, tau, z = inputs(n=2 * g)
    z = z[:2]
    shared = e(x, tau, z).velocity  # rows b*g .. b*g+g-1 belong to window b
    repeated = e(x, tau, z.repeat_interleave(g, 0)).velocity
    torch.testing.assert_close(shared, repeated, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="multiple of the context batch"):
        e(x[:5], tau[:5], z)


def test_bad_shapes_are_refused_with_the_shape():
    e = expert()
    x, tau, z = inputs()
    with pytest.raises(ValueError, match=r"x must be \[N, 64, 2\], got \(3, 63, 2\)"):
        e(x[:, :63], tau, z)
    with pytest.raises(ValueError, match=r"context must be \[B, M, 24\], got \(3, 12, 23\)"):
        e(x, tau, z[..., :23])


def test_the_shipped_default_expert_is_a_few_hundred_thousand_to_three_million_parameters():
    p = load_params(REPO / "params.yaml", profile="default")
    n = ActionExpert(p.expert, p.embed.dim).n_params()
    assert 0.5e6 <= n <= 3e6, n


def test_checkpoint_round_trip_is_exact_and_rebuilds_from_its_json_config(tmp_path):
    e = expert()
    save_expert(tmp_path, e, {"note": "x"})
    assert (tmp_path / "model.safetensors").is_file()
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["spec"]["expert"]["d_model"] == 32 and config["note"] == "x"
    loaded, meta = load_expert(tmp_path)
    x, tau, z = inputs()
    assert torch.equal(loaded.eval()(x, tau, z).velocity, e(x, tau, z).velocity)
    into = expert(seed=5)
    load_expert(tmp_path, expected=into)
    assert all(
        torch.equal(a, b) for a, b in zip(into.state_dict().values(), e.state_dict().values(), strict=True)
    )


def test_a_checkpoint_of_another_config_is_refused_naming_both_shapes(tmp_path):
    save_expert(tmp_path, expert())
    wider = ActionExpert(ExpertConfig(48, 2, 4, 2, 4, 10), C)
    with pytest.raises(CheckpointError) as info:
        load_expert(tmp_path, expected=wider)
    message = str(info.value)
    assert "parameter pos has shape [64, 32] in the checkpoint but [64, 48] in the expert" in message
    assert '"d_model": 32' in message and '"d_model": 48' in message
    other_context = ActionExpert(CFG, 16)
    with pytest.raises(
        CheckpointError, match=r"ctx_proj\.0\.weight has shape \[24\] in the checkpoint but \[16\]"
    ):
        load_expert(tmp_path, expected=other_context)
    deeper = ActionExpert(ExpertConfig(32, 3, 4, 2, 4, 10), C)
    with pytest.raises(CheckpointError, match=r"blocks\.2\..* missing from the checkpoint"):
        load_expert(tmp_path, expected=deeper)


def test_a_missing_checkpoint_names_the_stage_to_run(tmp_path):
    with pytest.raises(CheckpointError, match=r"model.safetensors not found: run the base stage"):
        read_checkpoint(tmp_path / "base", stage_hint="the base stage (dvc repro base)")
