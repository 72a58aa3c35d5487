"""The loop kit every training loop shares (the expert's, truckvla.training; Stage II's,
truckvla.steer_training): the optimizer, the LR schedule, deterministic batches, when to validate, one
guarded optimizer step, checkpoint selection, and the validation noise."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import torch
from torch import Tensor

from truckvla.config import LoopConfig
from truckvla.seeds import derive_seed

VAL_METRIC = "ade@6.4s"  # what checkpoint selection minimises (validation, never test)
VAL_BATCH = 64  # windows per validation forward

MetricSink = Callable[[dict[str, float], int], None]


class NonFiniteLossError(RuntimeError):
    """The loss or gradient became NaN/Inf; the run stopped with its last good checkpoint kept."""

    def __init__(self, step: int, window_ids: Sequence[str], what: str, checkpoint: Path | None):
        self.step, self.window_ids, self.checkpoint = step, list(window_ids), checkpoint
        kept = f"; last good checkpoint (state before step {step}): {checkpoint}" if checkpoint else ""
        super().__init__(
            f"non-finite {what} at step {step}; batch windows: {', '.join(self.window_ids)}{kept}"
        )


def make_optimizer(parameters: Iterable[Tensor], cfg: LoopConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on matrices only (cfg.lr, cfg.weight_decay); fused where torch has it."""
    parameters = list(parameters)
    decay = [p for p in parameters if p.dim() >= 2]
    no_decay = [p for p in parameters if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    try:  # the fused kernel is several times cheaper than the per-tensor loop on CPU
        return torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.999), eps=1e-8, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.999), eps=1e-8)


def lr_factor(step: int, cfg: LoopConfig) -> float:
    """Multiplier of cfg.lr at (0-based) step: linear warm-up, then cosine to min_lr_ratio."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(cfg.steps - cfg.warmup_steps, 1)
    progress = min((step - cfg.warmup_steps) / span, 1.0)
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


class BatchStream:
    """Window positions of step s: [s*B, (s+1)*B) of concatenated per-epoch permutations."""

    def __init__(self, n: int, batch_size: int, seed: int):
        self.n, self.b, self.seed = n, batch_size, seed
        self._perms: dict[int, Tensor] = {}

    def _perm(self, epoch: int) -> Tensor:
        if epoch not in self._perms:
            if len(self._perms) > 4:
                self._perms.pop(min(self._perms))
            gen = torch.Generator().manual_seed(derive_seed(self.seed, epoch, 1))
            self._perms[epoch] = torch.randperm(self.n, generator=gen)
        return self._perms[epoch]

    def __call__(self, step: int) -> Tensor:
        pos = torch.arange(step * self.b, (step + 1) * self.b)
        epochs, offsets = pos // self.n, pos % self.n
        out = torch.empty(self.b, dtype=torch.long)
        for e in epochs.unique().tolist():
            sel = epochs == e
            out[sel] = self._perm(e)[offsets[sel]]
        return out


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> Tensor:
    """The training-set rows of step `step` (see BatchStream); deterministic."""
    return BatchStream(n, batch_size, seed)(step)


def validation_due(done: int, cfg: LoopConfig) -> bool:
    """Whether a run validates after `done` updates: every val_every, at val_early and at the end."""
    return done % cfg.val_every == 0 or done == cfg.steps or done in cfg.val_early


def apply_lr(opt: torch.optim.Optimizer, cfg: LoopConfig, step: int) -> float:
    """Set the learning rate of (0-based) `step` (warm-up + cosine, :func:`lr_factor`); returns it."""
    lr = cfg.lr * lr_factor(step, cfg)
    for group in opt.param_groups:
        group["lr"] = lr
    return lr


def optimizer_step(
    opt: torch.optim.Optimizer, parameters: Sequence[Tensor], loss: Tensor, grad_clip: float
) -> tuple[str | None, Tensor | None]:
    """Backpropagate `loss`, clip the global gradient norm to `grad_clip` (0: no clipping) and step.
    Returns (None, grad norm), or (what was non-finite, ...) without stepping: the caller stops the run
    with NonFiniteLossError, its weights still those before this step."""
    if not torch.isfinite(loss):
        return "loss", None
    opt.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(parameters, grad_clip if grad_clip > 0 else math.inf)
    if not torch.isfinite(grad_norm):
        return "gradient norm", grad_norm
    opt.step()
    return None, grad_norm


class BestState:
    """Checkpoint selection: the weights of the lowest validation ADE@6.4s so far (ties: the earlier)."""

    def __init__(self, module: torch.nn.Module, step: int, metrics: dict[str, float]):
        self.step, self.metrics = step, metrics
        self.state = {k: v.detach().clone() for k, v in module.state_dict().items()}

    @classmethod
    def restore(cls, step: int, metrics: dict[str, float], state: dict[str, Tensor]) -> BestState:
        best = cls.__new__(cls)
        best.step, best.metrics, best.state = step, metrics, state
        return best

    def offer(self, module: torch.nn.Module, step: int, metrics: dict[str, float]) -> bool:
        """Keep `module`'s weights if `metrics` is the new best; returns whether it was."""
        if metrics[VAL_METRIC] >= self.metrics[VAL_METRIC]:
            return False
        self.step, self.metrics = step, metrics
        self.state = {k: v.detach().clone() for k, v in module.state_dict().items()}
        return True


# ------------------------------------------------------------------------------------------ validation


def val_noise(n: int, samples: int, horizon: int, seed: int) -> Tensor:
    """The fixed validation noise [n, samples, horizon, 2] of `seed`: the same for every model (matched)."""
    return torch.randn(n, samples, horizon, 2, generator=torch.Generator().manual_seed(seed))
