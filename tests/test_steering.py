"""FVS and the final-action residual: sampler equivalences, matched noise, parameter parity, each
objective term against a hand-computed case, gradients of both modes, checkpoints, a short training."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from truckvla.actions import actions_to_trajectory
from truckvla.config import (
    ExpertConfig,
    FVSConfig,
    SteerMLPConfig,
    SteerTrainConfig,
    SteerTransformerConfig,
)
from truckvla.contexts import TensorContexts
from truckvla.datasets import WindowSet
from truckvla.expert import ActionExpert, CheckpointError
from truckvla.flow import euler_sample, tau_grid
from truckvla.seeds import step_generator
from truckvla.steer_training import eta_reference, steer_loss, train_steering, validate_steering
from truckvla.steering import (
    PARITY_TOLERANCE,
    FinalActionResidual,
    FlowVelocitySteering,
    ImitationWeights,
    bridge_loss,
    bridge_target,
    build_steering,
    correction_penalty,
    count_params,
    difficulty_reference,
    difficulty_weight,
    far_sample,
    final_state,
    fvs_sample,
    load_steering,
    n_trainable,
    no_regression_loss,
    remaining_time,
    residual_target,
    save_steering,
    steering_objective,
    steering_specs,
    trajectory_error,
)
from truckvla.training import validate

ECFG = ExpertConfig(d_model=32, n_layers=1, n_heads=4, ffn_mult=2, n_fourier=4, sample_steps=10)
CTX_DIM = 8
SIZES = {"mlp": dict(width=16, layers=2), "transformer": dict(width=16, layers=1, heads=2, ffn_width=32)}


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny models (tests/conftest.py)


def expert(seed: int = 0) -> ActionExpert:
    torch.manual_seed(seed)
    e = ActionExpert(ECFG, CTX_DIM).eval()
    for p in e.parameters():
        p.requires_grad_(False)
    return e


def modules(arch: str, seed: int = 0) -> tuple[FlowVelocitySteering, FinalActionResidual]:
    fvs_spec, far_spec = steering_specs(arch, hidden_dim=ECFG.d_model, n_steps=ECFG.sample_steps,
                                        **SIZES[arch])
    torch.manual_seed(seed)
    return build_steering(fvs_spec), build_steering(far_spec)


def randomize(module: torch.nn.Module, seed: int = 1) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g))
    return module


def batch(n: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 64, 2, generator=g), torch.randn(n, 5, CTX_DIM, generator=g)


def windows(n: int = 12, seed: int = 0) -> tuple[WindowSet, TensorContexts]:
    """Synthetic windows whose logged future is D(x*, v0) of smooth actions x*."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, 64)
    amp = torch.randn(n, 1, 2, generator=g) * 0.5
    x_star = amp * torch.stack((torch.cos(3 * t), torch.sin(2 * t)), -1)
    v0 = 10 + 5 * torch.rand(n, generator=g)
    future = actions_to_trajectory(x_star, v0)
    ids = tuple(f"w{i:03d}" for i in range(n))
    ws = WindowSet(ids, tuple(f"s{i // 3}" for i in range(n)), ("accident",) * n, ("truck",) * n,
                   torch.zeros(n, 16, 3), future, v0, x_star)
    return ws, TensorContexts(ids, torch.randn(n, 5, CTX_DIM, generator=g))


def fvs_cfg(**over) -> FVSConfig:
    train = SteerTrainConfig(steps=12, batch_size=8, lr=3e-3, weight_decay=0.0, warmup_steps=1,
                             min_lr_ratio=0.1, grad_clip=1.0, val_every=6, val_max_windows=0, val_samples=2,
                             seed=3, val_seed=7, threads=1)
    cfg = FVSConfig(alpha=1.0, lambda_b=1.0, lambda_t=1.0, lambda_nr=1.0, beta=0.5, R_min=0.1,
                    regularization=0.01, traj_action_weight=1.0, traj_position_weight=0.5, eta_quantile=0.9,
                    eta_max_windows=0, far_bound=1.0, n_fourier=4, gradient="detached",
                    mlp=SteerMLPConfig(16, 2), transformer=SteerTransformerConfig(16, 1, 2, 32), train=train)
    return replace(cfg, **over)


# ---------------------------------------------------------------------------- sampler equivalences


@pytest.mark.parametrize("arch", ["mlp", "transformer"])
def test_alpha_zero_reproduces_the_frozen_sft_sampler_bit_for_bit_whatever_the_fvs_weights(arch):
    e = expert()
    fvs = randomize(modules(arch)[0])
    noise, ctx = batch()
    with torch.no_grad():
        sft = euler_sample(e, ctx, noise, return_all=True)
        zero = fvs_sample(e, fvs, ctx, noise, alpha=0.0, return_all=True, record=True)
        one = fvs_sample(e, fvs, ctx, noise, alpha=1.0)
    assert torch.equal(zero.result.actions, sft.actions)
    assert torch.equal(zero.result.xs, sft.xs)
    assert zero.raw_corrections.abs().amax() > 1e-3  # the hook really ran with a non-zero A
    assert not torch.allclose(one.result.actions, sft.actions)  # and alpha > 0 does steer


@pytest.mark.parametrize("arch", ["mlp", "transformer"])
def test_zero_initialized_fvs_and_residual_leave_the_first_rollout_unchanged(arch):
    e = expert()
    fvs, far = modules(arch)
    noise, ctx = batch()
    with torch.no_grad():
        sft = euler_sample(e, ctx, noise, return_all=True)
        steered = fvs_sample(e, fvs, ctx, noise, alpha=1.0, return_all=True, record=True)
        corrected, x_final = far_sample(e, far, ctx, noise)
        _, h_final = final_state(e, ctx, noise)
    assert torch.equal(steered.result.xs, sft.xs)
    assert torch.equal(steered.raw_corrections, torch.zeros_like(steered.raw_corrections))
    assert torch.equal(corrected, sft.actions) and torch.equal(x_final, sft.actions)
    assert torch.equal(h_final, sft.hidden[-1])  # the residual sees the last step's hidden states


def test_training_rollouts_share_the_noise_and_the_same_seed_gives_the_same_frozen_rollout():
    e = expert()
    fvs, _ = modules("mlp")
    ws, ctx = windows(6)
    cfg = fvs_cfg()
    memory = e.encode_context(ctx.get(list(ws.window_ids)))

    def noise(seed: int) -> torch.Tensor:
        return torch.randn(6, 64, 2, generator=step_generator(seed, 5))

    args = (ws.actions, ws.v0, ws.future, cfg, 1.0)
    _, t1 = steer_loss(e, fvs, memory, noise(3), *args)
    # zero-initialized FVS from the same noise: the steered rollout *is* the frozen one (shared x_0)
    assert torch.equal(t1["x_theta"], t1["x_sft"])
    assert torch.equal(t1["x_sft"], euler_sample(e, memory, noise(3)).actions)
    randomize(fvs)
    _, t2 = steer_loss(e, fvs, memory, noise(3), *args)
    assert torch.equal(t2["x_sft"], t1["x_sft"])  # same seed -> same frozen rollout, whatever FVS does
    assert not torch.allclose(t2["x_theta"], t2["x_sft"])
    _, t3 = steer_loss(e, fvs, memory, noise(4), *args)
    assert not torch.allclose(t3["x_sft"], t1["x_sft"])  # another seed, another rollout


# ------------------------------------------------------------------------------------------- parity


@pytest.mark.parametrize("arch", ["mlp", "transformer"])
@pytest.mark.parametrize("hidden", [32, 128])
def test_fvs_and_residual_have_the_same_trainable_parameter_count_within_2_percent(arch, hidden, capsys):
    sizes = {"mlp": dict(width=64, layers=2), "transformer": dict(width=32, layers=1, heads=4, ffn_width=64)}
    fvs_spec, far_spec = steering_specs(arch, hidden_dim=hidden, **sizes[arch])
    fvs, far = build_steering(fvs_spec), build_steering(far_spec)
    n_fvs, n_far = n_trainable(fvs), n_trainable(far)
    print(f"{arch} (h={hidden}): FVS {n_fvs} vs residual {n_far} trainable parameters")
    assert abs(n_fvs - n_far) <= PARITY_TOLERANCE * n_fvs
    assert n_fvs == sum(p.numel() for p in fvs.parameters())
    assert (count_params(fvs_spec), count_params(far_spec)) == (n_fvs, n_far)  # the solver's closed form
    assert far_spec.width == fvs_spec.width or arch == "mlp"  # the transformer keeps its heads | width
    assert "trainable parameters" in capsys.readouterr().out


# ------------------------------------------------------------------------------------ objective terms


def test_remaining_flow_time_on_the_even_grid():
    torch.testing.assert_close(remaining_time(tau_grid(4)), torch.tensor([1.0, 0.75, 0.5, 0.25]))


def test_bridge_target_by_hand_with_the_r_min_floor_eta_and_beta():
    x_star = torch.full((1, 64, 2), 2.0)
    x_k = torch.full((1, 64, 2), 1.0, requires_grad=True)
    v_k = torch.full((1, 64, 2), 3.0)
    # R = 0.5: eta beta ((2 - 1) / 0.5 - 3) = 0.5 * 2 * (-1) = -1
    t = bridge_target(x_star, x_k, v_k, 0.5, torch.tensor([0.5]), beta=2.0, r_min=0.1)
    torch.testing.assert_close(t, torch.full((1, 64, 2), -1.0))
    assert not t.requires_grad
    # R = 0.05 < R_min = 0.2: (1 / 0.2 - 3) = 2, times eta beta = 1 -> 2
    t = bridge_target(x_star, x_k, v_k, 0.05, 1.0, beta=1.0, r_min=0.2)
    torch.testing.assert_close(t, torch.full((1, 64, 2), 2.0))
    # stacked [K, N, ...] with R [K] and eta [N]
    xs = torch.zeros(2, 2, 64, 2)
    vs = torch.zeros(2, 2, 64, 2)
    eta = torch.tensor([1.0, 0.5])
    t = bridge_target(torch.ones(2, 64, 2), xs, vs, torch.tensor([1.0, 0.25]), eta, 1.0, 0.1)
    expected = torch.tensor([[1.0, 0.5], [4.0, 2.0]]).view(2, 2, 1, 1).expand(2, 2, 64, 2)
    torch.testing.assert_close(t, expected)
    with pytest.raises(ValueError, match="R_min"):
        bridge_target(x_star, x_k, v_k, 0.5, 1.0, 1.0, 0.0)


def test_bridge_loss_is_the_mean_square_and_never_moves_the_target():
    dv = torch.tensor([[[1.0, 2.0]]], requires_grad=True).expand(1, 64, 2)
    target = torch.zeros(1, 64, 2, requires_grad=True)
    loss = bridge_loss(dv, target)
    torch.testing.assert_close(loss, torch.tensor(2.5))
    loss.backward()
    assert target.grad is None


def test_residual_target_is_the_bridge_with_no_time_left():
    x_star, x = torch.full((2, 64, 2), 1.5), torch.full((2, 64, 2), 0.5)
    t = residual_target(x_star, x, torch.tensor([1.0, 0.5]), beta=0.5)
    torch.testing.assert_close(t[0], torch.full((64, 2), 0.5))
    torch.testing.assert_close(t[1], torch.full((64, 2), 0.25))
    torch.testing.assert_close(t, bridge_target(x_star, x, torch.zeros_like(x), 1.0, torch.tensor([1.0, 0.5]),
                                                0.5, 0.1))


def test_trajectory_error_by_hand_on_actions_and_on_the_decoded_trajectory():
    x_star = torch.zeros(2, 64, 2)
    v0 = torch.tensor([10.0, 5.0])
    future = actions_to_trajectory(x_star, v0).clone()
    future[..., 1] += 1.0  # logged path 1 m to the left everywhere
    # identical actions: action term 0, every decoded pose 1 m off -> E = w_p * sqrt(1 + 1e-6)
    e = trajectory_error(x_star, x_star, v0, future, ImitationWeights(actions=3.0, positions=2.0))
    torch.testing.assert_close(e, torch.full((2,), 2.0 * math.sqrt(1 + 1e-6)))
    # actions off by 0.5 everywhere, positions unweighted -> E = w_a * 0.25
    e = trajectory_error(x_star + 0.5, x_star, v0, future, ImitationWeights(actions=3.0, positions=0.0))
    torch.testing.assert_close(e, torch.full((2,), 0.75))
    # differentiable through the decoder, and finite at zero distance
    actions = x_star.clone().requires_grad_(True)
    trajectory_error(actions, x_star, v0, actions_to_trajectory(x_star, v0)).sum().backward()
    assert torch.isfinite(actions.grad).all()


def test_no_regression_hinge_by_hand():
    e_theta = torch.tensor([1.0, 3.0], requires_grad=True)
    e_sft = torch.tensor([2.0, 2.0], requires_grad=True)
    loss = no_regression_loss(e_theta, e_sft)
    torch.testing.assert_close(loss, torch.tensor(0.5))  # mean(max(-1, 0), max(1, 0))
    loss.backward()
    torch.testing.assert_close(e_theta.grad, torch.tensor([0.0, 0.5]))  # only the regressed example
    assert e_sft.grad is None  # the frozen side is a constant


def test_difficulty_weight_in_unit_interval_from_training_set_statistics():
    errors = torch.arange(1.0, 12.0)  # 1..11 m
    ref = difficulty_reference(errors, 0.9)
    assert ref == pytest.approx(10.0)
    eta = difficulty_weight(torch.tensor([0.0, 5.0, 10.0, 40.0]), ref)
    torch.testing.assert_close(eta, torch.tensor([0.0, 0.5, 1.0, 1.0]))
    with pytest.raises(ValueError):
        difficulty_reference(errors, 0.0)


def test_correction_penalty_and_the_weighted_objective_by_hand():
    dv = torch.tensor([1.0, -2.0, 3.0])
    torch.testing.assert_close(correction_penalty(dv), torch.tensor(14.0 / 3.0))
    total, terms = steering_objective(bridge=torch.tensor(2.0), e_theta=torch.tensor([1.0, 3.0]),
                                      e_sft=torch.tensor([2.0, 2.0]), correction=dv, lambda_b=0.5,
                                      lambda_t=2.0, lambda_nr=4.0, regularization=0.3)
    assert float(terms["traj"]) == 2.0 and float(terms["nr"]) == 0.5
    torch.testing.assert_close(total, torch.tensor(0.5 * 2.0 + 2.0 * 2.0 + 4.0 * 0.5 + 0.3 * 14.0 / 3.0))


def test_residual_correction_is_bounded_and_scaled():
    _, far = modules("mlp")
    far = randomize(far, 2)
    with torch.no_grad():
        far.out.weight.mul_(100.0)
    x, h = torch.randn(4, 64, 2), torch.randn(4, 64, ECFG.d_model)
    delta = far(x, h)
    assert delta.abs().max() <= far.spec.bound + 1e-6 and delta.abs().max() > 0.9 * far.spec.bound
    torch.testing.assert_close(far.correct(x, h), x + delta)


# ------------------------------------------------------------------------------ gradients and training


@pytest.mark.parametrize("arch", ["mlp", "transformer"])
def test_both_gradient_modes_train_the_module_only_and_differ(arch):
    e = expert()
    ws, ctx = windows(4)
    memory = e.encode_context(ctx.get(list(ws.window_ids)))
    noise = torch.randn(4, 64, 2, generator=torch.Generator().manual_seed(0))
    grads = {}
    for mode in ("exact", "detached"):
        fvs, _ = modules(arch)
        with torch.no_grad():  # past the zero init so that every layer gets a gradient
            fvs.out.weight.normal_(0, 0.05)
        loss, _ = steer_loss(e, fvs, memory, noise, ws.actions, ws.v0, ws.future, fvs_cfg(), 1.0, mode)
        loss.backward()
        grads[mode] = torch.cat([p.grad.reshape(-1) for p in fvs.parameters()])
        assert torch.isfinite(grads[mode]).all() and grads[mode].abs().sum() > 0
    assert all(p.grad is None for p in e.parameters())
    assert not torch.allclose(grads["exact"], grads["detached"])


def test_validation_with_no_module_is_the_sft_validation_and_zero_init_matches_it():
    e = expert()
    ws, ctx = windows(9)
    sft = validate(e, ws, ctx, seed=5, samples=2)
    fvs, far = modules("transformer")
    for module in (None, fvs, far):
        got = validate_steering(e, module, ws, ctx, seed=5, samples=2)
        assert got["ade@6.4s"] == pytest.approx(sft["ade@6.4s"], rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("kind", ["fvs", "far"])
def test_a_short_training_lowers_the_objective_and_saves_a_loadable_checkpoint(kind, tmp_path):
    e = expert()
    ws, ctx = windows(12)
    cfg = fvs_cfg()
    cfg = replace(cfg, train=replace(cfg.train, val_early=(2,)))
    module = modules("mlp")[0 if kind == "fvs" else 1]
    logged = []
    ref = eta_reference(e, ws, ctx, cfg)
    result = train_steering(module, e, ws, ws, ctx, cfg, tmp_path / kind, reference=ref, progress=False,
                            log=lambda m, s: logged.append((s, m)))
    assert [h["step"] for h in result.history] == [0, 2, 6, 12]  # val_early, val_every, the end
    probe = [h["probe/loss"] for h in result.history]
    assert probe[-1] < probe[0]
    assert result.history[-1]["ade@6.4s"] < result.history[0]["ade@6.4s"]
    assert len(result.losses) == cfg.train.steps and result.best_step > 0
    assert any("train/bridge" in m for _, m in logged) and any("val/ade@6.4s" in m for _, m in logged)
    loaded, meta = load_steering(tmp_path / kind)
    assert type(loaded) is type(module) and meta["best_step"] == result.best_step
    for k, v in module.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)
    again = validate_steering(e, loaded, ws, ctx, cfg.train.val_seed, cfg.train.val_samples)
    assert again["ade@6.4s"] == pytest.approx(result.best_val["ade@6.4s"], rel=1e-6)


def test_checkpoint_round_trip_and_a_missing_one_names_the_stage(tmp_path):
    fvs, _ = modules("transformer")
    randomize(fvs)
    save_steering(tmp_path / "m", fvs, {"note": 1})
    loaded, meta = load_steering(tmp_path / "m")
    assert meta["note"] == 1 and loaded.spec == fvs.spec
    with pytest.raises(CheckpointError, match="dvc repro fvs"):
        load_steering(tmp_path / "absent", stage_hint="the fvs stage (dvc repro fvs)")
