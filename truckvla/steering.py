"""Stage II: Flow Velocity Steering (FVS), the final-action residual baseline, and the FVS objective.

The frozen Targeted Truck-SFT expert ``v_phi`` samples with K Euler steps (truckvla.flow). Two small
trainable residual networks refine it without touching its weights:

* **FVS** ``A(x_k, v_k, h_k, tau_k, k) -> dv_k`` corrects the flow velocity at every Euler step,
  ``x_{k+1} = x_k + dtau_k (v_k + alpha dv_k)``, through the sampler's correction hook. ``v_k`` and
  ``h_k`` (the expert's final hidden states, [N, 64, d]) come from the expert call the sampler makes
  anyway, so FVS adds only its own small forward pass per step. Its output layer is zero-initialized:
  an untrained FVS reproduces the frozen rollout exactly, and ``alpha = 0`` is the SFT sampler bit
  for bit whatever the weights.
* **Final-action residual** (FAR) ``R(x_K, h_final) -> delta`` corrects the completed action before
  decoding: ``x_final = x_K + delta`` with the bounded, scaled ``delta = bound * tanh(out)``
  (zero-initialized ``out``). ``h_final`` is the expert's final hidden representation: its hidden
  states at the last Euler step. The rollout itself is the unchanged SFT rollout.

Both come as an ``"mlp"`` and a ``"transformer"`` architecture over the 64 per-waypoint tokens. Each
token is a linear map of its inputs (FVS: [x_k, v_k, h_k]; FAR: [x_K, h_final]); FVS adds a per-step
vector (a linear map of Fourier features of tau_k plus a learned embedding of the step index k, once
per step, not per token). Then a GELU MLP (``"mlp"``) or pre-norm self-attention blocks
(``"transformer"``). Few, large ops: at batch 1 the cost is the number of kernel calls.
Within an architecture the FAR is sized so its trainable-parameter count matches FVS's within 2 %
(:func:`steering_specs` solves the FAR's hidden / feed-forward width).

The objective (the paper's "Trajectory-Aware Steering Objective"), each term its own function:

* bridge target ``dv*_k = eta beta ((x* - x_k) / max(R_k, R_min) - v_k)`` with ``R_k = 1 - tau_k`` the
  remaining flow time, detached; ``L_bridge`` = mean squared ``dv_k - dv*_k`` (FAR: the residual
  target ``eta beta (x* - x_K)``);
* imitation error per example ``E = w_a mean|x_K - x*|^2 + w_p ADE(D(x_K, v0), Y*)`` (metres; D is
  the differentiable decoder truckvla.actions.actions_to_trajectory); ``L_traj`` = mean E;
* no-regression hinge ``L_nr`` = mean ``[E_theta - E_SFT]_+`` against the matched-noise frozen rollout;
* difficulty weight ``eta = clip(err_SFT / q, 0, 1)``: the frozen rollout's ADE over a reference
  ``q``, a quantile of that error over the training set (:func:`difficulty_reference`);
* ``L_reg`` = ``regularization`` x mean squared correction.

``L = lambda_b L_bridge + lambda_t L_traj + lambda_nr L_nr + L_reg``.

Checkpoints: ``model.safetensors`` + ``config.json`` ({"spec": ..., **meta}), like the expert's.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from truckvla.actions import actions_to_trajectory
from truckvla.expert import ACTION_DIM, ActionExpert, CheckpointError, ContextMemory, fourier_features
from truckvla.flow import SampleResult, euler_sample
from truckvla.timebase import N_FUTURE

Kind = Literal["fvs", "far"]
Arch = Literal["mlp", "transformer"]
KINDS: tuple[str, ...] = ("fvs", "far")
ARCHS: tuple[str, ...] = ("mlp", "transformer")
PARITY_TOLERANCE = 0.02  # FAR vs FVS trainable parameters, relative, per architecture
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"

__all__ = [
    "ARCHS", "KINDS", "PARITY_TOLERANCE", "FinalActionResidual", "FlowVelocitySteering", "ImitationWeights",
    "SteeredRollout", "SteeringHook", "SteeringSpec", "bridge_loss", "bridge_target", "build_steering",
    "correction_penalty", "count_params", "difficulty_reference", "difficulty_weight", "far_sample",
    "final_state", "fvs_sample", "load_steering", "no_regression_loss", "n_trainable", "remaining_time",
    "residual_target", "save_steering", "steering_objective", "steering_specs", "trajectory_error",
]


# ---------------------------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class SteeringSpec:
    """Everything that fixes a steering module's shapes; saved with its checkpoint."""

    kind: Kind  # "fvs" (per-step velocity correction) or "far" (final-action residual)
    arch: Arch  # "mlp" or "transformer"
    hidden_dim: int  # width d of the expert's hidden states h (its d_model)
    width: int  # token width of the module
    layers: int  # MLP: hidden layers (>= 1); transformer: self-attention blocks (>= 1)
    body_width: int = 0  # MLP: width of the hidden layers after the first (0 = width)
    heads: int = 1  # transformer attention heads (divide width)
    ffn_width: int = 0  # transformer feed-forward width
    n_steps: int = 10  # FVS: Euler steps K (size of the step-index embedding)
    n_fourier: int = 4  # FVS: Fourier frequencies of tau
    bound: float = 1.0  # FAR: |delta| <= bound (normalized action units)
    horizon: int = N_FUTURE

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {self.arch!r}")
        for name in ("hidden_dim", "width", "layers", "heads", "n_steps", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.arch == "transformer" and (self.width % self.heads or self.ffn_width < 1):
            raise ValueError(f"transformer needs heads | width and ffn_width >= 1, got {self}")
        if self.kind == "far" and not self.bound > 0:
            raise ValueError(f"bound must be > 0, got {self.bound}")

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.arch}"

    @property
    def out_width(self) -> int:
        """Width of the features entering the zero-initialized output layer."""
        if self.arch == "mlp" and self.layers > 1 and self.body_width:
            return self.body_width
        return self.width


def n_trainable(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


# --------------------------------------------------------------------------------------------- bodies


class _SelfBlock(nn.Module):
    """Pre-norm self-attention over the 64 waypoint tokens + GELU MLP."""

    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.heads = heads
        self.norm_att = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.norm_mlp = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, ffn), nn.GELU(approximate="tanh"), nn.Linear(ffn, d))

    def forward(self, x: Tensor) -> Tensor:
        n, length, d = x.shape
        qkv = self.qkv(self.norm_att(x)).view(n, length, 3, self.heads, d // self.heads)
        qkv = qkv.permute(2, 0, 3, 1, 4)  # [3, N, heads, 64, d / heads]
        att = F.scaled_dot_product_attention(*qkv.unbind(0)).transpose(1, 2).reshape(n, length, d)
        x = x + self.out(att)
        return x + self.mlp(self.norm_mlp(x))


def _body(spec: SteeringSpec) -> nn.Module:
    w = spec.width
    if spec.arch == "mlp":
        parts: list[nn.Module] = []
        for i in range(spec.layers - 1):
            parts += [nn.GELU(approximate="tanh"), nn.Linear(w if i == 0 else spec.out_width, spec.out_width)]
        return nn.Sequential(*parts, nn.GELU(approximate="tanh"))
    return nn.Sequential(*(_SelfBlock(w, spec.heads, spec.ffn_width) for _ in range(spec.layers)),
                         nn.LayerNorm(w))


def _zero_out(d: int) -> nn.Linear:
    out = nn.Linear(d, ACTION_DIM)
    nn.init.zeros_(out.weight)
    nn.init.zeros_(out.bias)
    return out


class FlowVelocitySteering(nn.Module):
    """A(x_k, v_k, h_k, tau_k, k) -> dv_k [N, 64, 2]; zero at initialization."""

    def __init__(self, spec: SteeringSpec):
        super().__init__()
        if spec.kind != "fvs":
            raise ValueError(f"FlowVelocitySteering needs a kind='fvs' spec, got {spec.kind!r}")
        self.spec = spec
        freqs = math.pi * 2.0 ** torch.arange(spec.n_fourier, dtype=torch.float32) / 2
        self.register_buffer("time_freqs", freqs, persistent=False)
        self.in_token = nn.Linear(2 * ACTION_DIM + spec.hidden_dim, spec.width)  # [x_k, v_k, h_k]
        self.in_time = nn.Linear(1 + 2 * spec.n_fourier, spec.width, bias=False)  # Fourier features of tau
        self.step = nn.Embedding(spec.n_steps, spec.width)
        self.body = _body(spec)
        self.out = _zero_out(spec.out_width)
        self._time_cache: dict[tuple, Tensor] = {}  # Fourier features per flow time (constants)

    def _time_features(self, tau: Tensor | float, like: Tensor) -> Tensor:
        """[1 or N, 1 + 2F] Fourier features of tau; a scalar tau's are computed once and reused."""
        tau = torch.as_tensor(tau, dtype=like.dtype, device=like.device)
        if tau.numel() != 1:
            return fourier_features(tau.reshape(-1), self.time_freqs)
        key = (float(tau), like.dtype, like.device)
        feats = self._time_cache.get(key)
        if feats is None:
            feats = self._time_cache[key] = fourier_features(tau.reshape(1), self.time_freqs.to(like.dtype))
        return feats

    def forward(self, x: Tensor, v: Tensor, h: Tensor, tau: Tensor | float, k: int) -> Tensor:
        if not 0 <= k < self.spec.n_steps:
            raise ValueError(f"step index {k} is outside the {self.spec.n_steps} Euler steps of this FVS")
        per_step = self.in_time(self._time_features(tau, x)) + self.step.weight[k]  # [1 or N, width]
        tok = self.in_token(torch.cat((x, v, h), -1)) + per_step.unsqueeze(1)
        return self.out(self.body(tok))


class FinalActionResidual(nn.Module):
    """R(x_K, h_final) -> delta = bound * tanh(out) [N, 64, 2]; zero at initialization."""

    def __init__(self, spec: SteeringSpec):
        super().__init__()
        if spec.kind != "far":
            raise ValueError(f"FinalActionResidual needs a kind='far' spec, got {spec.kind!r}")
        self.spec = spec
        self.in_token = nn.Linear(ACTION_DIM + spec.hidden_dim, spec.width)  # [x_K, h_final] per waypoint
        self.body = _body(spec)
        self.out = _zero_out(spec.out_width)

    def forward(self, x_final: Tensor, h_final: Tensor) -> Tensor:
        tok = self.in_token(torch.cat((x_final, h_final), -1))
        return self.spec.bound * torch.tanh(self.out(self.body(tok)))

    def correct(self, x_final: Tensor, h_final: Tensor) -> Tensor:
        return x_final + self(x_final, h_final)


def build_steering(spec: SteeringSpec) -> FlowVelocitySteering | FinalActionResidual:
    return FlowVelocitySteering(spec) if spec.kind == "fvs" else FinalActionResidual(spec)


def count_params(spec: SteeringSpec) -> int:
    """Trainable parameters of build_steering(spec), in closed form (tests check it against the module)."""
    w, o, d = spec.width, spec.out_width, spec.hidden_dim
    n_scalar = 2 * ACTION_DIM + 1 + 2 * spec.n_fourier if spec.kind == "fvs" else ACTION_DIM
    n = (n_scalar + 1) * w + d * w + (spec.n_steps * w if spec.kind == "fvs" else 0)
    if spec.arch == "mlp":
        if spec.layers > 1:
            n += (w + 1) * o + (spec.layers - 2) * (o + 1) * o
    else:
        f = spec.ffn_width
        n += spec.layers * (4 * w + 4 * w * w + 4 * w + 2 * w * f + f + w) + 2 * w
    return n + (o + 1) * ACTION_DIM


def steering_specs(arch: Arch, *, hidden_dim: int, width: int, layers: int, heads: int = 1,
                   ffn_width: int = 0, n_steps: int = 10, n_fourier: int = 4,
                   bound: float = 1.0) -> tuple[SteeringSpec, SteeringSpec]:
    """(FVS spec, FAR spec) of one architecture with equal trainable-parameter counts (within 2 %).

    FVS has the given sizes. FAR takes fewer inputs (no v, tau or step index), so its free widths are
    solved to match: the MLP's token and hidden widths, or the transformer's feed-forward width (its
    token width stays the FVS's, so the heads still divide it)."""
    fvs = SteeringSpec("fvs", arch, hidden_dim, width, layers, 0, heads, ffn_width, n_steps, n_fourier, 1.0)
    target = count_params(fvs)
    if arch == "mlp":
        base = SteeringSpec("far", arch, hidden_dim, width, layers, 0, heads, ffn_width, n_steps, n_fourier,
                            bound)
        widths = range(max(1, width // 2), 2 * width + 8)
        bodies = widths if layers > 1 else [0]
        candidates = (replace(base, width=w, body_width=b) for w in widths for b in bodies)
    else:
        base = SteeringSpec("far", arch, hidden_dim, width, layers, 0, heads, max(ffn_width, 1), n_steps,
                            n_fourier, bound)
        candidates = (replace(base, ffn_width=f) for f in range(1, 4 * max(ffn_width, 1) + 16))
    # closest count; among counts within a quarter of the tolerance, the shape nearest the FVS's
    scored = [(abs(count_params(c) - target), abs(c.width - width) + abs(c.out_width - width), c)
              for c in candidates]
    best_gap = min(gap for gap, _, _ in scored)
    near = max(best_gap, PARITY_TOLERANCE / 4 * target)
    _, _, best = min((item for item in scored if item[0] <= near), key=lambda item: (item[1], item[0]))
    if best_gap > PARITY_TOLERANCE * target:
        raise ValueError(f"cannot match the {arch} final-action residual to FVS's {target} parameters within "
                         f"2 % (closest: {count_params(best)})")
    return fvs, best


# ------------------------------------------------------------------------------------------- sampling


class SteeringHook:
    """The sampler hook of FVS: returns ``alpha * A(x_k, v_k, h_k, tau_k, k)``; with ``record`` it keeps
    every raw ``dv_k`` (before alpha) in ``self.raw`` for the bridge loss and the regularizer."""

    def __init__(self, fvs: FlowVelocitySteering, alpha: float, record: bool = False):
        self.fvs, self.alpha, self.record = fvs, float(alpha), record
        self.raw: list[Tensor] = []

    def __call__(self, x: Tensor, v: Tensor, h: Tensor, tau: Tensor, k: int) -> Tensor:
        dv = self.fvs(x, v, h, tau, k)
        if self.record:
            self.raw.append(dv)
        return dv * self.alpha


class SteeredRollout(NamedTuple):
    result: SampleResult  # the Euler rollout (x_K = result.actions)
    raw_corrections: Tensor | None  # [K, N, 64, 2] dv_k before alpha, when recorded


def fvs_sample(expert: ActionExpert, fvs: FlowVelocitySteering, context: Tensor | ContextMemory,
               noise: Tensor, *, alpha: float, steps: int | None = None, return_all: bool = False,
               expert_grad: bool = True, record: bool = False) -> SteeredRollout:
    """The FVS-steered Euler rollout from `noise` (truckvla.flow.euler_sample with the FVS hook)."""
    hook = SteeringHook(fvs, alpha, record=record)
    result = euler_sample(expert, context, noise, steps=steps, correction=hook, return_all=return_all,
                          expert_grad=expert_grad)
    return SteeredRollout(result, torch.stack(hook.raw) if record else None)


class _LastHidden:
    """A correction hook that corrects nothing (dv = 0: the rollout stays the plain SFT one bit for bit)
    and keeps the expert's hidden states of the last Euler step, without stacking every step's."""

    def __init__(self):
        self.hidden: Tensor | None = None

    def __call__(self, x: Tensor, v: Tensor, h: Tensor, tau: Tensor, k: int) -> Tensor:
        self.hidden = h
        return torch.zeros_like(v)


def final_state(expert: ActionExpert, context: Tensor | ContextMemory, noise: Tensor, *,
                steps: int | None = None) -> tuple[Tensor, Tensor]:
    """(x_K, h_final) of the frozen SFT rollout from `noise`: the final-action residual's inputs."""
    hook = _LastHidden()
    x_final = euler_sample(expert, context, noise, steps=steps, correction=hook, expert_grad=False).actions
    return x_final, hook.hidden


def far_sample(expert: ActionExpert, far: FinalActionResidual, context: Tensor | ContextMemory,
               noise: Tensor, *, steps: int | None = None) -> tuple[Tensor, Tensor]:
    """(corrected final actions x_K + delta, the unchanged SFT rollout's x_K)."""
    x_final, h_final = final_state(expert, context, noise, steps=steps)
    return far.correct(x_final, h_final), x_final


# ------------------------------------------------------------------------------------------ objective


def remaining_time(taus: Tensor) -> Tensor:
    """R_k = sum_{j >= k} dtau_j = tau_K - tau_k for k = 0..K-1, from the grid taus [K + 1]."""
    return taus[-1] - taus[:-1]


def bridge_target(x_star: Tensor, x_k: Tensor, v_k: Tensor, remaining: Tensor | float, eta: Tensor | float,
                  beta: float, r_min: float) -> Tensor:
    """dv*_k = eta beta ((x* - x_k) / max(R_k, R_min) - v_k), detached.

    x_star [N, 64, 2]; x_k, v_k [N, 64, 2] or stacked [K, N, 64, 2]; remaining a float or [K] (with the
    stacks); eta a float or [N]."""
    if r_min <= 0:
        raise ValueError(f"R_min must be > 0, got {r_min}")
    r = torch.as_tensor(remaining, dtype=x_k.dtype, device=x_k.device).clamp_min(r_min)
    r = r.reshape(-1, 1, 1, 1) if r.dim() == 1 else r
    e = torch.as_tensor(eta, dtype=x_k.dtype, device=x_k.device)
    e = e.reshape(-1, 1, 1) if e.dim() == 1 else e
    return (e * beta * ((x_star - x_k) / r - v_k)).detach()


def residual_target(x_star: Tensor, x_final: Tensor, eta: Tensor | float, beta: float) -> Tensor:
    """The FAR's residual target eta beta (x* - x_K), detached (the bridge with no time left to cover)."""
    e = torch.as_tensor(eta, dtype=x_final.dtype, device=x_final.device)
    e = e.reshape(-1, 1, 1) if e.dim() == 1 else e
    return (e * beta * (x_star - x_final)).detach()


def bridge_loss(dv: Tensor, target: Tensor) -> Tensor:
    """Mean squared deviation of the predicted corrections from the (detached) bridge targets."""
    return (dv - target.detach()).square().mean()


@dataclass(frozen=True)
class ImitationWeights:
    actions: float = 1.0  # weight of the mean squared normalized action error
    positions: float = 1.0  # weight of the mean position error of the decoded trajectory (m)


def trajectory_error(actions: Tensor, x_star: Tensor, v0: Tensor, future: Tensor,
                     weights: ImitationWeights = ImitationWeights()) -> Tensor:
    """Per-example imitation error E [N]: w_a mean (x - x*)^2 + w_p mean_i ||p_i - p*_i|| with p = D(x, v0).

    Differentiable in `actions` (the decoder is); the distance is smoothed at 0 (sqrt(d^2 + 1e-6))."""
    err = weights.actions * (actions - x_star).square().mean((-1, -2))
    if weights.positions:
        pred = actions_to_trajectory(actions, v0, check_finite=False)
        dist = ((pred[..., :2] - future[..., :2]).square().sum(-1) + 1e-6).sqrt()
        err = err + weights.positions * dist.mean(-1)
    return err


def no_regression_loss(e_theta: Tensor, e_sft: Tensor) -> Tensor:
    """Mean over examples of [E_theta - E_SFT]_+ (E_SFT from the matched-noise frozen rollout, detached)."""
    return F.relu(e_theta - e_sft.detach()).mean()


def difficulty_reference(errors: Tensor, quantile: float) -> float:
    """The training-set statistic eta is normalized with: the `quantile` of the frozen rollout's ADE."""
    if not 0 < quantile <= 1:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    errors = errors.detach().reshape(-1).double()
    if errors.numel() == 0:
        raise ValueError("no errors to compute the difficulty reference from")
    return max(float(torch.quantile(errors, quantile)), 1e-6)


def difficulty_weight(err_sft: Tensor, reference: float) -> Tensor:
    """eta = clip(err_SFT / reference, 0, 1) [N]: harder examples (larger frozen error) weigh more."""
    if not reference > 0:
        raise ValueError(f"reference must be > 0, got {reference}")
    return (err_sft.detach() / reference).clamp(0.0, 1.0)


def correction_penalty(dv: Tensor) -> Tensor:
    """Correction magnitude: mean squared dv (FVS) or delta (FAR)."""
    return dv.square().mean()


def steering_objective(*, bridge: Tensor, e_theta: Tensor, e_sft: Tensor, correction: Tensor,
                       lambda_b: float, lambda_t: float, lambda_nr: float,
                       regularization: float) -> tuple[Tensor, dict[str, Tensor]]:
    """L = lambda_b L_bridge + lambda_t L_traj + lambda_nr L_nr + regularization * |correction|^2;
    returns (L, the unweighted terms)."""
    terms = {
        "bridge": bridge,
        "traj": e_theta.mean(),
        "nr": no_regression_loss(e_theta, e_sft),
        "reg": correction_penalty(correction),
    }
    total = (lambda_b * terms["bridge"] + lambda_t * terms["traj"] + lambda_nr * terms["nr"]
             + regularization * terms["reg"])
    return total, terms


# ---------------------------------------------------------------------------------------- checkpoints


def save_steering(directory: str | Path, module: FlowVelocitySteering | FinalActionResidual,
                  meta: dict | None = None, state: dict[str, Tensor] | None = None) -> Path:
    """Write model.safetensors (the given state, default the module's) + config.json {"spec", **meta}."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    spec = asdict(module.spec)
    state = module.state_dict() if state is None else state
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    tmp = directory / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, str(tmp), metadata={"spec": json.dumps(spec, sort_keys=True)})
    tmp.replace(directory / WEIGHTS_FILE)
    tmp = directory / (CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps({"spec": spec, **(meta or {})}, indent=2) + "\n")
    tmp.replace(directory / CONFIG_FILE)
    return directory / WEIGHTS_FILE


def load_steering(directory: str | Path, stage_hint: str | None = None
                  ) -> tuple[FlowVelocitySteering | FinalActionResidual, dict]:
    """Rebuild a saved FVS/FAR from its config.json and load its weights; CheckpointError if absent or
    unfit (naming `stage_hint` to run)."""
    directory = Path(directory)
    weights, config = directory / WEIGHTS_FILE, directory / CONFIG_FILE
    if not weights.is_file() or not config.is_file():
        missing = weights if not weights.is_file() else config
        raise CheckpointError(f"{missing} not found" + (f": run {stage_hint} first" if stage_hint else ""))
    try:
        meta = json.loads(config.read_text())
        spec = SteeringSpec(**meta["spec"])
        state = load_file(str(weights))
    except (OSError, ValueError, KeyError, TypeError, SafetensorError) as e:
        raise CheckpointError(f"{directory}: unreadable steering checkpoint ({e})") from None
    module = build_steering(spec)
    own = module.state_dict()
    if set(own) != set(state) or any(tuple(own[k].shape) != tuple(state[k].shape) for k in own):
        raise CheckpointError(f"{weights}: tensors do not fit the {spec.name} spec {asdict(spec)}")
    module.load_state_dict(state)
    return module, meta
