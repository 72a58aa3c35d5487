"""The training loop every trained expert shares (Base, the three SFT runs, every sweep member).

* AdamW (decay on matrices only), linear warm-up then cosine decay, global-norm gradient clipping,
  a fixed update budget ``cfg.steps``;
* deterministic batches: step s draws window positions ``[s*B, (s+1)*B)`` of an endless stream of
  per-epoch permutations seeded by (seed, epoch), and its noise and flow times from (seed, s). A run
  is therefore a pure function of (config, data, initial weights, thread count), and resuming at
  step s replays exactly what an uninterrupted run would have done;
* validation: ADE@6.4s (scenario-equal mean, metres) of ``cfg.val_samples`` K-step Euler rollouts
  per window (errors averaged) from fixed seeded noise (``cfg.val_seed``: the same noise for every
  model, ``torch.randn(N, samples, 64, 2)`` in window order), decoded with D from the window's v0;
  plus the flow-matching loss at fixed seeded (eps, tau). Run at step 0, every ``val_every`` steps,
  at the ``val_early`` steps and at the end; the best checkpoint is the lowest validation ADE (ties:
  the earlier), so selection never sees test data. With ``cfg.ema_decay > 0`` the validated and kept
  weights are an exponential moving average of the trained ones;
* checkpoints: ``work_dir/last.safetensors`` (weights, optimizer state, best weights so far) +
  ``last.json`` (step, losses, validation history, a fingerprint of config + data + init + code) every
  ``checkpoint_every`` steps; the selected model goes to ``out_dir/model.safetensors`` +
  ``config.json`` (truckvla.expert.save_expert). A run whose ``work_dir`` holds a checkpoint with
  the same fingerprint resumes from it; the final weights equal an uninterrupted run's bit for bit;
* a non-finite loss or gradient stops the run with :class:`NonFiniteLossError` naming the step and
  the batch's window ids; the state before that step is written as the last good checkpoint.

Contexts come from any :class:`truckvla.contexts.ContextSource` (the embed cache, or ``TensorContexts`` in
tests); the windows a run needs are read once up front when they fit in ``PRELOAD_MAX_BYTES``. The loop
kit (optimizer, schedule, batches, selection) is truckvla.loop's, shared with Stage II.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from functools import cache
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor
from tqdm import tqdm

from truckvla.actions import actions_to_trajectory
from truckvla.config import TrainConfig
from truckvla.contexts import ContextSource, Preloaded
from truckvla.datasets import WindowSet
from truckvla.device import autocast, device_of, randn, torch_threads
from truckvla.expert import ActionExpert, CheckpointError, check_state_fits, save_expert, state_fingerprint
from truckvla.flow import best_of, cfm_loss, sample_tau
from truckvla.loop import (
    VAL_BATCH,
    VAL_METRIC,
    BatchStream,
    BestState,
    MetricSink,
    NonFiniteLossError,
    apply_lr,
    make_optimizer,
    optimizer_step,
    val_noise,
    validation_due,
)
from truckvla.metrics import ade, fde, scenario_equal_mean
from truckvla.seeds import derive_seed, step_generator

LAST = "last"


@dataclass
class TrainResult:
    best_step: int  # step of the selected (lowest validation ADE) weights; 0 = the initialization
    best_val: dict[str, float]  # validation metrics at best_step
    final_val: dict[str, float]  # validation metrics after the last step
    history: list[dict] = field(default_factory=list)  # [{"step", "ade@6.4s", "fde@6.4s", "fm_loss"}]
    losses: list[float] = field(default_factory=list)  # training FM loss of every step
    resumed_from: int | None = None  # the step a resumed run started at
    wall_s: float = 0.0  # time of this call (training, validation, checkpoints)
    train_s: float = 0.0  # time inside optimizer steps only (this call)
    checkpoint: Path | None = None  # out_dir/model.safetensors

    def steps_per_s(self, steps: int) -> float:
        return steps / self.train_s if self.train_s else math.nan


@torch.no_grad()
def validate(
    expert: ActionExpert,
    windows: WindowSet,
    contexts: ContextSource | Preloaded,
    seed: int,
    samples: int = 1,
    steps: int | None = None,
) -> dict[str, float]:
    """Seeded-noise validation: ADE@6.4s / FDE@6.4s (scenario-equal means, metres) of `samples` Euler
    rollouts per window (noise drawn with `seed` in window order, errors averaged over the draws;
    all draws of a window share its context in one batch), and the FM loss at seeded (eps, tau).
    Deterministic for a given expert, window set, seed and sample count; runs where the expert is."""
    if len(windows) == 0:
        raise ValueError("validation set is empty")
    device = device_of(expert)
    windows = windows.to(device)
    if not isinstance(contexts, Preloaded):
        contexts = Preloaded(contexts, windows.window_ids, device=device)
    was_training = expert.training
    expert.eval()
    noise = val_noise(len(windows), samples, expert.horizon, seed).to(device)
    fm_gen = torch.Generator().manual_seed(derive_seed(seed, 2))
    eps = randn((len(windows), expert.horizon, 2), fm_gen, device)
    tau = sample_tau(len(windows), fm_gen, beta=1.0, device=device)  # uniform
    ades, fdes, fm = [], [], 0.0
    per_batch = max(VAL_BATCH // samples, 1)
    for start in range(0, len(windows), per_batch):
        rows = torch.arange(start, min(start + per_batch, len(windows)))
        memory = expert.encode_context(contexts[rows].to(device))
        actions = best_of(expert, memory, noise[rows], steps=steps)  # [b, S, 64, 2]
        pred = actions_to_trajectory(actions, windows.v0[rows, None], check_finite=False)
        gt = windows.future[rows, None].expand_as(pred)
        ades.append(ade(pred, gt).mean(1))
        fdes.append(fde(pred, gt).mean(1))
        loss = cfm_loss(expert, windows.actions[rows], memory, eps=eps[rows], tau=tau[rows])
        fm += float(loss) * len(rows)
    expert.train(was_training)
    out = {
        VAL_METRIC: scenario_equal_mean(torch.cat(ades), windows.scenario_ids),
        "fde@6.4s": scenario_equal_mean(torch.cat(fdes), windows.scenario_ids),
        "fm_loss": fm / len(windows),
    }
    if not all(math.isfinite(v) for v in out.values()):
        raise NonFiniteLossError(-1, windows.window_ids[:8], f"validation metrics {out}", None)
    return out


# --------------------------------------------------------------------------------------- checkpoints


@cache
def code_fingerprint() -> str:
    """md5 of the truckvla package's Python sources: a checkpoint written by other code is not resumed
    (its weights were trained by another loss, model or data pipeline)."""
    h = hashlib.md5()
    package = Path(__file__).resolve().parent
    for path in sorted(package.rglob("*.py")):
        h.update(str(path.relative_to(package)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _fingerprint(
    expert: ActionExpert, cfg: TrainConfig, train: WindowSet, val: WindowSet, init: str, extra: dict | None
) -> str:
    h = hashlib.md5()
    payload = {
        "spec": expert.spec(),
        "train": asdict(cfg),
        "init": init,
        "extra": extra or {},
        "code": code_fingerprint(),
        "train_windows": list(train.window_ids),
        "val_windows": list(val.window_ids),
    }
    h.update(json.dumps(payload, sort_keys=True).encode())
    for t in (train.actions, val.actions, train.v0, val.v0):
        h.update(t.cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _save_last(
    work_dir: Path,
    expert: ActionExpert,
    opt: torch.optim.Optimizer,
    best_state: dict[str, Tensor],
    meta: dict,
    ema: dict[str, Tensor] | None = None,
) -> Path:
    work_dir.mkdir(parents=True, exist_ok=True)
    tensors = {f"model/{k}": v.detach().clone() for k, v in expert.state_dict().items()}
    tensors.update({f"best/{k}": v for k, v in best_state.items()})
    tensors.update({f"ema/{k}": v.clone() for k, v in (ema or {}).items()})
    opt_state = opt.state_dict()
    for idx, st in opt_state["state"].items():
        for key, value in st.items():
            tensors[f"optim/{idx}/{key}"] = value.detach().clone().reshape(-1) if value.dim() == 0 else value
    groups = opt_state["param_groups"]
    weights = work_dir / f"{LAST}.safetensors"
    tmp = weights.with_suffix(".tmp")
    save_file({k: v.cpu().contiguous() for k, v in tensors.items()}, str(tmp))
    tmp.replace(weights)
    (work_dir / f"{LAST}.json.tmp").write_text(json.dumps({**meta, "param_groups": groups}) + "\n")
    (work_dir / f"{LAST}.json.tmp").replace(work_dir / f"{LAST}.json")
    return weights


def _load_last(
    work_dir: Path, expert: ActionExpert, opt: torch.optim.Optimizer, fingerprint: str
) -> tuple[dict, dict[str, Tensor], dict[str, Tensor]] | None:
    weights, meta_path = work_dir / f"{LAST}.safetensors", work_dir / f"{LAST}.json"
    if not (weights.is_file() and meta_path.is_file()):
        return None
    meta = json.loads(meta_path.read_text())
    if meta.get("fingerprint") != fingerprint:
        print(f"note: {weights} belongs to another run (config, data, init or code differ); starting fresh")
        return None
    tensors = load_file(str(weights))
    model = {k[len("model/") :]: v for k, v in tensors.items() if k.startswith("model/")}
    best = {k[len("best/") :]: v for k, v in tensors.items() if k.startswith("best/")}
    ema = {k[len("ema/") :]: v for k, v in tensors.items() if k.startswith("ema/")}
    check_state_fits(expert, model, meta.get("spec"), str(weights))
    expert.load_state_dict(model)
    state: dict[int, dict[str, Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("optim/"):
            _, idx, key = k.split("/")
            state.setdefault(int(idx), {})[key] = v.reshape(()) if key == "step" else v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    return meta, best, ema


class _EMA:
    """Exponential moving average of the weights, decay min(decay, (1 + n) / (WARM_UP + n)) after n
    updates (so early averages are not anchored at the initialization)."""

    WARM_UP = 10  # the average spans about the last n / (WARM_UP - 1) updates until decay caps it

    def __init__(self, expert: ActionExpert, decay: float, state: dict[str, Tensor] | None = None):
        self.expert, self.decay = expert, decay
        own = expert.state_dict()
        self.state = state if state else {k: v.detach().clone() for k, v in own.items()}

    def update(self, n_updates: int) -> None:
        d = min(self.decay, (1 + n_updates) / (self.WARM_UP + n_updates))
        with torch.no_grad():
            for k, v in self.expert.state_dict().items():
                if v.is_floating_point():
                    self.state[k].lerp_(v, 1.0 - d)
                else:
                    self.state[k].copy_(v)

    def swap(self) -> None:
        """Exchange the live weights and the average (call twice to restore)."""
        with torch.no_grad():
            for k, v in self.expert.state_dict().items():
                tmp = v.clone()
                v.copy_(self.state[k])
                self.state[k].copy_(tmp)


# ------------------------------------------------------------------------------------------ the loop

# ------------------------------------------------------------------------------------------ the loop


def train_expert(
    expert: ActionExpert,
    train: WindowSet,
    val: WindowSet,
    contexts: ContextSource,
    cfg: TrainConfig,
    out_dir: str | Path,
    *,
    work_dir: str | Path | None = None,
    init: str = "scratch",
    fingerprint_extra: dict | None = None,
    meta: dict | None = None,
    log: MetricSink | None = None,
    progress: bool = True,
    desc: str = "train",
    stop_after: int | None = None,
    device: torch.device | str = "cpu",
    amp: bool = False,
) -> TrainResult:
    """Train `expert` in place on `train` for cfg.steps updates, select on `val`, save to `out_dir`.

    `init` names the initialization (e.g. "base:<md5>") for the resume fingerprint and the saved
    config; `fingerprint_extra` adds anything else that must match to resume (e.g. data hashes).
    `log(metrics, step)` receives {"train/fm_loss", "train/lr", "train/grad_norm"} every step and
    {"val/ade@6.4s", ...} at each validation. `stop_after` ends the call after that many steps
    (simulates an interruption; the run can be resumed). `device` is where it trains (the expert,
    the windows and their contexts move there; every random draw stays on the CPU, truckvla/device.py),
    `amp` its bf16 autocast on CUDA. Returns the TrainResult; the selected weights end up in the expert
    (on `device`) and in ``out_dir/model.safetensors``.
    """
    if len(train) == 0:
        raise ValueError("the training set is empty")
    out_dir = Path(out_dir)
    work_dir = Path(work_dir) if work_dir is not None else out_dir / "checkpoint"
    with torch_threads(cfg.threads):
        return _train(expert, train, val, contexts, cfg, out_dir, work_dir, init, fingerprint_extra,
                      meta or {}, log, progress, desc, stop_after, torch.device(device), amp)


def _train(
    expert,
    train,
    val,
    contexts,
    cfg,
    out_dir,
    work_dir,
    init,
    fingerprint_extra,
    meta,
    log,
    progress,
    desc,
    stop_after,
    device,
    amp,
) -> TrainResult:
    t_call = time.perf_counter()
    if contexts.n_tokens <= 0 or contexts.dim != expert.context_dim:
        raise CheckpointError(
            f"context tokens are [{contexts.n_tokens}, {contexts.dim}] but the expert "
            f"projects context width {expert.context_dim}"
        )
    init_fp = state_fingerprint(expert.state_dict())
    fingerprint = _fingerprint(expert, cfg, train, val, f"{init}:{init_fp}", fingerprint_extra)
    expert.to(device)
    train, val = train.to(device), val.to(device)
    opt = make_optimizer(expert.parameters(), cfg)
    train_ctx = Preloaded(contexts, train.window_ids, device=device)
    val_ctx = Preloaded(contexts, val.window_ids, device=device)
    stream = BatchStream(len(train), cfg.batch_size, cfg.seed)

    resumed = _load_last(work_dir, expert, opt, fingerprint)
    ema = None
    if resumed is not None:
        state, best_state, ema_state = resumed
        if cfg.ema_decay > 0:
            ema = _EMA(expert, cfg.ema_decay, ema_state)
        start, losses, history = state["step"], state["losses"], state["history"]
        best = BestState.restore(state["best_step"], state["best_val"], best_state)
        print(f"{desc}: resuming from {work_dir / LAST}.safetensors at step {start}/{cfg.steps}")
    else:
        start, losses, history = 0, [], []
        if cfg.ema_decay > 0:
            ema = _EMA(expert, cfg.ema_decay)
        first = validate(expert, val, val_ctx, cfg.val_seed, cfg.val_samples)
        history.append({"step": 0, **first})
        best = BestState(expert, 0, first)
        if log:
            log({f"val/{k}": v for k, v in first.items()}, 0)

    def snapshot(step: int) -> dict:
        return {
            "fingerprint": fingerprint,
            "spec": expert.spec(),
            "step": step,
            "losses": losses,
            "history": history,
            "best_step": best.step,
            "best_val": best.metrics,
        }

    end = cfg.steps if stop_after is None else min(cfg.steps, start + stop_after)
    expert.train()
    train_s = 0.0
    bar = tqdm(
        total=cfg.steps,
        initial=start,
        desc=desc,
        unit="step",
        disable=not progress,
        leave=False,
        dynamic_ncols=True,
        mininterval=0.5,
    )
    try:
        for step in range(start, end):
            t0 = time.perf_counter()
            rows = stream(step)
            context = train_ctx[rows]
            if step + 1 < end:
                train_ctx.prefetch(stream(step + 1))  # read while this step computes
            gen = step_generator(cfg.seed, step)
            lr = apply_lr(opt, cfg, step)
            with autocast(device, amp):
                loss = cfm_loss(expert, train.actions[rows], context, generator=gen,
                                tau_beta=cfg.tau_beta)
            bad, grad_norm = optimizer_step(opt, list(expert.parameters()), loss, cfg.grad_clip)
            if bad is not None:
                ids = [train.window_ids[i] for i in rows.tolist()]
                kept = _save_last(work_dir, expert, opt, best.state, snapshot(step), ema and ema.state)
                raise NonFiniteLossError(step, ids, bad, kept)
            if ema is not None:
                ema.update(step)
            train_s += time.perf_counter() - t0
            losses.append(float(loss.detach()))
            done = step + 1
            if log:
                log(
                    {
                        "train/fm_loss": losses[-1],
                        "train/lr": lr,
                        "train/grad_norm": float(grad_norm),
                    },
                    done,
                )
            if validation_due(done, cfg):
                if ema is not None:
                    ema.swap()  # validate (and keep) the averaged weights
                current = validate(expert, val, val_ctx, cfg.val_seed, cfg.val_samples)
                history.append({"step": done, **current})
                if log:
                    log({f"val/{k}": v for k, v in current.items()}, done)
                best.offer(expert, done, current)
                if ema is not None:
                    ema.swap()
                bar.set_postfix(loss=f"{losses[-1]:.3f}", val_ade=f"{current[VAL_METRIC]:.2f}")
            elif done % 10 == 0:
                bar.set_postfix(loss=f"{losses[-1]:.3f}", val_ade=f"{history[-1][VAL_METRIC]:.2f}")
            if done % cfg.checkpoint_every == 0 or done == end:
                _save_last(work_dir, expert, opt, best.state, snapshot(done), ema and ema.state)
            bar.update(1)
    finally:
        bar.close()

    result = TrainResult(
        best.step,
        best.metrics,
        history[-1],
        history,
        losses,
        resumed_from=start if resumed is not None else None,
        train_s=train_s,
    )
    if end < cfg.steps:  # interrupted on purpose (stop_after): resumable, nothing final written
        result.wall_s = time.perf_counter() - t_call
        return result
    expert.load_state_dict(best.state)
    config = {
        "train": asdict(cfg),
        "init": init,
        "init_fingerprint": init_fp,
        "best_step": best.step,
        "best_val": best.metrics,
        "final_val": history[-1],
        "n_train_windows": len(train),
        "n_val_windows": len(val),
        "context_tokens": contexts.n_tokens,
        **meta,
    }
    result.checkpoint = save_expert(out_dir, expert, config)
    result.wall_s = time.perf_counter() - t_call
    return result
