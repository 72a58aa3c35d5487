"""The flow-matching action expert: a small transformer over the 64 waypoints' action tokens.

Inputs and outputs
------------------
* ``x``: the noisy normalized action state ``[N, 64, 2]`` (accel, curvature; see truckvla.actions);
* ``tau``: flow time ``[N]`` (or a scalar) in [0, 1]; 0 is pure noise, 1 the data end;
* the context: cached frozen-backbone tokens ``z`` ``[B, M, C]`` (any number M of tokens of width C,
  e.g. image and ego-history tokens from the embed cache), or a :class:`ContextMemory` made from
  them once by :meth:`ActionExpert.encode_context` and reused over all Euler steps;
* output: the flow velocity ``v`` ``[N, 64, 2]`` and, on request, the final hidden states ``h``
  ``[N, 64, d_model]`` per waypoint (what FVS and the final-action residual condition on).

``N`` may be a multiple ``G`` of the context batch ``B``: rows ``b*G .. b*G+G-1`` of ``x`` are ``G``
candidates for window ``b`` (best-of-16 sampling). The context is then *logically* repeated G
times without being copied: the cross-attention folds the candidates into the query axis of their
window (``[B, G*64, d]`` queries against ``[B, M, d]`` keys), which is exactly the repeated-context
result because every query attends independently.

Architecture (like Alpamayo's action expert, scaled to a CPU)
------------------------------------------------------------
* action tokens (ExpertConfig ``chunk``): each of the 64 / chunk tokens holds ``chunk`` consecutive
  waypoints (default 4: 16 tokens of 0.4 s; chunk = 1 is a token per waypoint). A token's input is
  the Fourier features ``[s, sin(w_j s), cos(w_j s)]`` of its waypoints' normalized acceleration and
  curvature, then of the flow time tau, concatenated, through a 2-layer MLP to ``d_model``, plus a
  learned per-token position embedding. Every matmul scales with the token count, so a step costs
  about 40 % of the per-waypoint one (docs/experiments.md section 8);
* trainable context projection: LayerNorm -> Linear(C -> d) -> LayerNorm over the cached tokens
  (the frozen backbone has no trainable weights; this is where the expert adapts to it);
* ``n_layers`` pre-norm blocks: self-attention over the action tokens, cross-attention to the
  projected context, a SiLU MLP of width ``ffn_mult * d``; each block's cross-attention keys/values
  are computed once per context (:class:`ContextMemory`), not once per Euler step;
* final LayerNorm and an out-projection to 2 per waypoint of the token; ``h`` is that LayerNorm's
  output per waypoint (a token's state repeated for each of its waypoints), so FVS and the
  final-action residual see [N, 64, d] whatever the chunk.

FLOW SPACE (ExpertConfig ``prior``, ``flow_scale``, ``ego_input``)
-----------------------------------------------------------------
Driving actions are tiny next to unit noise: the normalized curvature of a highway drive varies by
~0.03 around the vehicle's current one, and a 0.003 error is a metre at 6.4 s. So the flow does not
start from ``N(0, I)`` but from ``x_0 = prior + s * eps``:

* ``prior`` [B, 64, 2]: with ``prior = "turn_rate"`` the constant-turn-rate plan of the window's own
  history (acceleration 0, curvature = yaw rate / speed, :func:`turn_rate_prior`), read from the history
  span of the context (the last 16 tokens; truckvla.backbones.base.history_from_tokens), so every
  caller keeps passing just the context; "none" is the plain ``N(0, I)`` flow;
* ``s`` [64, 2] (the ``flow_scale`` buffer): with "fitted", the per-waypoint std of ``x* - prior``
  over the Base training corpus (:meth:`ActionExpert.fit_flow_scale`), saved with the weights and
  inherited by every model fine-tuned from it; "unit" keeps 1.

The network sees ``y = (x - prior) / s`` and returns ``v = s * v_y``, so in action space the
interpolant, the velocity target ``x* - x_0`` and every sampler and steering rule are unchanged; the
training loss is the MSE in the standardized space (truckvla.flow.cfm_loss). ``ego_input`` adds an
MLP of the 16 decoded history poses and the prior curvature to every action token.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from truckvla.actions import NATIVE_NORM
from truckvla.backbones.base import history_from_tokens
from truckvla.config import ExpertConfig
from truckvla.timebase import DT, N_FUTURE, N_HISTORY

ACTION_DIM = 2
PRIOR_FIT_POSES = 10  # the last 1.0 s of history: the prior's yaw rate is their least-squares slope
PRIOR_MIN_SPEED = 1.0  # m/s: below it the curvature prior divides by this (no blow-up at standstill)
FLOW_SCALE_FLOOR = 1e-3  # smallest fitted noise scale (normalized action units)

__all__ = [
    "ACTION_DIM",
    "ActionExpert",
    "CheckpointError",
    "ContextMemory",
    "ExpertOutput",
    "turn_rate_prior",
    "fourier_features",
    "load_expert",
    "read_checkpoint",
    "save_expert",
    "check_state_fits",
    "state_fingerprint",
]


class ContextMemory(NamedTuple):
    """The context projected once: per block the cross-attention keys and values [B, heads, M, hd],
    the flow's prior (the noise centre in action space, [B, 64, 2]) and the ego features [B, d]."""

    kv: tuple[tuple[Tensor, Tensor], ...]
    prior: Tensor
    ego: Tensor | None = None

    @property
    def batch(self) -> int:
        return self.kv[0][0].shape[0]

    def rows(self, start: int, stop: int) -> ContextMemory:
        """The memory of windows start .. stop - 1."""
        return ContextMemory(
            tuple((k[start:stop], v[start:stop]) for k, v in self.kv),
            self.prior[start:stop],
            None if self.ego is None else self.ego[start:stop],
        )


class ExpertOutput(NamedTuple):
    velocity: Tensor  # [N, 64, 2]
    hidden: Tensor | None  # [N, 64, d_model] final hidden states, when asked for


def fourier_features(s: Tensor, freqs: Tensor) -> Tensor:
    """[..., ] scalars -> [..., 1 + 2F]: the value, then sin and cos at each angular frequency."""
    ang = s.unsqueeze(-1) * freqs
    return torch.cat((s.unsqueeze(-1), ang.sin(), ang.cos()), -1)


class _Block(nn.Module):
    def __init__(self, d: int, n_heads: int, ffn_mult: int):
        super().__init__()
        self.n_heads = n_heads
        # No biases inside the blocks (LayerNorm supplies the offsets): fewer reductions per step.
        self.norm_self = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d, bias=False)
        self.out_self = nn.Linear(d, d, bias=False)
        self.norm_cross = nn.LayerNorm(d)
        self.q_cross = nn.Linear(d, d, bias=False)
        self.kv_cross = nn.Linear(d, 2 * d, bias=False)
        self.out_cross = nn.Linear(d, d, bias=False)
        self.norm_mlp = nn.LayerNorm(d)
        self.mlp = nn.Sequential(
            nn.Linear(d, ffn_mult * d, bias=False), nn.SiLU(), nn.Linear(ffn_mult * d, d, bias=False)
        )

    def _heads(self, t: Tensor) -> Tensor:  # [B, L, d] -> [B, H, L, hd]
        b, n, d = t.shape
        return t.view(b, n, self.n_heads, d // self.n_heads).transpose(1, 2)

    @staticmethod
    def _merge(t: Tensor) -> Tensor:  # [B, H, L, hd] -> [B, L, d]
        b, h, n, hd = t.shape
        return t.transpose(1, 2).reshape(b, n, h * hd)

    def memory(self, m: Tensor) -> tuple[Tensor, Tensor]:
        k, v = self.kv_cross(m).chunk(2, -1)
        return self._heads(k), self._heads(v)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor]) -> Tensor:
        n, length, d = x.shape
        q, k, v = self.qkv(self.norm_self(x)).chunk(3, -1)
        att = F.scaled_dot_product_attention(self._heads(q), self._heads(k), self._heads(v))
        x = x + self.out_self(self._merge(att))
        # Cross-attention: the G candidates of each window share its keys/values (folded into queries).
        mk, mv = kv
        b = mk.shape[0]
        q = self.q_cross(self.norm_cross(x)).reshape(b, (n // b) * length, d)
        att = self._merge(F.scaled_dot_product_attention(self._heads(q), mk, mv))
        x = x + self.out_cross(att).reshape(n, length, d)
        return x + self.mlp(self.norm_mlp(x))


class ActionExpert(nn.Module):
    """v_phi(x_tau, tau, z): see the module docstring. Built from an ExpertConfig and the context width."""

    def __init__(self, cfg: ExpertConfig, context_dim: int, horizon: int = N_FUTURE):
        super().__init__()
        self.cfg, self.context_dim, self.horizon = cfg, context_dim, horizon
        d = cfg.d_model
        # Angular frequencies: actions are ~N(0, 1) (longest period 8 covers +-4 sigma), tau in [0, 1].
        action_freqs = math.pi / 4 * 2.0 ** torch.arange(cfg.n_fourier, dtype=torch.float32)
        time_freqs = math.pi * 2.0 ** torch.arange(cfg.n_fourier, dtype=torch.float32) / 2
        self.register_buffer("action_freqs", action_freqs, persistent=False)
        self.register_buffer("time_freqs", time_freqs, persistent=False)
        if horizon % cfg.chunk:
            raise ValueError(f"chunk: must divide the horizon of {horizon} waypoints, got {cfg.chunk}")
        self.n_tokens = horizon // cfg.chunk
        n_feat = (2 * cfg.chunk + 1) * (1 + 2 * cfg.n_fourier)
        self.in_proj = nn.Sequential(nn.Linear(n_feat, d), nn.SiLU(), nn.Linear(d, d))
        self.pos = nn.Parameter(torch.randn(self.n_tokens, d) * 0.02)
        self.ctx_proj = nn.Sequential(nn.LayerNorm(context_dim), nn.Linear(context_dim, d), nn.LayerNorm(d))
        self.blocks = nn.ModuleList(_Block(d, cfg.n_heads, cfg.ffn_mult) for _ in range(cfg.n_layers))
        self.norm_out = nn.LayerNorm(d)
        self.out_proj = nn.Linear(d, ACTION_DIM * cfg.chunk)
        # Ego features: the 16 decoded history poses (x, y, yaw, speed, scaled) and the prior curvature.
        self.ego_proj = (
            nn.Sequential(nn.Linear(N_HISTORY * 4 + 1, d), nn.SiLU(), nn.Linear(d, d))
            if cfg.ego_input
            else None
        )
        # Per-waypoint noise scale of the flow space (FLOW SPACE above); a fitted one is saved with the model.
        fitted = cfg.flow_scale == "fitted"
        self.register_buffer("flow_scale", torch.ones(horizon, ACTION_DIM), persistent=fitted)

    # -- description ---------------------------------------------------------------------------

    def spec(self) -> dict:
        """Everything that fixes the parameter shapes: saved with checkpoints and compared on load."""
        return {"expert": asdict(self.cfg), "context_dim": self.context_dim, "horizon": self.horizon}

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def flops_per_sample(self, n_context: int) -> int:
        """Multiply-adds x 2 of one forward pass for one action sequence (matmuls and attention only),
        with the context projected once per sample (training: one velocity per context)."""
        d, f, length, m = self.cfg.d_model, self.cfg.ffn_mult, self.n_tokens, n_context
        n_in, n_out = self.in_proj[0].in_features, self.out_proj.out_features
        per_token = n_in * d + d * d + self.n_layers_macs(d, f, length, m) + d * n_out
        context = m * self.context_dim * d + self.cfg.n_layers * m * 2 * d * d
        return 2 * (length * per_token + context)

    def n_layers_macs(self, d: int, f: int, length: int, m: int) -> int:
        # per action token and block: qkv + out (4d^2), cross q + out (2d^2), mlp (2 f d^2),
        # attention scores and mixing: self 2*length*d, cross 2*m*d
        return self.cfg.n_layers * ((6 + 2 * f) * d * d + 2 * length * d + 2 * m * d)

    # -- forward -------------------------------------------------------------------------------

    def encode_context(self, context: Tensor) -> ContextMemory:
        """[B, M, C] cached tokens -> the per-block cross-attention keys/values (once per context)."""
        if context.dim() != 3 or context.shape[-1] != self.context_dim:
            raise ValueError(f"context must be [B, M, {self.context_dim}], got {tuple(context.shape)}")
        m = self.ctx_proj(context)
        kv = tuple(block.memory(m) for block in self.blocks)
        if self.cfg.prior == "none" and self.ego_proj is None:
            return ContextMemory(kv, context.new_zeros(context.shape[0], self.horizon, ACTION_DIM))
        if context.shape[1] < N_HISTORY:
            raise ValueError(f"prior/ego_input read the last {N_HISTORY} context tokens (the history span); "
                             f"the context has {context.shape[1]}")
        poses = history_from_tokens(context[:, -N_HISTORY:])
        prior = turn_rate_prior(poses, self.horizon)
        if self.cfg.prior == "none":
            prior = torch.zeros_like(prior)
        ego = None
        if self.ego_proj is not None:
            ego = self.ego_proj(torch.cat((poses.flatten(1), turn_rate_prior(poses, 1)[:, 0, 1:]), -1))
        return ContextMemory(kv, prior, ego)

    def source(self, noise: Tensor, memory: ContextMemory) -> Tensor:
        """The flow's x_0 from standard noise [N, 64, 2]: prior + flow_scale * noise (FLOW SPACE)."""
        return _per_candidate(memory.prior, noise.shape[0]) + self.flow_scale * noise

    @torch.no_grad()
    def fit_flow_scale(self, actions: Tensor, context: Tensor) -> Tensor:
        """Set the noise scale to the per-waypoint std of (x* - prior) over training windows (actions
        [N, 64, 2], their contexts [N, M, C]); returns it. Only for flow_scale = "fitted"."""
        if self.cfg.flow_scale != "fitted":
            raise ValueError("fit_flow_scale: the expert's flow_scale is 'unit'")
        if actions.shape[0] < 2:
            raise ValueError(f"fit_flow_scale: needs at least 2 training windows, got {actions.shape[0]}")
        residual = actions - self.encode_context(context).prior
        self.flow_scale.copy_(residual.std(0).clamp(min=FLOW_SCALE_FLOOR))
        return self.flow_scale.clone()

    def forward(
        self, x: Tensor, tau: Tensor | float, context: Tensor | ContextMemory, return_hidden: bool = False
    ) -> ExpertOutput:
        if x.dim() != 3 or x.shape[1:] != (self.horizon, ACTION_DIM):
            raise ValueError(f"x must be [N, {self.horizon}, {ACTION_DIM}], got {tuple(x.shape)}")
        memory = context if isinstance(context, ContextMemory) else self.encode_context(context)
        n = x.shape[0]
        if n % memory.batch:
            raise ValueError(f"x batch {n} must be a multiple of the context batch {memory.batch}")
        tau = torch.as_tensor(tau, dtype=x.dtype, device=x.device).expand(n)
        y = (x - _per_candidate(memory.prior, n)) / self.flow_scale
        freqs = self.action_freqs
        waypoints = torch.cat((fourier_features(y[..., 0], freqs), fourier_features(y[..., 1], freqs)), -1)
        feats = torch.cat(  # a token's features: its `chunk` waypoints', then the flow time's
            (
                waypoints.reshape(n, self.n_tokens, -1),
                fourier_features(tau, self.time_freqs).unsqueeze(1).expand(n, self.n_tokens, -1),
            ),
            -1,
        )
        hid = self.in_proj(feats) + self.pos
        if memory.ego is not None:
            hid = hid + _per_candidate(memory.ego, n).unsqueeze(1)
        for block, kv in zip(self.blocks, memory.kv, strict=True):
            hid = block(hid, kv)
        hid = self.norm_out(hid)
        velocity = self.out_proj(hid).reshape(n, self.horizon, ACTION_DIM) * self.flow_scale
        if not return_hidden:
            return ExpertOutput(velocity, None)
        return ExpertOutput(velocity, hid.repeat_interleave(self.cfg.chunk, 1) if self.cfg.chunk > 1 else hid)


def _per_candidate(t: Tensor, n: int) -> Tensor:
    """Rows of a per-window tensor [B, ...] repeated for the n // B consecutive candidates of each window."""
    g = n // t.shape[0]
    return t if g == 1 else t.repeat_interleave(g, 0)


def turn_rate_prior(poses: Tensor, horizon: int = N_FUTURE) -> Tensor:
    """The constant-turn-rate, constant-velocity plan in the action space, [B, horizon, 2] normalized:
    acceleration 0 and the curvature yaw_rate / max(v0, PRIOR_MIN_SPEED), the yaw rate being the
    least-squares slope of the last PRIOR_FIT_POSES history yaws. poses [B, 16, 4] (x, y, yaw, speed)."""
    t = torch.arange(PRIOR_FIT_POSES, dtype=poses.dtype, device=poses.device) * DT
    t = t - t.mean()
    yaw_rate = (poses[:, -PRIOR_FIT_POSES:, 2] * t).sum(1) / t.square().sum()
    curvature = yaw_rate / poses[:, -1, 3].abs().clamp(min=PRIOR_MIN_SPEED)
    accel = torch.zeros_like(curvature)
    return NATIVE_NORM.normalize(accel, curvature)[:, None].expand(-1, horizon, -1).contiguous()


# ---------------------------------------------------------------------------------------------
# checkpoints: safetensors weights + a JSON config, never pickles
# ---------------------------------------------------------------------------------------------

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not fit the expert; the message says which and why."""


def state_fingerprint(state: dict[str, Tensor]) -> str:
    """md5 of a state dict's names, shapes and bytes (identifies an initialization)."""
    h = hashlib.md5()
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_expert(
    directory: str | Path,
    expert: ActionExpert,
    meta: dict | None = None,
    state: dict[str, Tensor] | None = None,
) -> Path:
    """Write ``model.safetensors`` (the given state, default the expert's) and ``config.json``
    ({"spec": expert.spec(), **meta}) into `directory`. Returns the weights path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = expert.state_dict() if state is None else state
    spec = expert.spec()
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    tmp = directory / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, str(tmp), metadata={"spec": json.dumps(spec, sort_keys=True)})
    tmp.replace(directory / WEIGHTS_FILE)
    config = {"spec": spec, **(meta or {})}
    tmp = directory / (CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps(config, indent=2) + "\n")
    tmp.replace(directory / CONFIG_FILE)
    return directory / WEIGHTS_FILE


def read_checkpoint(directory: str | Path, stage_hint: str | None = None) -> tuple[dict[str, Tensor], dict]:
    """(state dict, config) of a saved expert; CheckpointError naming what to run if it is absent."""
    directory = Path(directory)
    weights, config = directory / WEIGHTS_FILE, directory / CONFIG_FILE
    if not weights.is_file() or not config.is_file():
        missing = weights if not weights.is_file() else config
        hint = f": run {stage_hint} first" if stage_hint else ""
        raise CheckpointError(f"{missing} not found{hint}")
    try:
        meta = json.loads(config.read_text())
        state = load_file(str(weights))
    except (OSError, ValueError, SafetensorError) as e:
        raise CheckpointError(f"{directory}: unreadable checkpoint ({e})") from None
    if "spec" not in meta:
        raise CheckpointError(f"{config}: no 'spec' entry; not an expert checkpoint")
    return state, meta


def check_state_fits(expert: ActionExpert, state: dict[str, Tensor], spec: dict | None, source: str) -> None:
    """Raise CheckpointError unless `state` (saved with `spec`) has exactly the expert's parameters and
    shapes. The message names the first mismatching tensor with both shapes and both configs."""
    own = expert.state_dict()
    mine = expert.spec()
    config_note = ""
    if spec is not None and spec != mine:
        config_note = (
            f" (checkpoint config {json.dumps(spec, sort_keys=True)}; "
            f"expert config {json.dumps(mine, sort_keys=True)})"
        )
    for name, tensor in own.items():
        if name not in state:
            raise CheckpointError(
                f"{source}: parameter {name} (shape {list(tensor.shape)} in the expert) is "
                f"missing from the checkpoint{config_note}"
            )
        if tuple(state[name].shape) != tuple(tensor.shape):
            raise CheckpointError(
                f"{source}: parameter {name} has shape {list(state[name].shape)} in the checkpoint but "
                f"{list(tensor.shape)} in the expert{config_note}"
            )
    extra = sorted(set(state) - set(own))
    if extra:
        raise CheckpointError(
            f"{source}: unexpected parameter {extra[0]} (shape {list(state[extra[0]].shape)}) "
            f"in the checkpoint; the expert has no such tensor{config_note}"
        )
    if spec is not None and spec != mine:
        raise CheckpointError(f"{source}: the checkpoint's config does not match the expert's{config_note}")


def load_expert(
    directory: str | Path, *, expected: ActionExpert | None = None, stage_hint: str | None = None
) -> tuple[ActionExpert, dict]:
    """Rebuild a saved expert (from its config.json) and load its weights; returns (expert, config).

    With `expected`, the checkpoint must fit that expert's config and shapes (CheckpointError naming
    both shapes otherwise) and its weights are loaded into `expected` itself.
    """
    state, meta = read_checkpoint(directory, stage_hint)
    spec = meta["spec"]
    if expected is None:
        try:
            cfg = ExpertConfig(**spec["expert"])
            expert = ActionExpert(cfg, int(spec["context_dim"]), int(spec.get("horizon", N_FUTURE)))
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"{directory}/{CONFIG_FILE}: bad spec {spec!r} ({e})") from None
    else:
        expert = expected
    check_state_fits(expert, state, spec, str(Path(directory) / WEIGHTS_FILE))
    expert.load_state_dict(state)
    return expert, meta
