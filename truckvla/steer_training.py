"""Rollout-aware training of FVS and the final-action residual (FAR) on a frozen expert.

Every step draws a batch of training windows and one Gaussian noise per window (both a pure function
of (seed, step), truckvla.training.batch_indices / step_generator, so all four Stage II models see
the same data in the same order), then:

* the **frozen rollout** from that noise (no autograd): its decoded trajectory gives E_SFT and the
  difficulty weight eta (its ADE over the training-set reference, truckvla.steering);
* FVS: the **steered rollout** from the *same* noise, through all K Euler steps, so later steps see
  the states FVS's own earlier corrections produced. ``gradient="exact"`` backpropagates through the
  frozen expert's Jacobian (its weights never change: requires_grad is off); ``"detached"`` evaluates
  the expert at detached states (cheaper: gradients reach earlier corrections only along the
  ``x_k`` path of the Euler update, not through v_phi);
* FAR: the frozen rollout's ``x_K`` and last hidden states through the residual;
* the objective ``lambda_b L_bridge + lambda_t L_traj + lambda_nr L_nr + reg`` (truckvla.steering),
  one AdamW step (the shared optimizer of truckvla.training: decay on matrices only, warm-up + cosine,
  global-norm clipping).

Validation (at step 0, every ``val_every`` steps, at ``val_early`` and at the end) is the SFT
validation's: ADE@6.4s, scenario-equal mean over ``val_samples`` rollouts per window from the *same*
seeded noise truckvla.training.validate uses, so SFT, FVS and both residuals are compared on matched
noise. The selected weights are those of the lowest validation ADE (ties: the earlier; step 0 is the
untouched frozen SFT). Each validation also records, on a fixed probe batch of training windows with fixed
noise, the objective and the steered ADE@6.4s: a noise-free view of whether training lowers them.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from truckvla.actions import actions_to_trajectory
from truckvla.config import FVSConfig
from truckvla.contexts import ContextSource, Preloaded
from truckvla.datasets import WindowSet
from truckvla.device import autocast, device_of, randn, torch_threads
from truckvla.expert import ActionExpert, ContextMemory
from truckvla.flow import euler_sample
from truckvla.loop import (
    VAL_BATCH,
    VAL_METRIC,
    BestState,
    MetricSink,
    NonFiniteLossError,
    apply_lr,
    batch_indices,
    make_optimizer,
    optimizer_step,
    val_noise,
    validation_due,
)
from truckvla.metrics import ade, fde, scenario_equal_mean
from truckvla.seeds import step_generator
from truckvla.steering import (
    FinalActionResidual,
    FlowVelocitySteering,
    ImitationWeights,
    bridge_loss,
    bridge_target,
    difficulty_reference,
    difficulty_weight,
    far_sample,
    final_state,
    fvs_sample,
    remaining_time,
    residual_target,
    save_steering,
    steering_objective,
    trajectory_error,
)

Module = FlowVelocitySteering | FinalActionResidual
PROBE_WINDOWS = 64
_PROBE_PURPOSE, _STATS_PURPOSE = 11, 12

__all__ = ["SteerResult", "freeze", "frozen_errors", "steer_loss", "train_steering",
           "validate_steering", "eta_reference"]


@dataclass
class SteerResult:
    best_step: int  # step of the selected weights (0 = the untouched frozen SFT)
    best_val: dict[str, float]
    final_val: dict[str, float]
    history: list[dict] = field(default_factory=list)  # [{"step", "ade@6.4s", "fde@6.4s", "probe/..."}]
    losses: list[float] = field(default_factory=list)  # training objective of every step
    terms: list[dict[str, float]] = field(default_factory=list)  # its unweighted terms per step
    train_s: float = 0.0  # time inside optimizer steps
    wall_s: float = 0.0
    checkpoint: Path | None = None

    def steps_per_s(self) -> float:
        return len(self.losses) / self.train_s if self.train_s else math.nan


def freeze(expert: ActionExpert) -> ActionExpert:
    """Stop every expert weight from training (requires_grad off, eval mode); returns it."""
    for p in expert.parameters():
        p.requires_grad_(False)
    return expert.eval()


def _weights(cfg: FVSConfig) -> ImitationWeights:
    return ImitationWeights(cfg.traj_action_weight, cfg.traj_position_weight)


# ------------------------------------------------------------------------------------------ evaluation


@torch.no_grad()
def frozen_errors(expert: ActionExpert, windows: WindowSet, contexts: ContextSource, seed: int,
                  batch: int = VAL_BATCH) -> Tensor:
    """ADE@6.4s [N] of one frozen rollout per window from seeded noise (the difficulty statistics)."""
    device = device_of(expert)
    windows = windows.to(device)
    noise = randn((len(windows), expert.horizon, 2), step_generator(seed, 0, _STATS_PURPOSE), device)
    out = []
    for start in range(0, len(windows), batch):
        rows = torch.arange(start, min(start + batch, len(windows)))
        ctx = contexts.get([windows.window_ids[i] for i in rows.tolist()]).to(device)
        actions = euler_sample(expert, ctx, noise[rows], expert_grad=False).actions
        pred = actions_to_trajectory(actions, windows.v0[rows], check_finite=False)
        out.append(ade(pred, windows.future[rows]))
    return torch.cat(out)


def eta_reference(expert: ActionExpert, train: WindowSet, contexts: ContextSource, cfg: FVSConfig) -> float:
    """The training-set statistic of eta: the eta_quantile of the frozen rollout's ADE over (up to
    eta_max_windows, evenly spread) training windows."""
    windows = train.spread(cfg.eta_max_windows)
    return difficulty_reference(frozen_errors(expert, windows, contexts, cfg.train.seed), cfg.eta_quantile)


def _sample(expert: ActionExpert, module: Module | None, memory: ContextMemory, noise: Tensor,
            alpha: float) -> Tensor:
    if module is None:
        return euler_sample(expert, memory, noise).actions
    if isinstance(module, FlowVelocitySteering):
        return fvs_sample(expert, module, memory, noise, alpha=alpha).result.actions
    return far_sample(expert, module, memory, noise)[0]


@torch.no_grad()
def validate_steering(expert: ActionExpert, module: Module | None, windows: WindowSet,
                      contexts: ContextSource, seed: int, samples: int = 1,
                      alpha: float = 1.0) -> dict[str, float]:
    """ADE@6.4s / FDE@6.4s (scenario-equal means, metres) of `samples` rollouts per window: frozen SFT
    (module None), FVS-steered, or FAR-corrected. The noise and batching are truckvla.training.validate's,
    so module None reproduces the SFT validation number."""
    if len(windows) == 0:
        raise ValueError("validation set is empty")
    device = device_of(expert)
    windows = windows.to(device)
    was = module.training if module is not None else False
    if module is not None:
        module.eval()
    expert.eval()
    noise = val_noise(len(windows), samples, expert.horizon, seed).to(device)
    per_batch = max(VAL_BATCH // samples, 1)
    ades, fdes = [], []
    for start in range(0, len(windows), per_batch):
        rows = torch.arange(start, min(start + per_batch, len(windows)))
        ctx = contexts.get([windows.window_ids[i] for i in rows.tolist()]).to(device)
        memory = expert.encode_context(ctx)
        b = len(rows)
        actions = _sample(expert, module, memory, noise[rows].reshape(b * samples, *noise.shape[2:]), alpha)
        actions = actions.view(b, samples, *noise.shape[2:])
        pred = actions_to_trajectory(actions, windows.v0[rows, None], check_finite=False)
        gt = windows.future[rows, None].expand_as(pred)
        ades.append(ade(pred, gt).mean(1))
        fdes.append(fde(pred, gt).mean(1))
    if module is not None:
        module.train(was)
    out = {VAL_METRIC: scenario_equal_mean(torch.cat(ades), windows.scenario_ids),
           "fde@6.4s": scenario_equal_mean(torch.cat(fdes), windows.scenario_ids)}
    if not all(math.isfinite(v) for v in out.values()):
        raise NonFiniteLossError(-1, windows.window_ids[:8], f"validation metrics {out}", None)
    return out


# ------------------------------------------------------------------------------------------- the loss


def steer_loss(expert: ActionExpert, module: Module, memory: ContextMemory, noise: Tensor, x_star: Tensor,
               v0: Tensor, future: Tensor, cfg: FVSConfig, reference: float,
               gradient: str | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """The objective of one batch: frozen and steered (or residual-corrected) rollouts from the same
    `noise`; returns (loss, terms incl. the rollouts' "x_sft" and "x_theta" and "eta", detached)."""
    gradient = gradient or cfg.gradient
    if gradient not in ("exact", "detached"):
        raise ValueError(f"gradient must be 'exact' or 'detached', got {gradient!r}")
    weights = _weights(cfg)
    is_fvs = isinstance(module, FlowVelocitySteering)
    with torch.no_grad():
        if is_fvs:
            x_sft = euler_sample(expert, memory, noise, expert_grad=False).actions
        else:
            x_sft, h_final = final_state(expert, memory, noise)
        err_sft = ade(actions_to_trajectory(x_sft, v0, check_finite=False), future)
        e_sft = trajectory_error(x_sft, x_star, v0, future, weights)
        eta = difficulty_weight(err_sft, reference)
    if is_fvs:
        steered = fvs_sample(expert, module, memory, noise, alpha=cfg.alpha, return_all=True,
                             expert_grad=gradient == "exact", record=True)
        res, dv = steered.result, steered.raw_corrections
        target = bridge_target(x_star, res.xs[:-1], res.velocities, remaining_time(res.taus), eta, cfg.beta,
                               cfg.R_min)
        x_theta = res.actions
    else:
        dv = module(x_sft, h_final)
        target = residual_target(x_star, x_sft, eta, cfg.beta)
        x_theta = x_sft + dv
    e_theta = trajectory_error(x_theta, x_star, v0, future, weights)
    total, terms = steering_objective(bridge=bridge_loss(dv, target), e_theta=e_theta, e_sft=e_sft,
                                      correction=dv, lambda_b=cfg.lambda_b, lambda_t=cfg.lambda_t,
                                      lambda_nr=cfg.lambda_nr, regularization=cfg.regularization)
    terms.update(e_sft=e_sft.mean(), eta=eta.mean(), x_sft=x_sft, x_theta=x_theta.detach())
    return total, terms


class _Probe:
    """A fixed batch (windows spread over the training scenarios, fixed noise) to track the objective."""

    def __init__(self, expert: ActionExpert, train: WindowSet, contexts: ContextSource, seed: int):
        device = device_of(expert)
        self.windows = train.spread(PROBE_WINDOWS).to(device)
        self.ctx = contexts.get(list(self.windows.window_ids)).to(device)
        gen = step_generator(seed, 0, _PROBE_PURPOSE)
        self.noise = randn((len(self.windows), expert.horizon, 2), gen, device)

    @torch.no_grad()
    def __call__(self, expert: ActionExpert, module: Module, cfg: FVSConfig,
                 reference: float) -> dict[str, float]:
        """{"probe/loss": the objective, "probe/ade@6.4s": the steered rollouts' ADE (scenario-equal)}."""
        w = self.windows
        was = module.training
        module.eval()
        loss, terms = steer_loss(expert, module, expert.encode_context(self.ctx), self.noise, w.actions, w.v0,
                                 w.future, cfg, reference, gradient="detached")
        module.train(was)
        pred = actions_to_trajectory(terms["x_theta"], w.v0, check_finite=False)
        return {"probe/loss": float(loss), f"probe/{VAL_METRIC}": scenario_equal_mean(ade(pred, w.future),
                                                                                      w.scenario_ids)}


# ------------------------------------------------------------------------------------------- the loop


def train_steering(module: Module, expert: ActionExpert, train: WindowSet, val: WindowSet,
                   contexts: ContextSource, cfg: FVSConfig, out_dir: str | Path | None, *, reference: float,
                   init_val: dict[str, float] | None = None, meta: dict | None = None,
                   log: MetricSink | None = None, progress: bool = True, desc: str = "steer",
                   device: torch.device | str = "cpu", amp: bool = False) -> SteerResult:
    """Train `module` (FVS or FAR) on the frozen `expert` for cfg.train.steps updates, select on `val`.

    `reference` is the training-set statistic of eta (:func:`eta_reference`). `init_val` may pass the
    frozen SFT's validation (the zero-initialized module reproduces it exactly) to skip recomputing it.
    The selected weights end in `module` and, with `out_dir`, in its checkpoint (truckvla.steering).
    `device`: where both train (they move there; random draws stay on the CPU, truckvla/device.py);
    `amp`: bf16 autocast on CUDA.
    """
    if len(train) == 0:
        raise ValueError("the training set is empty")
    with torch_threads(cfg.train.threads):
        return _train(module, expert, train, val, contexts, cfg, out_dir, reference, init_val, meta or {},
                      log, progress, desc, torch.device(device), amp)


def _train(module, expert, train, val, contexts, cfg, out_dir, reference, init_val, meta, log, progress,
           desc, device, amp) -> SteerResult:
    from tqdm import tqdm

    t_call = time.perf_counter()
    tc = cfg.train
    freeze(expert).to(device)
    module.to(device)
    train, val = train.to(device), val.to(device)
    train_ctx = Preloaded(contexts, train.window_ids, device=device)
    val_ctx = Preloaded(contexts, val.window_ids, device=device)
    probe = _Probe(expert, train, train_ctx, tc.seed)
    opt = make_optimizer(module.parameters(), tc)

    def evaluate(step: int, first: dict | None = None) -> dict:
        metrics = dict(first) if first is not None else validate_steering(
            expert, module, val, val_ctx, tc.val_seed, tc.val_samples, cfg.alpha)
        metrics = {VAL_METRIC: metrics[VAL_METRIC], "fde@6.4s": metrics["fde@6.4s"],
                   **probe(expert, module, cfg, reference)}
        if log:
            log({f"val/{k}" if "/" not in k else k: v for k, v in metrics.items()}, step)
        return {"step": step, **metrics}

    history = [evaluate(0, init_val)]
    best = BestState(module, 0, history[0])
    result = SteerResult(0, best.metrics, best.metrics, history)
    module.train()
    bar = tqdm(total=tc.steps, desc=desc, unit="step", disable=not progress, leave=False, dynamic_ncols=True)
    try:
        for step in range(tc.steps):
            t0 = time.perf_counter()
            rows = batch_indices(step, len(train), tc.batch_size, tc.seed)
            noise = randn((len(rows), expert.horizon, 2), step_generator(tc.seed, step), device)
            lr = apply_lr(opt, tc, step)
            context = train_ctx[rows]
            if step + 1 < tc.steps:
                train_ctx.prefetch(batch_indices(step + 1, len(train), tc.batch_size, tc.seed))
            with torch.no_grad():
                memory = expert.encode_context(context)
            with autocast(device, amp):
                loss, terms = steer_loss(expert, module, memory, noise, train.actions[rows], train.v0[rows],
                                         train.future[rows], cfg, reference)
            bad, grad_norm = optimizer_step(opt, list(module.parameters()), loss, tc.grad_clip)
            if bad is not None:
                raise NonFiniteLossError(step, [train.window_ids[i] for i in rows.tolist()], bad, None)
            result.train_s += time.perf_counter() - t0
            done = step + 1
            result.losses.append(float(loss.detach()))
            scalars = {k: float(v.detach()) for k, v in terms.items() if v.dim() == 0}
            result.terms.append(scalars)
            if log:
                log({"train/loss": result.losses[-1], "train/lr": lr,
                     "train/grad_norm": float(grad_norm),
                     **{f"train/{k}": v for k, v in scalars.items()}}, done)
            if validation_due(done, tc):
                history.append(evaluate(done))
                best.offer(module, done, history[-1])
                bar.set_postfix(loss=f"{result.losses[-1]:.3f}", val_ade=f"{history[-1][VAL_METRIC]:.3f}")
            bar.update(1)
    finally:
        bar.close()
    module.load_state_dict(best.state)
    module.eval()
    result.best_step, result.best_val, result.final_val = best.step, best.metrics, history[-1]
    if out_dir is not None:
        config = {"fvs": asdict(cfg), "best_step": best.step, "best_val": best.metrics,
                  "final_val": history[-1], "eta_reference": reference, "n_train_windows": len(train),
                  "n_val_windows": len(val), **meta}
        result.checkpoint = save_steering(out_dir, module, config)
    result.wall_s = time.perf_counter() - t_call
    return result
