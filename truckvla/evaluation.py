"""The paper's test protocol (docs/protocol.md#test-set) over models already loaded.

* Balanced test set: every scenario contributes exactly ``per_scenario`` windows, spread evenly over
  its drive; a scenario with fewer is left out and reported (id, count), never silently unbalancing.
* Shared noise: candidate g of window i under seed s is drawn from its own generator (s, g), so the
  noise of a seed is the same for every method, and K_cand = 1 (candidate 0) is the first candidate
  of the best-of-16 set: the two protocols see the same rollout.
* One rollout per expert serves several methods: a final-action residual corrects the finished
  action of the frozen SFT rollout from the same noise, so it never needs its own rollout.
* Per seed: scenario-equal means over the common windows; across seeds: mean and sample std.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from truckvla.actions import actions_to_trajectory
from truckvla.baselines import ctrv_predict
from truckvla.contexts import ContextSource, WithoutImages
from truckvla.datasets import WindowSet
from truckvla.device import autocast, device_of
from truckvla.expert import ActionExpert, CheckpointError, ContextMemory
from truckvla.flow import euler_sample
from truckvla.metrics import aggregate_windows, mean_std, oracle_metrics, per_scenario_means, window_metrics
from truckvla.seeds import step_generator
from truckvla.steering import FinalActionResidual, FlowVelocitySteering, SteeringHook, final_state
from truckvla.timebase import DT, N_FUTURE, N_HISTORY

ROLLOUT_ROWS = 64  # rollouts per expert call: ~4k action tokens stay in cache on a CPU (bench/sample.py)
NOISE_STREAM = 0x7E57  # keeps test noise apart from the training and validation streams


# ------------------------------------------------------------------------------------- the test set


def window_t0(window_id: str) -> float:
    """t0 (s) of a window id "<scenario_id>@<t0>" (the format truckvla.logs.windows writes)."""
    return float(window_id.rpartition("@")[2])


def balanced_windows(windows: WindowSet, per_scenario: int) -> tuple[WindowSet, dict[str, int]]:
    """Exactly `per_scenario` windows of each scenario (evenly spaced over its windows in time order)
    and {scenario_id: windows it has} for the scenarios left out because they have fewer."""
    if per_scenario < 1:
        raise ValueError(f"per_scenario must be >= 1, got {per_scenario}")
    by_scenario: dict[str, list[int]] = {}
    for i, s in enumerate(windows.scenario_ids):
        by_scenario.setdefault(s, []).append(i)
    keep, short = [], {}
    for scenario in sorted(by_scenario):
        rows = sorted(by_scenario[scenario], key=lambda i: window_t0(windows.window_ids[i]))
        if len(rows) < per_scenario:
            short[scenario] = len(rows)
            continue
        step = len(rows) / per_scenario
        keep += [rows[int(j * step)] for j in range(per_scenario)]
    return windows.subset(sorted(keep)), short


def candidate_noise(n_windows: int, candidates: int, seed: int, horizon: int = N_FUTURE) -> Tensor:
    """x_0 noise [N, G, horizon, 2]; candidate g comes from generator (seed, g) alone, so the first
    candidates do not depend on G and every method sees the same noise for a seed."""
    cols = [
        torch.randn(n_windows, horizon, 2, generator=step_generator(seed, g, NOISE_STREAM))
        for g in range(candidates)
    ]
    return torch.stack(cols, 1)


def window_noise(seed: int, index: int, candidates: int) -> Tensor:
    """[G, 64, 2]: the noise window `index` of a test set gets under `seed` (row `index` of
    :func:`candidate_noise`; a row does not depend on how many windows follow it)."""
    if index < 0:
        raise ValueError(f"noise index must be >= 0, got {index}")
    return candidate_noise(index + 1, candidates, seed)[index]


# ---------------------------------------------------------------------------------------- predictors


@dataclass
class ExpertMethods:
    """The methods one frozen expert serves from the same noise: its own rollout (`plain`, a method
    name or None), final-action residuals applied to that rollout, and FVS-steered rollouts."""

    expert: ActionExpert
    plain: str | None = None
    residuals: dict[str, FinalActionResidual] = field(default_factory=dict)
    steered: dict[str, FlowVelocitySteering] = field(default_factory=dict)
    alphas: dict[str, float] = field(default_factory=dict)  # each steered model's own alpha (its config.json)
    blind: bool = False  # the expert sees only the history span: image tokens zeroed (vision ablation)
    amp: bool = False  # bf16 autocast of the rollouts on CUDA (truckvla/device.py)

    def __post_init__(self):
        if set(self.alphas) != set(self.steered):
            raise ValueError(f"every steered model needs its own alpha: steered {sorted(self.steered)}, "
                             f"alphas {sorted(self.alphas)}")

    @classmethod
    def from_checkpoints(
        cls,
        expert: ActionExpert,
        sample_steps: int,
        steering: Mapping[str, tuple[FlowVelocitySteering | FinalActionResidual, dict]] | None = None,
        *,
        plain: str | None = None,
        blind: bool = False,
        where: str = "",
    ) -> ExpertMethods:
        """The methods of one loaded expert (saved to sample `sample_steps` Euler steps) and the steering
        modules trained on it, {name: (module, its saved inference settings)}: each FVS with its own
        alpha. CheckpointError, naming `where` and the module, for one trained on another step count."""
        residuals, steered, alphas = {}, {}, {}
        for name, (module, settings) in (steering or {}).items():
            if settings["sample_steps"] != sample_steps:
                raise CheckpointError(f"{where}{name} was trained on {settings['sample_steps']} sampler "
                                      f"steps of an expert that samples {sample_steps}")
            if module.spec.kind == "fvs":
                steered[name], alphas[name] = module, settings["alpha"]
            else:
                residuals[name] = module
        return cls(expert, plain=plain, residuals=residuals, steered=steered, alphas=alphas, blind=blind)

    def to(self, device: torch.device | str) -> ExpertMethods:
        """Move the expert and its residual and steering modules to `device` (in place); returns self."""
        for module in (self.expert, *self.residuals.values(), *self.steered.values()):
            module.to(device)
        return self

    @property
    def names(self) -> list[str]:
        return [n for n in (self.plain,) if n] + list(self.residuals) + list(self.steered)

    def split(self) -> dict[str, ExpertMethods]:
        """{method: a group of that method alone} on the same modules (the closed loop drives each
        method from its own state, so they no longer share a rollout)."""
        out = {self.plain: ExpertMethods(self.expert, plain=self.plain, blind=self.blind, amp=self.amp)
               } if self.plain else {}
        for name, far in self.residuals.items():
            out[name] = ExpertMethods(self.expert, residuals={name: far}, blind=self.blind, amp=self.amp)
        for name, fvs in self.steered.items():
            out[name] = ExpertMethods(self.expert, steered={name: fvs}, alphas={name: self.alphas[name]},
                                      blind=self.blind, amp=self.amp)
        return out

    def _rollouts(self, memory: ContextMemory, noise: Tensor) -> dict[str, Tensor]:
        out = {}
        if self.plain or self.residuals:
            x_final, h_final = final_state(self.expert, memory, noise)
            if self.plain:
                out[self.plain] = x_final
            for name, far in self.residuals.items():
                out[name] = far.correct(x_final, h_final)
        for name, fvs in self.steered.items():
            hook = SteeringHook(fvs, self.alphas[name])
            out[name] = euler_sample(self.expert, memory, noise, correction=hook).actions
        return out

    @torch.no_grad()
    def predict(
        self, windows: WindowSet, contexts: ContextSource, noise: Tensor, rows_per_call: int = ROLLOUT_ROWS
    ) -> dict[str, Tensor]:
        """{method: trajectories [N, G, 64, 3], on the CPU} for noise [N, G, 64, 2]; each window's G
        candidates are one batch sharing its projected context. Runs where the expert is (the modules
        must be on the same device)."""
        if self.blind:
            contexts = WithoutImages(contexts, N_HISTORY)
        modules = [self.expert, *self.residuals.values(), *self.steered.values()]
        for m in modules:
            m.eval()
        device = device_of(self.expert)
        n, g = noise.shape[:2]
        per = max(1, rows_per_call // g)
        parts: dict[str, list[Tensor]] = {name: [] for name in self.names}
        for start in range(0, n, per):
            rows = list(range(start, min(start + per, n)))
            ctx = contexts.get([windows.window_ids[i] for i in rows]).to(device)
            chunk = noise[start : start + len(rows)]
            with autocast(device, self.amp):
                memory = self.expert.encode_context(ctx)
                rollouts = self._rollouts(memory, chunk.reshape(-1, *noise.shape[2:]).to(device))
            for name, actions in rollouts.items():
                parts[name].append(actions.float().cpu().view(chunk.shape))
        v0 = windows.v0[:, None]
        return {name: actions_to_trajectory(torch.cat(p), v0) for name, p in parts.items()}


def ctrv_trajectories(windows: WindowSet, candidates: int) -> Tensor:
    """The CTRV baseline [N, G, 64, 3] (deterministic: the G candidates are the same prediction)."""
    t_history = torch.arange(-(N_HISTORY - 1), 1, dtype=torch.float64) * DT
    pred = ctrv_predict(windows.history.double(), t_history.expand(len(windows), -1)).float()
    return pred[:, None].expand(-1, candidates, -1, -1)


# ---------------------------------------------------------------------------------------- the metrics


def window_table(trajectories: Tensor, windows: WindowSet) -> dict[str, Tensor]:
    """Per-window metrics of candidates [N, G, 64, 3]: K_cand = 1 on candidate 0, and the oracle
    best-of-G metrics (empty when G = 1)."""
    out = window_metrics(trajectories[:, 0], windows.future)
    if trajectories.shape[1] > 1:
        out.update(oracle_metrics(trajectories, windows.future))
    return out


def seed_means(per_window: Mapping[str, Tensor], windows: WindowSet) -> dict[str, float]:
    """Scenario-equal mean of every per-window metric (one seed)."""
    return aggregate_windows(per_window, windows.scenario_ids)


def scenario_means(per_window: Mapping[str, Tensor], windows: WindowSet) -> dict[str, dict[str, float]]:
    """{metric: {scenario_id: mean over its windows}} (one seed)."""
    return {k: per_scenario_means(v, windows.scenario_ids) for k, v in per_window.items()}


def over_seeds(per_seed: Sequence[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """{metric: {"mean", "std"}} across seeds (sample std; NaN for one seed)."""
    keys = list(per_seed[0])
    out = {}
    for k in keys:
        mean, std = mean_std([s[k] for s in per_seed])
        out[k] = {"mean": mean, "std": std}
    return out


def consistency(
    better: Mapping[str, float], reference: Mapping[str, float], families: Mapping[str, str]
) -> dict:
    """In how many scenarios `better` has the lower scenario-mean error than `reference`, and the mean
    relative reduction (%) per family and overall (positive = `better` is better)."""
    common = sorted(set(better) & set(reference))
    if not common:
        raise ValueError("no common scenarios to compare")
    reductions: dict[str, list[float]] = {}
    wins = 0
    for s in common:
        wins += better[s] < reference[s]
        ref = reference[s]
        pct = 100.0 * (ref - better[s]) / ref if ref > 0 else math.nan
        reductions.setdefault(families[s], []).append(pct)
    all_pct = [p for v in reductions.values() for p in v]
    return {
        "wins": int(wins),
        "scenarios": len(common),
        "mean_reduction_pct": sum(all_pct) / len(all_pct),
        "by_family": {
            f: {
                "scenarios": len(v),
                "wins": sum(better[s] < reference[s] for s in common if families[s] == f),
                "mean_reduction_pct": sum(v) / len(v),
            }
            for f, v in sorted(reductions.items())
        },
    }


def k1_scores(
    methods: ExpertMethods, windows: WindowSet, contexts: ContextSource, seeds: Sequence[int]
) -> dict[str, dict[str, dict[str, float]]]:
    """{method: {metric: {"mean", "std"}}} of K_cand = 1 over `seeds`: candidate 0 of the eval noise,
    so the numbers match the eval stage's K_cand = 1 cells for the same model and windows."""
    per_seed: dict[str, list[dict[str, float]]] = {name: [] for name in methods.names}
    for seed in seeds:
        predictions = methods.predict(windows, contexts, candidate_noise(len(windows), 1, seed))
        for name, trajectories in predictions.items():
            per_seed[name].append(seed_means(window_table(trajectories, windows), windows))
    return {name: over_seeds(values) for name, values in per_seed.items()}
