"""One training run of an expert variant on the default workspace (issue 12's experiments).

    python experiments/run_variant.py NAME --corpus car --steps 1000 [--init data/...] \
        [--set prior=turn_rate flow_scale=fitted ego_input=true] [--train ema_decay=0.999 lr=1e-3] \
        [--v0-weights 30 10]

Writes experiments/results/NAME.json: the validation curve, the selected step, CTRV on the same
windows; also on the targeted val split for Base-like runs.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch

from stages.lib.common import params
from stages.lib.runs import init_from, load_inputs, new_expert, split_windows
from stages.lib.tracking import Tracker, flatten
from truckvla.baselines import ctrv_predict
from truckvla.metrics import ade, scenario_equal_mean
from truckvla.training import train_expert, validate

OUT = Path("experiments/results")
EXPERIMENT = "truckvla-experiments"  # MLflow experiment of these runs (apart from the study's)


def _kv(items):
    out = {}
    for item in items or []:
        k, v = item.split("=", 1)
        out[k] = json.loads(v) if v[:1] in "0123456789-[{tf" and v not in ("turn_rate", "fitted") else v
    return out


def ctrv_ade(ws) -> float:
    t = torch.arange(16, dtype=torch.float64) * 0.1
    pred = ctrv_predict(ws.history.double(), t.expand(len(ws), 16))
    return scenario_equal_mean(ade(pred, ws.future.double()), ws.scenario_ids)


TEMPS = (1.0, 0.5, 0.25, 0.0)


def set_v0_weights(w2: float, w3: float) -> None:
    """Override estimate_v0's 2nd/3rd-difference weights for this process (section 7's runs)."""
    import truckvla.actions as actions
    actions._HIST_SPEED_W2, actions._HIST_SPEED_W3 = w2, w3
    actions._fixed.cache_clear()


def set_ema_warmup(offset: float) -> None:
    """Override the EMA's warm-up decay (1 + n) / (10 + n) with (1 + n) / (offset + n) for this
    process: its averaging window is about n / (offset - 1) updates, a fixed fraction of the run."""
    import truckvla.training as training
    training._EMA.WARM_UP = offset


def set_draws(draws: int) -> None:
    """Section 13's experiment: every training window's loss averages `draws` (noise, flow time) pairs
    sharing its encoded context (its candidates, as in best-of sampling), for this process.
    Validation's fixed-noise loss (called with eps and tau) is unchanged."""
    import truckvla.training as training
    from truckvla.device import randn
    from truckvla.flow import TAU_BETA, cfm_loss, interpolate, sample_tau

    def loss(expert, x_star, context, *, eps=None, tau=None, generator=None, tau_beta=TAU_BETA):
        if eps is not None or tau is not None:
            return cfm_loss(expert, x_star, context, eps=eps, tau=tau, generator=generator, tau_beta=tau_beta)
        memory = expert.encode_context(context)
        x = x_star.repeat_interleave(draws, 0)
        noise = randn(x.shape, generator, x.device, x.dtype)
        times = sample_tau(x.shape[0], generator, tau_beta, device=x.device).to(x.dtype)
        x_tau, target = interpolate(x, expert.source(noise, memory), times)
        return ((expert(x_tau, times, memory).velocity - target) / expert.flow_scale).square().mean()

    training.cfm_loss = loss


@torch.no_grad()
def refit_flow_scale(expert, train, cache, how: str) -> None:
    """Section 10's experiment: the flow scale refit on the fine-tuning windows."""
    before = expert.flow_scale.clone()
    if how == "full":
        expert.fit_flow_scale(train.actions, cache.get(list(train.window_ids)).float())
    else:
        residual = train.actions - expert.encode_context(cache.get(list(train.window_ids)).float()).prior
        factor = (residual / before).square().mean((0, 1)).sqrt()
        expert.flow_scale.copy_(before * factor)
    ratio = expert.flow_scale / before
    print(f"flow scale refit ({how}): mean ratio accel {ratio[:, 0].mean():.3f}, "
          f"curvature {ratio[:, 1].mean():.3f}")


class HistoryRecomputed:
    """The cached contexts with their history span rebuilt by history_tokens, whose t0 speed is
    estimate_v0's: what the embed stage would cache under the overridden weights."""

    def __init__(self, inputs):
        self.base, self.history = inputs.cache, {}
        for corpus, sides in inputs.manifest["corpora"].items():
            for side in sides:
                ws = split_windows(inputs, corpus, side)
                self.history.update(zip(ws.window_ids, ws.history, strict=True))

    def __getattr__(self, name):
        return getattr(self.base, name)

    def __contains__(self, window_id) -> bool:
        return window_id in self.base

    def get(self, window_ids, *args, **kwargs):
        from truckvla.backbones import history_tokens
        ctx = self.base.get(window_ids, *args, **kwargs).clone()
        history = torch.stack([self.history[i] for i in window_ids])
        ctx[:, -16:] = history_tokens(history, self.base.dim).to(ctx.dtype)
        return ctx


@torch.no_grad()
def temperature_ade(expert, ws, cache, seed, gamma, samples=4):
    """Val ADE / lateral / longitudinal (scenario-equal, m) of `samples` rollouts from noise x gamma."""
    from truckvla.actions import actions_to_trajectory
    from truckvla.flow import best_of
    expert.eval()
    noise = torch.randn(len(ws), samples, 64, 2, generator=torch.Generator().manual_seed(seed)) * gamma
    ctx = cache.get(list(ws.window_ids))
    acts = best_of(expert, expert.encode_context(ctx), noise)
    pred = actions_to_trajectory(acts, ws.v0[:, None])
    gt = ws.future[:, None].expand_as(pred)
    err = pred[..., :2] - gt[..., :2]
    yaw = gt[..., 2]
    lon = (err[..., 0] * yaw.cos() + err[..., 1] * yaw.sin()).abs().mean(-1).mean(1)
    lat = (-err[..., 0] * yaw.sin() + err[..., 1] * yaw.cos()).abs().mean(-1).mean(1)
    a = ade(pred, gt).mean(1)
    return {k: round(scenario_equal_mean(v, ws.scenario_ids), 3) for k, v in
            (("ade", a), ("lat", lat), ("lon", lon))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("name")
    ap.add_argument("--corpus", default="car")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--init", default=None)
    ap.add_argument("--set", nargs="*", help="ExpertConfig overrides")
    ap.add_argument("--train", nargs="*", help="TrainConfig overrides")
    ap.add_argument("--base-train", action="store_true", help="start from base.train (else sft.train)")
    ap.add_argument("--zero-images", action="store_true", help="evaluate with the 64 image tokens zeroed")
    ap.add_argument("--v0-weights", nargs=2, type=float, metavar=("W2", "W3"),
                    help="estimate_v0's speed-fit penalties (truckvla.actions); the cached history span "
                         "is recomputed with them")
    ap.add_argument("--subset", nargs=2, type=int, metavar=("BUDGET", "DRAW"),
                    help="train on a sweep member's scenarios: the split manifest's BUDGET subset, draw DRAW")
    ap.add_argument("--refit-scale", choices=("full", "ratio"), default=None,
                    help="refit the initialized expert's flow scale on the training windows: per waypoint "
                         "(full) or one factor per action channel on the inherited shape (ratio)")
    ap.add_argument("--ema-warmup", type=float, default=None,
                    help="the EMA warm-up's offset (truckvla.training._EMA: 10)")
    ap.add_argument("--draws", type=int, default=1,
                    help="(noise, flow time) draws per training window sharing its context (set_draws)")
    ap.add_argument("--tau-beta", type=float, default=None,
                    help="train.tau_beta for this run (section 14; the same as --train tau_beta=A)")
    a = ap.parse_args()
    if a.ema_warmup:
        set_ema_warmup(a.ema_warmup)
    if a.draws > 1:
        set_draws(a.draws)
    p = params()
    if a.v0_weights:
        set_v0_weights(*a.v0_weights)
    inputs = load_inputs()
    if a.v0_weights:
        inputs.cache = HistoryRecomputed(inputs)
    ecfg = replace(p.expert, **_kv(a.set))
    tcfg = p.base.train if a.base_train or a.init is None else p.sft.train
    tcfg = replace(tcfg, **{"steps": a.steps, "val_every": max(a.steps // 10, 1),
                            "checkpoint_every": a.steps, **_kv(a.train)})
    if a.tau_beta:
        tcfg = replace(tcfg, tau_beta=a.tau_beta)
    scenarios = inputs.manifest["budgets"][a.corpus][str(a.subset[0])][a.subset[1]] if a.subset else None
    train = split_windows(inputs, a.corpus, "train", scenario_ids=scenarios)
    val = split_windows(inputs, a.corpus, "val").spread(tcfg.val_max_windows)
    if a.init:
        expert, init = init_from(Path(a.init), ecfg, inputs.cache.dim, "an experiment run")
    else:
        expert, init = new_expert(ecfg, inputs.cache.dim, tcfg.seed), f"seed:{tcfg.seed}"
        if ecfg.flow_scale == "fitted":
            expert.fit_flow_scale(train.actions, inputs.cache.get(list(train.window_ids)))
    if a.refit_scale:
        refit_flow_scale(expert, train, inputs.cache, a.refit_scale)
    t0 = time.perf_counter()
    out_dir = Path("/tmp/exp/models") / a.name
    run = Tracker(p.profile, experiment=EXPERIMENT).start_run(
        a.name,
        params=flatten({"corpus": a.corpus, "init": a.init, "expert": asdict(ecfg), "train": asdict(tcfg)}),
        tags={"experiment": "issue-12"})
    res = train_expert(expert, train, val, inputs.cache, tcfg, out_dir, work_dir=out_dir / "ck",
                       init=init, progress=False, desc=a.name, log=run)
    truck = split_windows(inputs, "targeted", "val").spread(tcfg.val_max_windows)
    truck_val = validate(expert, truck, inputs.cache, tcfg.val_seed, tcfg.val_samples)
    out = {
        "name": a.name, "corpus": a.corpus, "expert": asdict(ecfg), "train": asdict(tcfg),
        "init": a.init, "best_step": res.best_step, "best_val": res.best_val, "history": res.history,
        "ctrv_val": ctrv_ade(val), "truck_val": truck_val, "ctrv_truck_val": ctrv_ade(truck),
        "wall_s": round(time.perf_counter() - t0, 1), "n_params": expert.n_params(),
        "v0_weights": a.v0_weights, "ema_warmup": a.ema_warmup, "refit_scale": a.refit_scale,
        "draws": a.draws, "tau_beta": tcfg.tau_beta,
    }
    out["temperature"] = {str(g): temperature_ade(expert, val, inputs.cache, tcfg.val_seed, g) for g in TEMPS}
    out["temperature_truck"] = {str(g): temperature_ade(expert, truck, inputs.cache, tcfg.val_seed, g)
                                for g in TEMPS}
    run.log_metrics({"selected/val_ade_6.4s": res.best_val["ade@6.4s"], "selected/step": res.best_step,
                     "ctrv/val_ade_6.4s": out["ctrv_val"], "truck_val/ade_6.4s": truck_val["ade@6.4s"]},
                    tcfg.steps)
    run.end("FINISHED")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{a.name}.json").write_text(json.dumps(out, indent=1) + "\n")
    curve = " ".join(f"{h['step']}:{h['ade@6.4s']:.2f}" for h in res.history)
    print(f"{a.name}: best {res.best_val['ade@6.4s']:.3f} @ {res.best_step} (CTRV {out['ctrv_val']:.3f}); "
          f"truck val {truck_val['ade@6.4s']:.3f} (CTRV {out['ctrv_truck_val']:.3f}); {out['wall_s']} s; "
          f"{curve}")
    print("  temperature (val):", out["temperature"])
    print("  temperature (truck val):", out["temperature_truck"])


if __name__ == "__main__":
    sys.exit(main())
